"""The compiled update's two speed options, timed against the plain compiled update.

For the direct (128, 64) and relay (256, 128, 64) networks at batch 128, one torch thread:

- ``optim.matmul_precision``: ms per compiled gradient step with every product in float32
  against the large products in bfloat16 (``hermpdqn.objectives._fused.BF16_MIN_MACS``);
- ``optim.steps_per_call``: ms per gradient step through ``PDQNUpdater.step_many`` on an
  episode's worth of minibatches (U = 40 direct, 10 relay), one step per compiled call against
  four, in the task's precision of the fast configuration (direct float32, relay bfloat16);
- the products alone: float32 against bfloat16 (inputs already bfloat16) for the shapes that
  decide ``BF16_MIN_MACS``, including the transposed weights the update multiplies by;
- the narrow float32 products in both orientations: a first layer's weight gradient as
  ``dzᵀ·a`` against ``(aᵀ·dz)ᵀ`` (``FusedPDQNStep._weight_grad``) and the action parameters'
  gradient ``dz·W_p`` with the strided row-major slice ``W_p`` against a column-major copy
  (``FusedPDQNStep._param_grad``), the shapes of the relay and direct networks.

Variants of one measurement are interleaved (one block of each per repeat, medians over the
repeats, and the median of the per-repeat ratios), so that load from other processes on the
shared cores hits them alike; the first call of each compiled variant (its compilation, or its
load from inductor's cache) is timed separately and excluded.

Run: ``python -m benchmarks.update_variants [--quick] [--section-tag TAG]``; writes its RESULTS.md
section ``update_variants`` (``update_variants_<TAG>`` with a tag, e.g. another CPU's). About 3-5 minutes on the 2-core machine with a warm inductor cache
(``--quick``: about 1-2).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from benchmarks._results import check_section_tag, update_section
from benchmarks.update_throughput import BATCH, SETUPS, make_batch, make_updater
from hermpdqn.objectives._fused import FusedPDQNStep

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


class PlainOrientationStep(FusedPDQNStep):
    """The fused step with its narrow products as written: ``dzᵀ·a`` and the strided ``W_p``
    (the baseline of the reoriented products the update takes)."""

    def _weight_grad(self, dz: torch.Tensor, a: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        return self._mm(dz.t(), a, out=out)

    def _param_grad(self, dz: torch.Tensor, w_params: torch.Tensor) -> torch.Tensor:
        return self._mm(dz, w_params)


ORIENTATIONS = (
    # (rows B, units H, inputs I): a first layer's weight gradient [H, I] from dz [B, H], a [B, I]
    (128, 256, 15),
    (128, 256, 17),
    (128, 128, 14),
)
PARAM_GRADS = (
    # (rows R, units H, parameters P, weight columns): dz [R, H] @ W[:, -P:] of a W [H, columns]
    (256, 256, 2, 17),
    (256, 128, 2, 16),
)


def weight_grad_timer(b: int, h: int, i: int, transposed: bool, calls: int):
    """µs per ``dzᵀ·a`` (``transposed=False``) or ``(aᵀ·dz)ᵀ`` into a contiguous [H, I]."""
    dz, a, out = torch.randn(b, h), torch.randn(b, i), torch.empty(h, i)

    def run() -> float:
        t0 = time.perf_counter()
        for _ in range(calls):
            if transposed:
                out.copy_(torch.mm(a.t(), dz).t())
            else:
                torch.mm(dz.t(), a, out=out)
        return (time.perf_counter() - t0) / calls * 1e6

    return run


def param_grad_timer(r: int, h: int, p: int, cols: int, column_major: bool, calls: int):
    """µs per ``dz @ W[:, -p:]``, the slice as is or copied column-major first."""
    dz, w = torch.randn(r, h), torch.randn(h, cols)

    def run() -> float:
        t0 = time.perf_counter()
        for _ in range(calls):
            wp = w[:, cols - p :]
            torch.mm(dz, wp.t().contiguous().t() if column_major else wp)
        return (time.perf_counter() - t0) / calls * 1e6

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument(
        "--section-tag",
        default=None,
        help="its own RESULTS.md section update_variants_<TAG> (e.g. the CPU's name)",
    )
    args = parser.parse_args()
    check_section_tag(args.section_tag)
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

        # The narrow products as written (dzᵀ·a, the strided W_p) against the reoriented ones
        # the update uses, in the task's fast configuration (4 steps per call).
        plain = make_updater(task, matmul_precision=precision)
        plain._fused.__class__ = PlainOrientationStep
        plain._fused.compile(steps_per_call=4)
        firsts = [first_call(lambda up=up, b=batches: up.step_many(b)) for up in (plain, four)]
        res = interleaved(
            {
                "plain": many_timer(plain, batches, episodes),
                "four": many_timer(four, batches, episodes),
            },
            repeats,
        )
        lines.append(
            f"| {task} | narrow products ({precision}, 4 steps per call): as written -> "
            f"reoriented | {statistics.median(res['plain']):.3f} | "
            f"{statistics.median(res['four']):.3f} | {ratio(res['four'], res['plain']):.3f} | "
            f"{firsts[0]:.1f}, {firsts[1]:.1f} |"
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
    lines += [
        "",
        "The narrow float32 products in both orientations (µs; `FusedPDQNStep._weight_grad` "
        "takes the second where 4·I <= H, `_param_grad` always the second):",
        "",
        "| product | as written (µs) | reoriented (µs) | ratio |",
        "|---|---|---|---|",
    ]
    for b, h, i in ORIENTATIONS:
        res = interleaved(
            {
                "plain": weight_grad_timer(b, h, i, False, calls),
                "reoriented": weight_grad_timer(b, h, i, True, calls),
            },
            repeats,
        )
        lines.append(
            f"| weight gradient [{h}x{i}]: dzᵀ·a -> (aᵀ·dz)ᵀ, B = {b} | "
            f"{statistics.median(res['plain']):.1f} | {statistics.median(res['reoriented']):.1f} "
            f"| {ratio(res['reoriented'], res['plain']):.2f} |"
        )
    for r, h, p, cols in PARAM_GRADS:
        res = interleaved(
            {
                "plain": param_grad_timer(r, h, p, cols, False, calls),
                "reoriented": param_grad_timer(r, h, p, cols, True, calls),
            },
            repeats,
        )
        lines.append(
            f"| parameter gradient {r}x{h} @ W[:, -{p}:] of W [{h}x{cols}]: row-major slice -> "
            f"column-major copy | {statistics.median(res['plain']):.1f} | "
            f"{statistics.median(res['reoriented']):.1f} | "
            f"{ratio(res['reoriented'], res['plain']):.2f} |"
        )
    name, title = "update_variants", "The compiled update's speed options"
    if args.section_tag:
        name, title = f"{name}_{args.section_tag}", f"{title} ({args.section_tag})"
    update_section(name, title, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
