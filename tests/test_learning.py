"""HER-MPDQN learns the direct task: a reduced-budget run through the real entry point must
clearly beat a uniformly random policy on the same 1000 fixed evaluation episodes.

Slow (about 3 minutes on 2 idle cores; longer when they are shared), so out of the default
suite: ``pytest -m slow tests/test_learning.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from hermpdqn import keys
from hermpdqn.app import factory
from hermpdqn.app.config import register_configs, validate
from hermpdqn.app.evaluation import evaluate_policy

ROOT = Path(__file__).resolve().parent.parent
# Budget and bar, measured on this 2-core machine (commit fa8ce0d, num_envs=8, 1000 episodes):
# final greedy success 0.203 (seed 0), 0.208 (seed 1), 0.242 (seed 20) over 1000 evaluation
# episodes, 156 s of CPU time per run; a uniformly random policy scores 0.025-0.031 on the same
# episodes. The paper's curve is far higher at this budget (0.69 at episode 1000); this test only
# guards "it learns", with a 2x margin below the measured seeds, not the paper's numbers.
EPISODES = 1000
NUM_ENVS = 8
SEED = 0
MIN_SUCCESS = 0.1
MIN_RATIO_TO_RANDOM = 3.0


class RandomPolicy(TensorDictModuleBase):
    """Uniform over the discrete actions, uniform parameters in [-1, 1]^2 (the random baseline)."""

    def __init__(self, num_actions: int, param_dim: int, seed: int = 0) -> None:
        super().__init__()
        self.in_keys = [keys.OBSERVATION]
        self.out_keys = [keys.ACTION_TYPE, keys.ACTION_PARAMS]
        self.num_actions, self.param_dim = num_actions, param_dim
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size
        td.set(keys.ACTION_TYPE, torch.randint(0, self.num_actions, n, generator=self.generator))
        params = torch.rand(*n, self.param_dim, generator=self.generator) * 2 - 1
        td.set(keys.ACTION_PARAMS, params)
        return td


def random_policy_success(env: str = "direct", episodes: int = 1000) -> float:
    """Success rate of the random policy on the training app's fixed evaluation episodes."""
    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = validate(compose("config", overrides=[f"env={env}", "logger=none"]))

    def make(n: int):
        return factory.make_env(cfg, num_envs=n, training=False)

    probe = make(1)
    result = evaluate_policy(
        RandomPolicy(probe.num_actions, probe.param_dim),
        make,
        episodes=episodes,
        seed=cfg.eval.seed,
        num_envs=cfg.eval.num_envs,
    )
    return float(result["success_rate"])


@pytest.mark.slow
def test_hermpdqn_beats_random_on_direct(tmp_path: Path) -> None:
    random_success = random_policy_success("direct")
    assert random_success < 0.06  # the baseline itself is what the docstring says

    run_dir = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="disabled")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hermpdqn.train",
            "env=direct",
            "algo=hermpdqn",
            f"seed={SEED}",
            f"episodes={EPISODES}",
            f"num_envs={NUM_ENVS}",
            "num_threads=1",
            "logger=none",
            "progress=false",
            "eval.interval_episodes=0",
            f"hydra.run.dir={run_dir}",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,  # generous: the cores may be shared
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    final = json.loads((run_dir / "eval.json").read_text())
    assert final["episodes"] == 1000
    assert final["success_rate"] >= MIN_SUCCESS, (final, f"random policy: {random_success}")
    assert final["success_rate"] >= MIN_RATIO_TO_RANDOM * random_success
