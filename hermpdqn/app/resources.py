"""What a run will need, in memory and on disk, checked against what the machine has before
anything is built.

The schema's range checks (:mod:`hermpdqn.app.config`) accept any positive size; whether
``num_envs=1000000000`` or ``episodes=10**12`` can run depends on the machine. Here each size is
turned into the bytes it costs, from one real step of the configured environment (so a change to
an observation or a stored key changes the estimate with it):

- the replay buffer: ``replay.capacity`` slots of one transition and the sampler's per-slot
  bookkeeping;
- the staging ring of partial episodes: ``num_envs`` × the ring length for episodes of
  ``env.max_steps`` steps (a whole episode of every env waits there until it completes);
- the collector's batch and carrier: ``num_envs`` × (``steps_per_batch`` + 1) transitions;
- the evaluation rollouts: ``eval.num_envs`` × ``env.eval_max_steps`` transitions, held whole
  while an evaluation round is scored;
- on disk, ``metrics.jsonl`` (one record every ``log_interval_episodes`` episodes) and the
  checkpoint with its buffer, written beside the previous one before it replaces it.

The torch, torchrl and interpreter floor is not in the estimate (benchmarks/memory.py measures it
and the whole run's peak beside this estimate).
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from hermpdqn.app.config import ConfigError, TrainConfig
from hermpdqn.data.staging import ring_length_for

# The sampler's per-slot episode bookkeeping (hermpdqn.data.buffer.EpisodeSampler): four int32
# and two int64 fields.
BOOKKEEPING_BYTES_PER_SLOT = 4 * 4 + 2 * 8
# One metrics.jsonl record with its train, loss, counter and speed fields is about 1 kB; the
# estimate takes a margin above it.
METRICS_RECORD_BYTES = 1500


@dataclass(frozen=True)
class RunNeeds:
    """Bytes a run will hold in memory, per part, and write to disk."""

    transition_bytes: int
    replay_bytes: int
    staging_bytes: int
    collector_bytes: int
    eval_bytes: int
    metrics_bytes: int
    checkpoint_bytes: int

    @property
    def memory_bytes(self) -> int:
        return self.replay_bytes + self.staging_bytes + self.collector_bytes + self.eval_bytes

    @property
    def disk_bytes(self) -> int:
        # The new checkpoint is written beside the old one, then replaces it.
        return self.metrics_bytes + 2 * self.checkpoint_bytes


def transition_bytes(cfg: TrainConfig) -> int:
    """Bytes of one transition as the collector hands it out (observation, action, reward, done
    flags, goals, and the next step's keys), from one real step of a one-env instance of the
    configured environment."""
    from hermpdqn.app import factory

    env = factory.make_env(cfg, num_envs=1, training=True)
    td = env.rand_step(env.reset())
    return int(td.bytes()) // int(td.numel())


def estimate_needs(cfg: TrainConfig) -> RunNeeds:
    """What the run of ``cfg`` will need (see the module docstring for each part)."""
    per = transition_bytes(cfg)
    replay = cfg.replay.capacity * (per + BOOKKEEPING_BYTES_PER_SLOT)
    log_records = math.ceil(cfg.episodes / cfg.log_interval_episodes)
    if cfg.eval.interval_episodes:
        log_records += math.ceil(cfg.episodes / cfg.eval.interval_episodes)
    return RunNeeds(
        transition_bytes=per,
        replay_bytes=replay,
        staging_bytes=cfg.num_envs * ring_length_for(cfg.env.max_steps, cfg.steps_per_batch) * per,
        collector_bytes=cfg.num_envs * (cfg.steps_per_batch + 1) * per,
        eval_bytes=cfg.eval.num_envs * cfg.env.eval_max_steps * per,
        metrics_bytes=log_records * METRICS_RECORD_BYTES,
        checkpoint_bytes=replay if cfg.checkpoint.keep_buffer else 0,
    )


def available_memory() -> int | None:
    """Bytes of memory this process can still take: the kernel's MemAvailable, capped by the
    cgroup's limit where one is set (a container, a Slurm job); None where neither is readable."""
    candidates = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                candidates.append(int(line.split()[1]) * 1024)
    except OSError:
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
            candidates.append(max(int(limit) - used, 0))
    except (OSError, ValueError):
        pass
    return min(candidates) if candidates else None


def free_disk(path: str | os.PathLike[str]) -> int | None:
    """Free bytes on the file system that holds ``path`` (its nearest existing parent)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def format_bytes(n: float) -> str:
    """``1536`` -> ``'1.5 KiB'``."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def check_run_fits(
    cfg: TrainConfig,
    run_dir: str | os.PathLike[str],
    *,
    memory: int | None = None,
    disk: int | None = None,
) -> RunNeeds:
    """Raise :class:`ConfigError` naming the size that does not fit, with the estimate, before
    anything large is built. ``memory`` / ``disk``: what is available (default: this machine's,
    :func:`available_memory` and :func:`free_disk` of ``run_dir``)."""
    needs = estimate_needs(cfg)
    memory = available_memory() if memory is None else memory
    disk = free_disk(run_dir) if disk is None else disk
    if memory is not None and needs.memory_bytes > memory:
        parts = {
            "replay.capacity": needs.replay_bytes,
            "num_envs": needs.staging_bytes + needs.collector_bytes,
            "eval.num_envs": needs.eval_bytes,
        }
        key = max(parts, key=parts.__getitem__)
        value = {"replay.capacity": cfg.replay.capacity, "num_envs": cfg.num_envs}.get(
            key, cfg.eval.num_envs
        )
        raise ConfigError(
            f"invalid config value {key}={value!r}: the run would need about "
            f"{format_bytes(needs.memory_bytes)} of memory (replay buffer "
            f"{format_bytes(needs.replay_bytes)}, training envs and their episodes "
            f"{format_bytes(needs.staging_bytes + needs.collector_bytes)}, evaluation rollouts "
            f"{format_bytes(needs.eval_bytes)}; {needs.transition_bytes} B per transition) and "
            f"{format_bytes(memory)} is available; lower {key}"
        )
    if disk is not None and needs.disk_bytes > disk:
        if needs.metrics_bytes >= 2 * needs.checkpoint_bytes:
            key, value, fix = (
                "episodes",
                cfg.episodes,
                "lower episodes or raise log_interval_episodes",
            )
        else:
            key, value = "replay.capacity", cfg.replay.capacity
            fix = "lower replay.capacity or set checkpoint.keep_buffer=false"
        raise ConfigError(
            f"invalid config value {key}={value!r}: the run would write about "
            f"{format_bytes(needs.disk_bytes)} (metrics.jsonl {format_bytes(needs.metrics_bytes)}, "
            f"checkpoints {format_bytes(2 * needs.checkpoint_bytes)}) and the disk holding "
            f"{str(Path(run_dir))!r} has {format_bytes(disk)} free; {fix}"
        )
    return needs


def rss_bytes() -> int:
    """This process's resident memory now (Linux ``/proc/self/statm``; 0 where unreadable)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return 0
    return pages * os.sysconf("SC_PAGE_SIZE")


def peak_rss_bytes() -> int:
    """The largest resident memory this process has had over its life (``ru_maxrss``): in a
    sweep's worker process, over every job it has run so far."""
    import resource
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024  # bytes on macOS, KiB on Linux
