"""Score finished runs with both kinds of networks: the online ones and their targets.

Runs trained before ``eval.networks`` existed wrote an ``eval.json`` of the online networks only.
Their ``checkpoints/last.pt`` holds the target networks too (the Polyak average the soft updates
keep), so the final protocol (the run's ``eval_episodes`` greedy episodes on its fixed
evaluation seed) can be repeated for both without retraining. For every finished run under
``--runs-dir`` whose ``eval.json`` lacks ``by_networks`` this

- evaluates the online and the target networks from ``checkpoints/last.pt`` (``hermpdqn.evaluate``'s
  code path), and checks that the online result equals the stored one (same weights, same
  seeds: it must; a mismatch is reported and the run left alone);
- rewrites ``eval.json`` as a run of today's code writes it (top level: the default
  ``eval.networks``, i.e. the target networks; ``by_networks``: both), with a ``reevaluated``
  record (commit, date, command), and ``policy.pt`` with the target networks (what
  ``Trainer.export_policy`` now exports). Both atomically.

Runs already holding ``by_networks`` are skipped, so it is cheap to re-run; reproduce.py runs it
before aggregating.

    python benchmarks/reevaluate.py [--runs-dir benchmarks/runs] [--dry-run]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import _results  # noqa: E402

log = logging.getLogger("reevaluate")


def needs_reevaluation(run_dir: Path) -> bool:
    """A finished run (eval.json and checkpoints/last.pt) whose eval.json lacks ``by_networks``."""
    ev_path = run_dir / "eval.json"
    if not ev_path.is_file() or not (run_dir / "checkpoints" / "last.pt").is_file():
        return False
    try:
        ev = json.loads(ev_path.read_text())
    except json.JSONDecodeError:
        return False
    return "by_networks" not in ev


def _write_json_atomic(path: Path, obj: dict[str, Any]) -> None:
    _results.write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


def reevaluate_run(run_dir: Path) -> dict[str, Any]:
    """Evaluate both networks of ``run_dir``'s last checkpoint and rewrite eval.json/policy.pt.

    Returns the new eval.json. Raises RuntimeError (leaving the run untouched) if the online
    networks do not reproduce the stored evaluation.
    """
    import torch
    from omegaconf import OmegaConf

    from hermpdqn.app import factory
    from hermpdqn.app.agent import Agent
    from hermpdqn.app.checkpoint import load_checkpoint, save_checkpoint
    from hermpdqn.app.config import TrainConfig, register_configs, validate
    from hermpdqn.app.evaluation import evaluate_policy

    register_configs()
    stored = json.loads((run_dir / "eval.json").read_text())
    state = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    cfg = validate(OmegaConf.merge(OmegaConf.structured(TrainConfig), state["config"]))
    agent = Agent.from_config(cfg, factory.make_env(cfg, num_envs=1, training=True))
    agent.load_state_dict(state["agent"])
    by_networks = {}
    with torch.inference_mode():
        for networks in agent.available_networks:
            by_networks[networks] = evaluate_policy(
                agent.greedy_policy(networks),
                lambda n: factory.make_env(cfg, num_envs=n, training=False),
                episodes=int(stored["episodes"]),
                seed=cfg.eval.seed,
                num_envs=cfg.eval.num_envs,
            )
    online = by_networks["online"]
    for key in ("success_rate", "mean_reward", "mean_length"):
        if abs(online[key] - stored[key]) > 1e-9:
            raise RuntimeError(
                f"{run_dir}: the online networks give {key}={online[key]}, eval.json says "
                f"{stored[key]}; not rewritten"
            )
    chosen = cfg.eval.networks
    new = {
        **by_networks[chosen],
        "networks": chosen,
        "by_networks": by_networks,
        "reevaluated": {
            "commit": _results.git_commit(),
            "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "command": shlex.join([Path(sys.executable).name, *sys.argv]),
            "note": "trained before eval.networks; both networks scored from checkpoints/last.pt",
        },
    }
    policy = {
        "policy": agent.policy_state_dict(chosen),
        "networks": chosen,
        "config": state["config"],
        "versions": state.get("versions", factory.package_versions()),
        "counters": state["counters"],
    }
    save_checkpoint(policy, run_dir / "policy.pt")
    _write_json_atomic(run_dir / "eval.json", new)
    return new


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs-dir", type=Path, default=ROOT / "benchmarks" / "runs")
    p.add_argument("--dry-run", action="store_true", help="list the runs it would re-evaluate")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    import torch

    torch.set_num_threads(1)
    todo = [
        d
        for d in (sorted(args.runs_dir.iterdir()) if args.runs_dir.is_dir() else [])
        if d.is_dir() and needs_reevaluation(d)
    ]
    print(f"{len(todo)} run(s) to re-evaluate under {args.runs_dir}")
    failed = 0
    for run_dir in todo:
        if args.dry_run:
            print(f"  {run_dir.name}")
            continue
        try:
            new = reevaluate_run(run_dir)
        except RuntimeError as err:
            print(f"error: {err}", file=sys.stderr)
            failed += 1
            continue
        b = new["by_networks"]
        print(
            f"  {run_dir.name}: online {b['online']['success_rate']:.3f}, "
            f"target {b['target']['success_rate']:.3f}"
        )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
