"""How the trained relay agents fail: before or after the catch, and where the supply was.

For each finished HER-MPDQN relay run (default: the 8-env runs of the paper's seeds), the final
evaluation is replayed exactly (same networks, same evaluation seed, same rounds of
``eval.num_envs`` episodes, first episode of each environment; its success rate is checked
against the run's ``eval.json``), and every episode is classified by how it ended (success,
left the arena, time-out) and whether the UAV was carrying the supply then. For each class it
reports the mean distance of the supply from the arena's centre in the max-norm (the arena is
[-1, 1]^2 and supplies are drawn from [-0.9, 0.9]^2, so 0.9 is the edge of where they can be).

Why: with the paper text's dynamics leaving the arena ends an episode, and the relay agents'
failures (5-10 % of the evaluation episodes) are what keeps them from 0.95; with the original
code's dynamics (no boundary) the same agent reaches 0.978.

Run: ``python benchmarks/relay_failures.py [--runs-dir benchmarks/runs] [--label hermpdqn]
[--num-envs 8]``; writes its RESULTS.md section (``relay_failures``). About 10 s per run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from benchmarks._results import update_section  # noqa: E402
from hermpdqn import keys  # noqa: E402
from hermpdqn.app import factory  # noqa: E402
from hermpdqn.app.agent import Agent  # noqa: E402
from hermpdqn.app.checkpoint import load_checkpoint  # noqa: E402
from hermpdqn.app.config import TrainConfig, register_configs, validate  # noqa: E402
from hermpdqn.app.evaluation import evaluation_rollouts, first_episode_steps  # noqa: E402

PAPER_SEEDS = (0, 1, 20, 40, 60, 80, 100)
OUTCOMES = ("success", "left the arena", "time-out")


@torch.no_grad()
def classify_run(run_dir: Path) -> dict[str, Any]:
    """Replay ``run_dir``'s final evaluation; per episode: outcome, carrying at the end, supply."""
    state = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    cfg = validate(OmegaConf.merge(OmegaConf.structured(TrainConfig), state["config"]))
    agent = Agent.from_config(cfg, factory.make_env(cfg, num_envs=1, training=True))
    agent.load_state_dict(state["agent"])
    networks = cfg.eval.networks
    policy = agent.greedy_policy(networks)
    episodes = cfg.eval_episodes
    outcome, carrying, supply_edge = [], [], []
    for r in evaluation_rollouts(  # the final evaluation's own rounds, replayed
        policy,
        lambda n: factory.make_env(cfg, num_envs=n, training=False),
        episodes=episodes,
        seed=cfg.eval.seed,
        num_envs=cfg.eval.num_envs,
    ):
        done = r["next", keys.DONE].squeeze(-1)
        before = first_episode_steps(done)
        last = (done & before).float().argmax(-1)  # the first episode's last step
        rows = torch.arange(done.shape[0])
        won = (r["next", keys.SUCCESS].squeeze(-1) & before).any(-1)
        term = r["next", keys.TERMINATED].squeeze(-1)[rows, last] & done[rows, last]
        outcome.append(torch.where(won, 0, torch.where(term, 1, 2)))
        carrying.append(r["next", *keys.STATE_CARRYING].squeeze(-1)[rows, last])
        supply_edge.append(r[keys.STATE_SUPPLY][:, 0].abs().amax(-1))
    outcome_t = torch.cat(outcome)[:episodes]
    carrying_t = torch.cat(carrying)[:episodes]
    edge_t = torch.cat(supply_edge)[:episodes]
    stored = json.loads((run_dir / "eval.json").read_text())
    score = stored["by_networks"][networks]["success_rate"] if "by_networks" in stored else None
    success = float((outcome_t == 0).double().mean())
    if score is not None and abs(success - score) > 1e-9:
        raise RuntimeError(f"{run_dir.name}: replayed success {success} != eval.json {score}")
    return {"outcome": outcome_t, "carrying": carrying_t, "supply_edge": edge_t, "success": success}


def table(results: dict[str, dict[str, Any]]) -> list[str]:
    """One row per (outcome, carrying) class over all runs' episodes, plus per-run failure rates."""
    outcome = torch.cat([r["outcome"] for r in results.values()])
    carrying = torch.cat([r["carrying"] for r in results.values()])
    edge = torch.cat([r["supply_edge"] for r in results.values()])
    n = outcome.numel()
    lines = [
        "| how the episode ended | carrying the supply then | episodes | share | supply's "
        "distance from the centre (max-norm), mean | share with the supply beyond 0.8 |",
        "|---|---|---|---|---|---|",
    ]
    for k, name in enumerate(OUTCOMES):
        for carry in (False, True):
            sel = (outcome == k) & (carrying == carry)
            m = int(sel.sum())
            if m == 0:
                continue
            lines.append(
                f"| {name} | {'yes' if carry else 'no'} | {m} | {m / n:.1%} | "
                f"{float(edge[sel].mean()):.3f} | {float((edge[sel] > 0.8).double().mean()):.1%} |"
            )
    lines.append(
        f"| all episodes | | {n} | 100 % | {float(edge.mean()):.3f} | "
        f"{float((edge > 0.8).double().mean()):.1%} |"
    )
    lines += ["", "| supply's distance from the centre (max-norm) | episodes | success rate |"]
    lines.append("|---|---|---|")
    for name, sel in (("at most 0.8", edge <= 0.8), ("beyond 0.8 (up to 0.9)", edge > 0.8)):
        m = int(sel.sum())
        rate = float((outcome[sel] == 0).double().mean()) if m else float("nan")
        lines.append(f"| {name} | {m} | {rate:.3f} |")
    lines += [
        "",
        "| run | success | left the arena before the catch | left after | time-out |",
        "|---|---|---|---|---|",
    ]
    for name, r in results.items():
        o, c = r["outcome"], r["carrying"]
        lines.append(
            f"| {name} | {r['success']:.3f} | {float(((o == 1) & ~c).double().mean()):.3f} | "
            f"{float(((o == 1) & c).double().mean()):.3f} | {float((o == 2).double().mean()):.3f} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "benchmarks" / "runs")
    parser.add_argument("--label", default="hermpdqn")
    parser.add_argument("--env", default="relay")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(PAPER_SEEDS))
    parser.add_argument("--no-write", action="store_true", help="print, do not write RESULTS.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    register_configs()
    results = {}
    for seed in args.seeds:
        run_dir = args.runs_dir / f"{args.label}-{args.env}-seed{seed}-ne{args.num_envs}"
        if not (run_dir / "eval.json").is_file():
            print(f"skipped {run_dir.name}: not finished", flush=True)
            continue
        results[run_dir.name] = classify_run(run_dir)
        print(f"{run_dir.name}: success {results[run_dir.name]['success']:.3f}", flush=True)
    if not results:
        print("no finished runs", file=sys.stderr)
        return 1
    body = [
        f"`{args.label}` on `{args.env}`, the {len(results)} finished runs with "
        f"`num_envs={args.num_envs}`: each run's final evaluation replayed exactly (its networks "
        "of `eval.networks`, the evaluation seed, 1000 episodes; the replayed success rate is "
        "checked against eval.json), every episode classified by how it ended and whether the "
        "UAV carried the supply then. Supplies are drawn from [-0.9, 0.9]^2 in the [-1, 1]^2 "
        "arena.",
        "",
        *table(results),
    ]
    text = "\n".join(body)
    print(text)
    if not args.no_write:
        update_section(*section_name(args.label, args.num_envs), text)
    return 0


def section_name(label: str, num_envs: int) -> tuple[str, str]:
    """RESULTS.md section (name, title): ``relay_failures`` for the reference runs (hermpdqn,
    8 envs), else one per label and width, so that classifying other runs leaves it alone."""
    if (label, num_envs) == ("hermpdqn", 8):
        return "relay_failures", "How the relay agents fail"
    return (
        f"relay_failures_{label}_ne{num_envs}",
        f"How the relay agents fail ({label}, {num_envs} envs)",
    )


if __name__ == "__main__":
    raise SystemExit(main())
