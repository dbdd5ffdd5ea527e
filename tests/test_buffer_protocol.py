"""The trainer's buffer contract (hermpdqn.data.ReplayBufferProtocol) and PlainReplay, a plain
torchrl buffer behind it: the same episode bookkeeping as the hindsight buffer, seeded sampling,
exact state round trips, one-line errors for a buffer that lacks a method."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from hermpdqn.data import (
    HindsightReplayBuffer,
    PlainReplay,
    ReplayBufferProtocol,
    check_replay_buffer,
)
from hermpdqn.data.protocol import ReplayBufferError
from tests.test_replay import compute_reward, make_batches

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("num_envs", [1, 3])
def test_plain_replay_reports_the_same_episodes_as_the_hindsight_buffer(num_envs: int) -> None:
    batches, _ = make_batches(num_envs, frames=4, num_batches=12)
    plain = PlainReplay(capacity=10_000, batch_size=8, seed=0)
    hindsight = HindsightReplayBuffer(
        capacity=10_000, compute_reward=compute_reward, strategy="none", seed=0
    )
    for batch in batches:
        a, b = plain.extend_trajectories(batch), hindsight.extend_trajectories(batch)
        assert a.num_episodes == b.num_episodes
        for field in ("lengths", "successes", "returns", "env_ids"):
            assert torch.equal(getattr(a, field), getattr(b, field)), field
    # Every step is stored at once (the hindsight buffer stores complete episodes only).
    assert len(plain) == sum(b.numel() for b in batches)


def test_plain_replay_samples_are_seeded_and_survive_a_state_round_trip() -> None:
    batches, _ = make_batches(2, frames=5, num_batches=6)

    def filled(seed: int) -> PlainReplay:
        rb = PlainReplay(capacity=10_000, batch_size=16, seed=seed)
        for b in batches:
            rb.extend_trajectories(b)
        return rb

    a, b, c = filled(0), filled(0), filled(1)
    assert torch.equal(a.sample(16)["observation"], b.sample(16)["observation"])
    assert not torch.equal(filled(0).sample(16)["observation"], c.sample(16)["observation"])
    state = a.state_dict()
    d = PlainReplay(capacity=10_000, batch_size=16, seed=5)
    d.load_state_dict(state)
    assert len(d) == len(a)
    assert torch.equal(a.sample(16)["observation"], d.sample(16)["observation"])


def test_both_buffers_satisfy_the_protocol_and_a_partial_one_is_named() -> None:
    hindsight = HindsightReplayBuffer(capacity=100, compute_reward=compute_reward, seed=0)
    for rb in (PlainReplay(capacity=100), hindsight):
        assert isinstance(rb, ReplayBufferProtocol)
        check_replay_buffer(rb)

    class NoSample:
        def extend_trajectories(self, batch): ...
        def __len__(self) -> int:
            return 0

    with pytest.raises(ReplayBufferError, match="lacks sample, state_dict, load_state_dict"):
        check_replay_buffer(NoSample(), "replay._target_=my.NoSample")


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(cwd), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-m", "hermpdqn.train", *args],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


TINY = [
    "experiment=paper", "num_envs=2", "logger=none", "episodes=6", "eval_episodes=10",
    "eval.interval_episodes=0", "optim.updates_per_episode=3", "optim.learning_starts=32",
    "optim.batch_size=32", "replay.capacity=1000", "progress=false",
]  # fmt: skip


def test_plain_replay_plugs_in_with_one_override(tmp_path: Path) -> None:
    proc = _cli(
        *TINY,
        "replay._target_=hermpdqn.data.PlainReplay",
        f"hydra.run.dir={tmp_path}/r",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "final greedy evaluation" in proc.stdout


def test_a_buffer_lacking_a_method_fails_before_training_in_one_line(tmp_path: Path) -> None:
    (tmp_path / "mybuf.py").write_text(
        "class NoSample:\n"
        "    def __init__(self, **kw): pass\n"
        "    def extend_trajectories(self, batch): ...\n"
        "    def __len__(self): return 0\n"
        "    def state_dict(self): return {}\n"
        "    def load_state_dict(self, state): ...\n"
    )
    proc = _cli(
        *TINY, "replay._target_=mybuf.NoSample", f"hydra.run.dir={tmp_path}/r", cwd=tmp_path
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert "replay._target_=mybuf.NoSample" in line and "lacks sample" in line
