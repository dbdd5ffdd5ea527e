"""The compiled update's two speed options, timed against the plain compiled update.

For the direct (128, 64) and relay (256, 128, 64) networks at batch 128, one torch thread:

- ``optim.matmul_precision``: ms per compiled gradient step with every product in float32
  against the large products in bfloat16 (``hermpdqn.objectives._fused.BF16_MIN_MACS``);
- ``optim.steps_per_call``: ms per gradient step through ``PDQNUpdater.step_many`` on an
  episode's worth of minibatches (U = 40 direct, 10 relay), one step per compiled call against
  four, in the task's precision of the fast configuration (direct float32, relay bfloat16);
- the products alone: float32 against bfloat16 (inputs already bfloat16) for the shapes that
  decide ``BF16_MIN_MACS``, including the transposed weights the update multiplies by.

Variants of one measurement are interleaved (one block of each per repeat, medians over the
repeats, and the median of the per-repeat ratios), so that load from other processes on the
shared cores hits them alike; the first call of each compiled variant (its compilation, or its
load from inductor's cache) is timed separately and excluded.

Run: ``python -m benchmarks.update_variants [--quick]``; writes its RESULTS.md section
``update_variants``. About 3-5 minutes on the 2-core machine with a warm inductor cache
(``--quick``: about 1-2).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from benchmarks._results import update_section
from benchmarks.update_throughput import BATCH, SETUPS, make_batch, make_updater

PRODUCTS = (
    # (m, k, n, weight transposed): x[m, k] @ W[n, k]^T as the forward passes multiply, or
    # a[m, k] @ b[k, n] as the backward passes do.
    (512, 256, 128, True),
    (384, 128, 256, False),
    (128, 128, 256, False),
    (512, 128, 64, True),
    (384, 64, 128, False),
    (64, 128, 128, False),
    (128, 14, 256, True),
)


def interleaved(fns: dict[str, Callable[[], float]], repeats: int) -> dict[str, list[float]]:
    """Per-repeat measurements of each ``fn`` (each returns one timing), interleaved."""
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            out[name].append(fn())
    return out


def ratio(a: list[float], b: list[float]) -> float:
    """Median over repeats of a/b."""
    return statistics.median(x / y for x, y in zip(a, b, strict=True))


def step_timer(updater, batches, steps: int) -> Callable[[], float]:
    """ms per gradient step of ``steps`` one-step calls, cycling through ``batches``."""

    def run() -> float:
        t0 = time.perf_counter()
        for i in range(steps):
            updater.step(batches[i % len(batches)])
        return (time.perf_counter() - t0) / steps * 1e3

    return run


def many_timer(updater, batches, episodes: int) -> Callable[[], float]:
    """ms per gradient step of ``episodes`` calls of step_many on ``batches`` (one episode)."""

    def run() -> float:
        t0 = time.perf_counter()
        for _ in range(episodes):
            updater.step_many(batches)
        return (time.perf_counter() - t0) / (episodes * len(batches)) * 1e3

    return run


def first_call(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def product_timer(m: int, k: int, n: int, transposed: bool, dtype: torch.dtype, calls: int):
    a = torch.randn(m, k).to(dtype)
    b = torch.randn(n, k).to(dtype).t() if transposed else torch.randn(k, n).to(dtype)

    def run() -> float:
        t0 = time.perf_counter()
        for _ in range(calls):
            torch.mm(a, b)
        return (time.perf_counter() - t0) / calls * 1e6

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args()
    torch.set_num_threads(1)
    repeats = 5 if args.quick else 9
    lines = [
        f"One torch thread, batch {BATCH}, compiled fused update (`compile_step=True`); medians "
        f"over {repeats} interleaved repeats; ratio = median of the per-repeat ratios.",
        "",
        "| network | measurement | baseline (ms / step) | option (ms / step) | ratio | first "
        "calls (s: baseline, option) |",
        "|---|---|---|---|---|---|",
    ]
    for task, cfg in SETUPS.items():
        k = len(cfg["slots"])
        u = 40 if task == "direct" else 10
        batches = [make_batch(BATCH, cfg["obs_dim"], k) for _ in range(u)]
        steps = 50 if args.quick else 200

        f32 = make_updater(task, compile_step=True)
        bf16 = make_updater(task, compile_step=True, matmul_precision="bfloat16")
        firsts = [first_call(lambda up=up, b=batches: up.step(b[0])) for up in (f32, bf16)]
        res = interleaved(
            {"f32": step_timer(f32, batches, steps), "bf16": step_timer(bf16, batches, steps)},
            repeats,
        )
        lines.append(
            f"| {task} | `matmul_precision`: float32 -> bfloat16 | "
            f"{statistics.median(res['f32']):.3f} | {statistics.median(res['bf16']):.3f} | "
            f"{ratio(res['bf16'], res['f32']):.3f} | {firsts[0]:.1f}, {firsts[1]:.1f} |"
        )

        precision = "float32" if task == "direct" else "bfloat16"
        one = make_updater(task, compile_step=True, matmul_precision=precision)
        four = make_updater(task, matmul_precision=precision)
        four._fused.compile(steps_per_call=4)
        firsts = [first_call(lambda up=up, b=batches: up.step_many(b)) for up in (one, four)]
        episodes = 2 if args.quick else (5 if task == "direct" else 20)
        res = interleaved(
            {
                "one": many_timer(one, batches, episodes),
                "four": many_timer(four, batches, episodes),
            },
            repeats,
        )
        lines.append(
            f"| {task} | `steps_per_call` ({precision}, U = {u}): 1 -> 4 | "
            f"{statistics.median(res['one']):.3f} | {statistics.median(res['four']):.3f} | "
            f"{ratio(res['four'], res['one']):.3f} | {firsts[0]:.1f}, {firsts[1]:.1f} |"
        )

    calls = 300 if args.quick else 1000
    lines += [
        "",
        "The products alone (µs per `torch.mm`, inputs already in the dtype; `W^T`: the weight "
        "transposed, as the forward passes multiply by it):",
        "",
        "| product | multiply-adds | float32 (µs) | bfloat16 (µs) | ratio |",
        "|---|---|---|---|---|",
    ]
    for m, kk, n, transposed in PRODUCTS:
        res = interleaved(
            {
                "f32": product_timer(m, kk, n, transposed, torch.float32, calls),
                "bf16": product_timer(m, kk, n, transposed, torch.bfloat16, calls),
            },
            repeats,
        )
        shape = f"{m}x{kk} @ " + (f"({n}x{kk})^T" if transposed else f"{kk}x{n}")
        lines.append(
            f"| {shape} | {m * kk * n / 2**20:.2f} M | {statistics.median(res['f32']):.1f} | "
            f"{statistics.median(res['bf16']):.1f} | {ratio(res['bf16'], res['f32']):.2f} |"
        )
    update_section("update_variants", "The compiled update's speed options", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
