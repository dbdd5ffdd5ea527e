"""Replay throughput: sampling with hindsight relabelling vs without, and write costs.

One buffer (capacity 150 000, relay-task keys) is filled through the collector write path
(``extend_trajectories`` on [N, T] batches); then batches of 128 are sampled with the
relabeller set to ``future`` (k = 4), ``future`` + goal switching, and ``none`` in
interleaved repeats (same storage, same data), reporting medians. Goal: relabelled sampling
costs at most 2x plain sampling.

Write cost per collector call: ``extend_trajectories`` on [N, T] batches for N in (1, 8, 64) and
T in (1, 10), once on a stream where no episode ends (the common call) and once on a stream of
20-step episodes staggered across envs (every env ends one every 20 steps, so a call completes
N T / 20 episodes on average). "µs / episode written" is the extra cost of a call that
completes episodes over a call that completes none, per episode (medians).

    python benchmarks/replay_throughput.py [--quick] [--write-only]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._results import update_section
from hermpdqn.data import HindsightRelabeller, HindsightReplayBuffer

RADIUS = 0.06


def compute_reward(achieved: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
    """The relay env's rule (eqs. 6-7): 0 within the goal radius, else -1."""
    far = torch.linalg.vector_norm(achieved - desired, dim=-1, keepdim=True) >= RADIUS
    return -far.to(torch.float32)


def collector_batch(n: int, t: int, g: torch.Generator, obs_dim: int = 10) -> TensorDict:
    """Random relay-shaped collector output [n, t], episodes ending with probability 1/60."""

    def state() -> dict[str, torch.Tensor]:
        return {
            "position": torch.rand(n, t, 2, generator=g),
            "speed": torch.rand(n, t, 1, generator=g),
            "heading": torch.rand(n, t, 1, generator=g),
            "target": torch.rand(n, t, 2, generator=g),
            "supply": torch.rand(n, t, 2, generator=g),
            "carrying": torch.rand(n, t, 1, generator=g) < 0.5,
        }

    done = torch.rand(n, t, 1, generator=g) < 1 / 60
    success = done & (torch.rand(n, t, 1, generator=g) < 0.5)
    return TensorDict(
        {
            "observation": torch.rand(n, t, obs_dim, generator=g),
            "achieved_goal": torch.rand(n, t, 2, generator=g),
            "desired_goal": torch.rand(n, t, 2, generator=g),
            "action": {
                "action_type": torch.randint(3, (n, t), generator=g),
                "action_params": torch.rand(n, t, 2, generator=g),
            },
            "state": state(),
            "collector": {"traj_ids": torch.zeros(n, t, dtype=torch.int64)},
            "next": {
                "observation": torch.rand(n, t, obs_dim, generator=g),
                "achieved_goal": torch.rand(n, t, 2, generator=g),
                "desired_goal": torch.rand(n, t, 2, generator=g),
                "state": state(),
                "reward": torch.where(success, 0.0, -1.0),
                "terminated": success,
                "truncated": done & ~success,
                "done": done,
                "success": success,
            },
        },
        [n, t],
    )


EPISODE_LEN = 20


def _set_done(batch: TensorDict, done: torch.Tensor) -> None:
    """Overwrite the batch's end flags in place: ``done`` [n, t] ends, half of them successes."""
    d = done.unsqueeze(-1)
    success = d & (torch.arange(d.shape[0]).view(-1, 1, 1) % 2 == 0)
    nxt = batch.get("next")
    nxt.set_("done", d)
    nxt.set_("terminated", success)
    nxt.set_("truncated", d & ~success)
    nxt.set_("success", success)


def write_cost(n: int, t: int, calls: int, *, ends: bool) -> tuple[list[float], list[int]]:
    """Seconds and completed episodes of each timed ``extend_trajectories`` call on one stream."""
    g = torch.Generator().manual_seed(n * 100 + t)
    pool = [collector_batch(n, t, g) for _ in range(4)]
    rb = HindsightReplayBuffer(capacity=150_000, compute_reward=compute_reward, seed=0)
    warmup = 2 * EPISODE_LEN // t + 5
    # Env e's episode ends at global steps s with (s + 7 e) % EPISODE_LEN == EPISODE_LEN - 1.
    offset = (7 * torch.arange(n)).view(-1, 1) % EPISODE_LEN
    times, episodes = [], []
    for call in range(warmup + calls):
        batch = pool[call % len(pool)]
        steps = call * t + torch.arange(t).view(1, -1)
        done = ((steps + offset) % EPISODE_LEN == EPISODE_LEN - 1) & ends
        _set_done(batch, done)
        t0 = time.perf_counter()
        out = rb.extend_trajectories(batch)
        dt = time.perf_counter() - t0
        if call >= warmup:
            times.append(dt)
            episodes.append(out.num_episodes)
    return times, episodes


def write_cost_table(calls: int, min_episodes: int) -> list[str]:
    """Medians per (N, T): quiet calls, completing calls, and the extra cost per episode."""
    lines = [
        "| N envs | T steps | µs / call, no episode ends | µs / call that completes episodes "
        "| episodes / such call | µs / episode written |",
        "|---|---|---|---|---|---|",
    ]
    for n in (1, 8, 64):
        for t in (1, 10):
            quiet, _ = write_cost(n, t, calls, ends=False)
            # Enough calls for min_episodes completed episodes (N T / EPISODE_LEN per call).
            busy_calls = max(calls, -(-min_episodes * EPISODE_LEN // (n * t)))
            busy, eps = write_cost(n, t, busy_calls, ends=True)
            base = statistics.median(quiet)
            completing = [(dt, k) for dt, k in zip(busy, eps, strict=True) if k]
            per_call = statistics.median(dt for dt, _ in completing)
            per_episode = statistics.median((dt - base) / k for dt, k in completing)
            mean_k = statistics.fmean(k for _, k in completing)
            lines.append(
                f"| {n} | {t} | {base * 1e6:.0f} | {per_call * 1e6:.0f} | {mean_k:.1f} "
                f"| {per_episode * 1e6:.0f} |"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    parser.add_argument(
        "--write-only", action="store_true", help="only the write cost per collector call"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    write_calls, min_episodes = (60, 10) if args.quick else (400, 60)
    write_lines = [
        f"Write cost per collector call (`extend_trajectories` on [N, T], relay-task keys, "
        f"capacity 150000; medians over >= {write_calls} timed calls per stream and >= "
        f"{min_episodes} completed {EPISODE_LEN}-step episodes; µs / episode written = "
        f"(completing call - no-end call) / episodes it completed):",
        "",
        *write_cost_table(write_calls, min_episodes),
    ]
    if args.write_only:
        print("\n".join(write_lines))
        return
    capacity, batch, num_envs, frames = 150_000, 128, 16, 100
    repeats, calls = (3, 50) if args.quick else (7, 300)

    g = torch.Generator().manual_seed(0)
    rb = HindsightReplayBuffer(capacity=capacity, compute_reward=compute_reward, seed=0)
    batches = [
        collector_batch(num_envs, frames, g) for _ in range(capacity // (num_envs * frames) + 8)
    ]
    write_s, episodes = 0.0, 0
    for b in batches:
        t0 = time.perf_counter()
        episodes += rb.extend_trajectories(b).num_episodes
        write_s += time.perf_counter() - t0
    steps = len(rb)

    relabellers = {
        "none (plain replay)": HindsightRelabeller(compute_reward, strategy="none"),
        "future, k=4": HindsightRelabeller(compute_reward, strategy="future", k=4),
        "future, k=4, goal switching": HindsightRelabeller(
            compute_reward, strategy="future", k=4, goal_switching=True
        ),
    }
    # Minibatches per call: 1 is sample(batch); U > 1 is sample_minibatches(batch, U), how the
    # trainer draws an episode's U gradient steps (U = 10 for a 100-step relay episode, 40 direct).
    per_call = (1, 10, 40)
    times: dict[tuple[str, int], list[float]] = {
        (name, u): [] for name in relabellers for u in per_call
    }
    for _ in range(repeats):
        for name, relabeller in relabellers.items():
            rb.relabeller = relabeller
            for u in per_call:
                draw = (
                    (lambda: rb.sample(batch))
                    if u == 1
                    else (lambda u=u: rb.sample_minibatches(batch, u))
                )
                for _ in range(3):
                    draw()
                n = max(calls // u, 5)
                t0 = time.perf_counter()
                for _ in range(n):
                    draw()
                times[(name, u)].append((time.perf_counter() - t0) / (n * u))
    med_all = {key: statistics.median(ts) for key, ts in times.items()}
    med = {name: med_all[(name, 1)] for name in relabellers}
    plain = med["none (plain replay)"]

    lines = [
        f"Capacity {capacity}, buffer filled with {steps} transitions ({episodes} episodes, "
        f"{num_envs} envs x {frames} frames per write, relay-task keys), batch {batch}, "
        f"median of {repeats} repeats x {calls} samples.",
        "",
        "| sampling | µs / batch | transitions / s | cost vs plain | µs / batch, 10 per call "
        "| µs / batch, 40 per call | 40 per call vs plain one per call |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in med.items():
        m10, m40 = med_all[(name, 10)], med_all[(name, 40)]
        lines.append(
            f"| {name} | {m * 1e6:.0f} | {batch / m:,.0f} | {m / plain:.2f}x | {m10 * 1e6:.0f} "
            f"| {m40 * 1e6:.0f} | {m40 / plain:.2f}x |"
        )
    lines += [
        "",
        '"n per call": `sample_minibatches(128, n)`, one draw of n minibatches, as the trainer '
        "draws an episode's U gradient steps (U = 40 direct, 10 for a 100-step relay episode); "
        "µs per minibatch.",
    ]
    lines += [
        "",
        f"Write path (`extend_trajectories`, per-env episode assembly + bookkeeping + storage "
        f"write): {write_s / episodes * 1e6:.0f} µs per completed episode "
        f"({write_s / steps * 1e6:.1f} µs per transition).",
        "",
        *write_lines,
        "",
        "Goals: relabelled sampling at most 2x plain sampling; write cost per call far below "
        "1 ms and about independent of N when no episode ends, small per episode written.",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.quick:
        update_section("replay_throughput", "Replay throughput (hindsight relabelling)", body)


if __name__ == "__main__":
    main()
