"""Running the real entry points in tests: the environment they get and a tiny budget."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TINY = [
    "experiment=paper", "num_envs=2", "logger=none", "episodes=4", "eval_episodes=10",
    "eval.interval_episodes=0", "optim.updates_per_episode=2", "optim.learning_starts=32",
    "optim.batch_size=32", "replay.capacity=1000", "progress=false",
]  # fmt: skip
"""The paper's protocol on a tiny budget (eager updates: nothing to compile); a test appends
what it needs (a later override of a key wins)."""


def cli_env(*paths: Path | str, **extra: str) -> dict[str, str]:
    """One torch thread, W&B off, the checkout (and ``paths``) importable."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled", **extra}
    env["PYTHONPATH"] = os.pathsep.join([*map(str, paths), str(ROOT), env.get("PYTHONPATH", "")])
    return env


def run_cli(
    module: str, *args: str, cwd: Path, paths: tuple[Path | str, ...] = (), **env: str
) -> subprocess.CompletedProcess[str]:
    """``python -m module args...`` to its end (5 minutes at most)."""
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=cwd, env=cli_env(*paths, **env), capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def start_cli(module: str, *args: str, cwd: Path, **env: str) -> subprocess.Popen[str]:
    """``python -m module args...`` in the background, its output piped."""
    return subprocess.Popen(
        [sys.executable, "-m", module, *args], cwd=cwd, env=cli_env(**env),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


TINY_DEFAULTS = (
    "logger=none", "progress=false", "num_envs=2", "eval.interval_episodes=0",
    "optim.updates_per_episode=2", "optim.learning_starts=32", "optim.batch_size=32",
    "replay.capacity=2000", "episodes=3", "eval_episodes=20",
)  # fmt: skip
"""The defaults (compiled update included) on a tiny budget, for in-process runs."""


def train_in_process(run_dir: Path, *overrides: str):
    """``python -m hermpdqn.train overrides... hydra.run.dir=run_dir`` in this process (the
    same composition and ``run_training``, without paying the CLI's imports): for a test whose
    subject is not the CLI itself. Returns the run's ``TrainResult``."""
    from hydra import compose, initialize_config_dir

    from hermpdqn.app.config import register_configs
    from hermpdqn.app.trainer import run_training

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=list(overrides))
    return run_training(cfg, run_dir=run_dir, overrides=list(overrides))
