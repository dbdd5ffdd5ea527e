"""What a run will need (hermpdqn.app.resources): the estimate against the real buffer, and the
refusals of sizes that do not fit, in one line naming the key, before anything is built."""

from __future__ import annotations

import pytest

from hermpdqn.api import compose_config
from hermpdqn.app import factory
from hermpdqn.app.config import ConfigError, validate
from hermpdqn.app.resources import (
    BOOKKEEPING_BYTES_PER_SLOT,
    check_run_fits,
    estimate_needs,
    format_bytes,
)
from tests.cli import TINY, run_cli

GiB = 2**30


def _cfg(env: str, *overrides: str):
    return validate(compose_config(env=env, algo="hermpdqn", overrides=["logger=none", *overrides]))


@pytest.mark.parametrize("env", ["direct", "relay"])
def test_replay_estimate_matches_the_real_buffer(env: str) -> None:
    """The buffer's storage, allocated at full capacity on its first write, holds within 10 % of
    the estimate's bytes per slot."""
    cfg = _cfg(env, "replay.capacity=5000")
    train_env = factory.make_env(cfg, num_envs=4, training=True)
    replay = factory.make_replay(cfg, train_env)
    written = replay.extend_trajectories(train_env.rollout(300, break_when_any_done=False))
    assert written.num_episodes > 0
    storage = replay.storage._storage  # the storage's TensorDict (torchrl allocates it whole)
    actual = storage.bytes() + cfg.replay.capacity * BOOKKEEPING_BYTES_PER_SLOT
    needs = estimate_needs(cfg)
    assert needs.replay_bytes == pytest.approx(actual, rel=0.10)


def test_estimate_scales_with_each_size() -> None:
    base = estimate_needs(_cfg("direct"))
    double_envs = estimate_needs(_cfg("direct", "num_envs=32"))
    assert double_envs.staging_bytes == 2 * base.staging_bytes
    assert double_envs.replay_bytes == base.replay_bytes
    longer = estimate_needs(_cfg("direct", "episodes=20000"))
    assert longer.metrics_bytes == pytest.approx(10 * base.metrics_bytes, rel=0.01)
    no_buffer = estimate_needs(_cfg("direct", "checkpoint.keep_buffer=false"))
    assert no_buffer.checkpoint_bytes == 0


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("num_envs=1000000000", "num_envs"),
        ("replay.capacity=10000000000", "replay.capacity"),
        ("eval.num_envs=1000000000", "eval.num_envs"),
    ],
)
def test_memory_refusal_names_the_largest_part(override: str, key: str, tmp_path) -> None:
    with pytest.raises(ConfigError) as err:
        check_run_fits(_cfg("direct", override), tmp_path, memory=16 * GiB, disk=100 * GiB)
    message = str(err.value)
    assert message.startswith(f"invalid config value {key}=")
    assert "16.0 GiB is available" in message and f"lower {key}" in message
    assert "\n" not in message


def test_disk_refusal_names_episodes_or_the_buffer(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"episodes=1000000000000: .*metrics.jsonl .*TiB"):
        check_run_fits(_cfg("direct", "episodes=1000000000000"), tmp_path, disk=100 * GiB)
    with pytest.raises(ConfigError, match=r"replay.capacity=.*checkpoint.keep_buffer=false"):
        check_run_fits(_cfg("relay"), tmp_path, disk=10 * 2**20)
    # The defaults fit a small machine with room to spare.
    needs = check_run_fits(_cfg("relay"), tmp_path, memory=GiB, disk=GiB)
    assert needs.memory_bytes < 100 * 2**20


def test_format_bytes() -> None:
    assert format_bytes(512) == "512 B"
    assert format_bytes(1536) == "1.5 KiB"
    assert format_bytes(3 * GiB) == "3.0 GiB"


@pytest.mark.parametrize(
    ("override", "key"),
    [("num_envs=1000000000", "num_envs"), ("episodes=1000000000000", "episodes")],
)
def test_cli_refuses_sizes_that_do_not_fit(override: str, key: str, tmp_path) -> None:
    """Through the real entry point: exit 2, one line, and no run records."""
    run_dir = tmp_path / "run"
    proc = run_cli("hermpdqn.train", *TINY, override, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(errors) == 1 and errors[0].startswith(f"error: invalid config value {key}=")
    assert "Traceback" not in proc.stderr
    assert not (run_dir / "metrics.jsonl").exists()
    assert not (run_dir / "checkpoints").exists()
