"""``python -m hermpdqn.train``: the Hydra training application.

Examples::

    python -m hermpdqn.train                                   # HER-MPDQN, direct task, seed 0
    python -m hermpdqn.train env=relay algo=hermpdqn seed=0..6 -m   # seven seeds, 0 to 6
    python -m hermpdqn.train episodes=200 logger=none num_envs=8
    python -m hermpdqn.train resume=outputs/hermpdqn-direct/seed0-20261212-101500

``A..B`` (an inclusive integer range) is not Hydra grammar; :func:`expand_ranges` rewrites it
to Hydra's ``range(A, B + 1)`` before Hydra parses the command line.
"""

from __future__ import annotations

import re
import signal
import sys

import hydra
from omegaconf import DictConfig

from hermpdqn.app.config import register_configs

_RANGE = re.compile(r"^(?P<key>[+~]?[\w./-]+)=(?P<lo>-?\d+)\.\.(?P<hi>-?\d+)$")


def expand_ranges(argv: list[str]) -> list[str]:
    """Rewrite every ``key=A..B`` override into Hydra's sweep ``key=range(A,B+1)`` (B inclusive).

    Also moves ``-m`` / ``--multirun`` in front of the overrides: Hydra's argument parser
    rejects overrides that follow it (``seed=0..6 -m episodes=10``).
    """
    flags = [a for a in argv if a in ("-m", "--multirun")]
    out = list(flags)
    for arg in (a for a in argv if a not in ("-m", "--multirun")):
        m = _RANGE.match(arg)
        if m is None:
            out.append(arg)
            continue
        lo, hi = int(m["lo"]), int(m["hi"])
        if hi < lo:
            raise SystemExit(f"error: empty range in {arg!r}: {lo}..{hi} needs {hi} >= {lo}")
        out.append(f"{m['key']}=range({lo},{hi + 1})")
    return out


register_configs()

# Exit status of the process: 128 + signal number after an interruption (the shell convention),
# 1 after an unreadable checkpoint; set by the task function, used by ``__main__``.
_exit_code = 0


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    """Train one run (one job of a multirun) and return its final evaluation success rate."""
    from hydra.core.hydra_config import HydraConfig

    from hermpdqn.app.checkpoint import CheckpointError
    from hermpdqn.app.config import ConfigError
    from hermpdqn.app.trainer import run_training

    global _exit_code
    hc = HydraConfig.get()
    try:
        result = run_training(cfg, run_dir=hc.runtime.output_dir, sweep_dir=_sweep_dir(hc))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        _exit_code = 2
        return float("nan")
    except CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        _exit_code = 1
        return float("nan")
    if result.interrupted:
        print(
            f"interrupted by {result.interrupted} after {result.episodes} episodes; checkpoint: "
            f"{result.checkpoint}\nresume with: python -m hermpdqn.train resume={result.run_dir} "
            "(plus the same overrides)",
            file=sys.stderr,
        )
        _exit_code = 128 + int(getattr(signal, result.interrupted))
        return float("nan")
    final = result.final_eval
    if final is not None:
        print(
            f"[{cfg.algo} {cfg.env.name} seed {cfg.seed}] final greedy evaluation "
            f"({final['networks']} networks) over {final['episodes']} episodes: success rate "
            f"{final['success_rate']:.3f} "
            f"(failed terminal {final['failure_rate']:.3f}, timeout {final['timeout_rate']:.3f}), "
            f"mean reward {final['mean_reward']:.2f}, mean length {final['mean_length']:.1f}"
        )
    print(f"run directory: {result.run_dir}")
    for plot in result.plots:
        print(f"plot: {plot}")
    if result.wandb_dir:
        print(
            f"W&B offline files: {result.wandb_dir} (upload with `wandb sync {result.wandb_dir}`)"
        )
    return float("nan") if final is None else float(final["success_rate"])


def _sweep_dir(hc: object) -> str | None:
    from hydra.types import RunMode

    if hc.mode == RunMode.MULTIRUN:  # type: ignore[attr-defined]
        return str(hc.sweep.dir)  # type: ignore[attr-defined]
    return None


if __name__ == "__main__":
    sys.argv = [sys.argv[0], *expand_ranges(sys.argv[1:])]
    main()
    sys.exit(_exit_code)
