"""Every script in examples/ runs unchanged from a fresh install, on a tiny budget."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
# A tiny budget, eager update (nothing to compile), a short evaluation.
TINY = ["6", "optim.compile_update=false", "eval_episodes=20", "eval.interval_episodes=3",
        "eval.episodes=10", "num_envs=2", "progress=false"]  # fmt: skip


def test_there_are_examples() -> None:
    assert {p.name for p in EXAMPLES} >= {
        "double_q_loss.py", "final_only_buffer.py", "plain_torchrl_buffer.py", "train_and_plot.py",
    }  # fmt: skip


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(script: Path, tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "examples"), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, str(script), *TINY], cwd=tmp_path, env=env,
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "success rate" in proc.stdout
    assert list(tmp_path.glob("outputs/*/*/eval.json")), "the example wrote no run directory"
