"""How trained agents fail, on both tasks: how episodes end, where the goal lay, what the
networks expected, and how the training went.

Each finished run's final evaluation is replayed exactly (same networks, evaluation seed and
rounds; the success rate is checked against ``eval.json``) and every episode is classified by how
it ended and, on relay tasks, whether the UAV carried the supply then; with no-fly zones, also by
whether a zone lies across the straight line to the first goal. Per class: where the first goal
lay (max-norm from the arena's centre), the acting networks' greedy value at the first step
(``PDQNPolicy.action_values``) beside the discounted return; per run: the gradient norms and TD
error of the last tenth of training, and a figure of the periodic evaluations.

Run: ``python benchmarks/relay_failures.py SWEEP_OR_RUN_DIR ... [--section-tag NAME]`` (section
``seed_failures_<task>_<NAME>``; ``relay_failures*`` sections came from an earlier form).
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

from benchmarks._results import section_tag, update_section  # noqa: E402
from hermpdqn import keys  # noqa: E402
from hermpdqn.app import factory  # noqa: E402
from hermpdqn.app.agent import Agent  # noqa: E402
from hermpdqn.app.checkpoint import load_checkpoint  # noqa: E402
from hermpdqn.app.config import TrainConfig, register_configs, validate  # noqa: E402
from hermpdqn.app.evaluation import evaluation_rollouts, first_episode_steps  # noqa: E402
from hermpdqn.envs.base import segment_hits_circle  # noqa: E402

OUTCOMES = ("success", "left the arena", "time-out", "entered a no-fly zone")


@torch.no_grad()
def classify_run(run_dir: Path) -> dict[str, Any]:
    """Replay ``run_dir``'s final evaluation; per episode: outcome, stage at the end, the first
    goal's distance from the centre, the greedy value at the first step and the return."""
    state = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    cfg = validate(OmegaConf.merge(OmegaConf.structured(TrainConfig), state["config"]))
    env = factory.make_env(cfg, num_envs=1, training=True)
    agent = Agent.from_config(cfg, env)
    agent.load_state_dict(state["agent"])
    networks = cfg.eval.networks
    policy = agent.greedy_policy(networks)
    relay = cfg.env.name in ("relay", "relay_multi")
    goal_key = keys.STATE_SUPPLY if relay else keys.STATE_TARGET
    zones = cfg.env.obstacles > 0
    episodes = cfg.eval_episodes
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in (*PER_EPISODE, *ZONE_EPISODE)}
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
        outcome = torch.where(won, 0, torch.where(term, 1, 2))
        if zones:
            hit = r["next", "state", "collided"].squeeze(-1)[rows, last] & term & ~won
            outcome = torch.where(hit, 3, outcome)
            # a zone across the straight line from the start to the first goal
            start, goal, disc = (
                r[keys.STATE_POSITION][:, 0],
                r[goal_key][:, 0],
                r["state", "obstacles"][:, 0],
            )
            across = segment_hits_circle(
                start[:, :1], start[:, 1:], goal[:, :1], goal[:, 1:],
                disc[..., 0], disc[..., 1], disc[..., 2],
            ).any(-1)  # fmt: skip
            parts["blocked"].append(across)
            end = r["next", *keys.STATE_POSITION][rows, last]
            parts["end_to_goal"].append((end - goal).norm(dim=-1))
            parts["end_from_start"].append((end - start).norm(dim=-1))
        parts["outcome"].append(outcome)
        # the goal-switching stage at the end, at the env's stage_key (0: before the first catch)
        at_end = r["next", *env.stage_key].squeeze(-1)[rows, last] if relay else 0 * won
        parts["stage"].append(at_end.long())
        parts["goal_edge"].append(r[goal_key][:, 0].abs().amax(-1))
        gap = (r[keys.STATE_POSITION] - r[goal_key]).norm(dim=-1)  # [N, T] UAV to first goal
        parts["start_distance"].append(gap[:, 0])
        parts["closest"].append(torch.where(before, gap, torch.inf).amin(-1))
        discount = cfg.loss.gamma ** torch.arange(done.shape[1], dtype=torch.float64)
        reward = r["next", keys.REWARD].squeeze(-1).double() * before
        ret = (reward * discount).sum(-1)
        if cfg.loss.absorbing_failure:  # as training values it: a failure is worth -1/(1-γ) after
            failed = ~won & term
            steps = before.sum(-1).double()
            ret = ret + torch.where(failed, cfg.loss.gamma**steps * (-1 / (1 - cfg.loss.gamma)), 0)
        parts["return"].append(ret)
        # the acting networks' own values (online, target or the evaluation's average)
        parts["value"].append(policy.action_values(r[:, 0]).amax(-1).double())
    out: dict[str, Any] = {k: torch.cat(v)[:episodes] for k, v in parts.items() if v}
    stored = json.loads((run_dir / "eval.json").read_text())
    score = stored["by_networks"][networks]["success_rate"] if "by_networks" in stored else None
    success = float((out["outcome"] == 0).double().mean())
    if score is not None and abs(success - score) > 1e-9:
        raise RuntimeError(f"{run_dir.name}: replayed success {success} != eval.json {score}")
    out.update(
        success=success, task=cfg.env.name, preset=cfg.env.preset, seed=cfg.seed,
        training=training_summary(run_dir),
        zones=zones,
    )  # fmt: skip
    out["supply_edge"] = out["goal_edge"]  # the relay task's first goal: its supply
    return out


PER_EPISODE = ("outcome", "stage", "goal_edge", "start_distance", "closest", "value", "return")
ZONE_EPISODE = ("blocked", "end_to_goal", "end_from_start")
"""With no-fly zones: a zone across the straight line from the start to the first goal, and
where the episode ended, measured from the first goal and from the start."""


def training_summary(run_dir: Path) -> dict[str, Any]:
    """From metrics.jsonl: the periodic evaluations (episode, success) and the mean gradient
    norms and TD error over the last tenth of the training records."""
    recs = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in recs if "losses/td_error" in r]
    tail = train[-max(1, len(train) // 10) :]

    def mean(key: str) -> float:
        values = [r[key] for r in tail if key in r]
        return sum(values) / len(values) if values else float("nan")

    return {
        "evals": [(r["episode"], r["eval/success_rate"]) for r in recs if "eval/success_rate" in r],
        "grad_norm_qvalue": mean("losses/grad_norm_qvalue"),
        "grad_norm_actor": mean("losses/grad_norm_actor"),
        "td_error": mean("losses/td_error"),
    }


def table(results: dict[str, dict[str, Any]]) -> list[str]:
    """One row per (outcome, stage at the end) class over all runs' episodes, plus per-run rows."""
    cat = {k: torch.cat([r[k] for r in results.values()]) for k in PER_EPISODE}
    outcome, stage, edge = cat["outcome"], cat["stage"], cat["goal_edge"]
    relay = any(r["task"] in ("relay", "relay_multi") for r in results.values())
    goal = "supply" if relay else "target"
    n = outcome.numel()
    lines = [
        f"| how the episode ended | stage then (0: before the first catch) | episodes | share | {goal}'s "
        f"distance from the centre (max-norm), mean | share with the {goal} beyond 0.8 | UAV's "
        f"distance to the {goal} at the start, mean | closest approach, median | greedy value "
        "at the first step, mean | discounted return, mean |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def row(name: str, at: str, sel: torch.Tensor) -> str:
        m = int(sel.sum())
        return (
            f"| {name} | {at} | {m} | {m / n:.1%} | {float(edge[sel].mean()):.3f} "
            f"| {float((edge[sel] > 0.8).double().mean()):.1%} "
            f"| {float(cat['start_distance'][sel].mean()):.3f} "
            f"| {float(cat['closest'][sel].median()):.3f} "
            f"| {float(cat['value'][sel].mean()):.2f} | {float(cat['return'][sel].mean()):.2f} |"
        )

    for k, name in enumerate(OUTCOMES):
        for at in sorted(set(stage.tolist())):
            sel = (outcome == k) & (stage == at)
            if int(sel.sum()):
                lines.append(row(name, str(at) if relay else "—", sel))
    lines.append(row("all episodes", "", torch.ones_like(outcome, dtype=torch.bool)))
    lines += ["", f"| {goal}'s distance from the centre (max-norm) | episodes | success rate |"]
    lines.append("|---|---|---|")
    for name, sel in (("at most 0.8", edge <= 0.8), ("beyond 0.8 (up to 0.9)", edge > 0.8)):
        m = int(sel.sum())
        rate = float((outcome[sel] == 0).double().mean()) if m else float("nan")
        lines.append(f"| {name} | {m} | {rate:.3f} |")
    zoned = [r for r in results.values() if r["zones"]]
    if zoned:  # before the per-run table, which must stay one block
        lines += ["", *zone_table(zoned)]
    lines += [
        "",
        "| run | success | left the arena before the first catch | left after | time-out | start "
        "distance: successes / time-outs | value − return, mean | grad norm Q / actor (last "
        "tenth) | TD error (last tenth) | best periodic eval (episode) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in sorted(results.items(), key=lambda kv: kv[1]["success"]):
        o, c, t = r["outcome"], r["stage"] > 0, r["training"]
        bias = float((r["value"] - r["return"]).mean())
        best = max(t["evals"], key=lambda e: e[1]) if t["evals"] else None
        lines.append(
            f"| {name} | {r['success']:.3f} | {float(((o == 1) & ~c).double().mean()):.3f} | "
            f"{float(((o == 1) & c).double().mean()):.3f} | {float((o == 2).double().mean()):.3f} "
            f"| {_mean(r['start_distance'][o == 0])} / {_mean(r['start_distance'][o == 2])} "
            f"| {bias:+.2f} | {t['grad_norm_qvalue']:.2f} / {t['grad_norm_actor']:.3f} "
            f"| {t['td_error']:.3f} | {'none' if best is None else f'{best[1]:.2f} ({best[0]})'} |"
        )
    return lines


def zone_table(runs: list[dict[str, Any]]) -> list[str]:
    """Outcomes by whether a zone lay across the straight line to the first goal, and where the
    collisions happened."""
    cat = {k: torch.cat([r[k] for r in runs]) for k in ("outcome", *ZONE_EPISODE)}
    outcome, blocked = cat["outcome"], cat["blocked"]
    lines = [
        "| a no-fly zone across the straight line to the first goal | episodes | success | "
        "entered a zone | left the arena | time-out |",
        "|---|---|---|---|---|---|",
    ]
    for name, sel in (("no", ~blocked), ("yes", blocked), ("all", torch.ones_like(blocked))):
        m = int(sel.sum())
        share = [
            float((outcome[sel] == k).double().mean()) if m else float("nan") for k in (0, 3, 1, 2)
        ]
        lines.append(f"| {name} | {m} | " + " | ".join(f"{x:.3f}" for x in share) + " |")
    hit = outcome == 3
    if int(hit.sum()):
        near = cat["end_to_goal"][hit] < 0.2
        lines += [
            "",
            f"Collisions: {int(hit.sum())} episodes, {float(blocked[hit].double().mean()):.1%} of "
            "them with a zone across the straight line to the first goal; where they happened: "
            f"{float(cat['end_to_goal'][hit].median()):.3f} from the first goal and "
            f"{float(cat['end_from_start'][hit].median()):.3f} from the start (medians), "
            f"{float(near.double().mean()):.1%} within 0.2 of the first goal.",
        ]
    return lines


def _mean(x: torch.Tensor) -> str:
    return f"{float(x.mean()):.2f}" if x.numel() else "—"


def plot_curves(results: dict[str, dict[str, Any]], path: Path) -> Path:
    """Every run's periodic evaluations against episodes, a line per run, worst first."""
    import numpy as np

    from hermpdqn.plotting import plot_seed_bands

    runs = sorted(results.items(), key=lambda kv: kv[1]["success"])
    lines = {f"{label} (final {r['success']:.3f})": [np.asarray(r["training"]["evals"], float).T]
             for label, r in runs if r["training"]["evals"]}  # fmt: skip
    episodes = max(int(c[0][0][-1]) for c in lines.values()) if lines else 1
    path.parent.mkdir(parents=True, exist_ok=True)
    return plot_seed_bands(path, [("periodic greedy success rate", lines)], episodes=episodes)


def run_dirs(paths: list[Path]) -> dict[str, Path]:
    """Finished run folders (the paths, or in them) by name; ``sweep/name`` where two share one."""
    dirs = [d for p in paths for d in ([p] if (p / "eval.json").is_file() else sorted(
        e.parent for e in p.glob("*/eval.json")))]  # fmt: skip
    names = [d.name for d in dirs]
    return {f"{d.parent.name}/{d.name}" if names.count(d.name) > 1 else d.name: d for d in dirs}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, nargs="+", help="run folders, or sweep folders of them")
    parser.add_argument("--section-tag", type=section_tag, help="the section's suffix")
    parser.add_argument("--no-write", action="store_true", help="print, do not write RESULTS.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    register_configs()
    results = {}
    for label, run_dir in run_dirs(args.runs).items():
        results[label] = classify_run(run_dir)
        print(f"{label}: success {results[label]['success']:.3f}", flush=True)
    if not results:
        print("error: no finished runs under " + " ".join(map(str, args.runs)), file=sys.stderr)
        return 1
    # the env preset names the task (direct_obstacles, relay_multi, ...), as the run folders do
    tasks = sorted({r["preset"] for r in results.values()})
    body = [
        f"The {len(results)} finished runs of {', '.join(str(p) for p in args.runs)}: each run's "
        "final evaluation replayed exactly (its networks of `eval.networks`, the evaluation seed, "
        "1000 episodes; the replayed success rate is checked against eval.json), every episode "
        "classified by how it ended and, on the relay task, whether the UAV carried the supply "
        "then. Goals are drawn from [-0.9, 0.9]^2 in the [-1, 1]^2 arena. Value: max_k Q(s0, k, "
        "x_k(s0)) of the acting networks; return: the episode's discounted sum of rewards, plus, "
        "for an episode that left the arena, the value training gives that (-1/(1-γ) from there "
        "on, `loss.absorbing_failure`); a time-out's return stops at the horizon. Both ≤ 0.",
        "",
        *table(results),
    ]
    name = f"seed_failures_{'_'.join(tasks)}" + (f"_{args.section_tag}" if args.section_tag else "")
    if not args.no_write:  # the figure too: --no-write leaves the repository as it was
        fig = plot_curves(results, ROOT / "benchmarks" / "figures" / f"{name}.png")
        body += ["", f"Periodic evaluations of every run: `{fig.relative_to(ROOT)}`."]
    text = "\n".join(body)
    print(text)
    if not args.no_write:
        update_section(name, f"How the runs fail, per seed ({', '.join(tasks)})", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
