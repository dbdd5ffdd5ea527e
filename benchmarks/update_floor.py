"""How close the update is to its compute floor: the matrix products of one gradient step alone.

Issue 6's speed goals (a 2000-episode direct run < 95 s, a 30 000-episode relay run < 10 min, two
runs side by side, one thread each) are dominated by the gradient steps (75 % of a direct run,
``profile_run.py``). This script asks how much of one step is unavoidable arithmetic at fp32: it
records every matrix product (``aten.mm``, ``addmm``, ``bmm``, ``baddbmm``) that one real fused
update step (:class:`~hermpdqn.objectives.PDQNUpdater`, multi-pass, the default) issues, with its
shapes, through a ``TorchDispatchMode`` (so the list is the code's, not typed in), then times

- the whole step (eager fused; ``--compile`` adds the compiled one),
- those matrix products alone, replayed on tensors of the same shapes,

interleaved in the same repeats, and reports the FLOPs per step, the achieved GFLOP/s, and the
floor that the products alone put under a whole run's gradient steps (budget x GEMM time). One
large square product gives the thread's sgemm peak for scale.

Run: ``python -m benchmarks.update_floor [--quick] [--compile]``; writes its RESULTS.md section.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from benchmarks._results import update_section
from benchmarks.update_throughput import (
    BATCH,
    SETUPS,
    make_batch,
    make_updater,
    timeit,
    timeit_many,
)

# Gradient steps of a full run at the paper's budgets when no finished run is at hand: direct
# 2000 episodes x U = 40; relay at most 30 000 x 10 (U = ⌊0.1·(T − 1)⌋ + 1 for a T-step
# episode, T <= 100), the count of a run whose episodes stay 100 steps long. A relay run that
# learns does fewer, so the median over the committed HER-MPDQN runs is used where they exist.
MAX_RUN_STEPS = {"direct": 80_000, "relay": 300_000}
GOAL_S = {"direct": 95.0, "relay": 600.0}
RESULTS_DIR = Path(__file__).resolve().parent / "results"


def run_steps(task: str, results_dir: Path = RESULTS_DIR) -> tuple[int, str]:
    """Gradient steps of a full HER-MPDQN run on ``task``: (count, where it comes from).

    The median ``updates`` of the committed full-budget HER-MPDQN runs
    (``benchmarks/results/hermpdqn-<task>-seed*.json``), else the budget's maximum.
    """
    counts = []
    for path in sorted(results_dir.glob(f"hermpdqn-{task}-seed*.json")):
        rec = json.loads(path.read_text())
        if rec.get("label") == "hermpdqn" and rec.get("paper_budget"):
            counts.append(int(rec["run"]["updates"]))
    if counts:
        return int(statistics.median(counts)), f"median of {len(counts)} HER-MPDQN runs"
    return MAX_RUN_STEPS[task], "budget maximum"


_aten = torch.ops.aten
# By overload packet, so that the ``out=`` variants (the fused step writes its weight gradients
# with ``torch.mm(..., out=...)``) are counted too.
_GEMMS = {
    _aten.mm: "mm",
    _aten.addmm: "addmm",
    _aten.bmm: "bmm",
    _aten.baddbmm: "baddbmm",
}


class GemmRecorder(TorchDispatchMode):
    """Records ``(op, batch, m, k, n)`` of every matrix product dispatched while active."""

    def __init__(self) -> None:
        super().__init__()
        self.products: list[tuple[str, int, int, int, int]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        name = _GEMMS.get(func.overloadpacket)
        if name is not None:
            a, b = (args[1], args[2]) if name in ("addmm", "baddbmm") else (args[0], args[1])
            if a.dim() == 3:
                self.products.append((name, a.shape[0], a.shape[1], a.shape[2], b.shape[2]))
            else:
                self.products.append((name, 1, a.shape[0], a.shape[1], b.shape[1]))
        return func(*args, **(kwargs or {}))


def flops(products: list[tuple[str, int, int, int, int]]) -> int:
    """2·b·m·k·n summed: the multiply-adds of the products (bias adds not counted)."""
    return sum(2 * b * m * k * n for _, b, m, k, n in products)


def replay_products(products: list[tuple[str, int, int, int, int]]):  # type: ignore[no-untyped-def]
    """A function running products of the recorded shapes on fixed random operands."""
    ops = []
    for _, b, m, k, n in products:
        if b == 1:
            x, y = torch.randn(m, k), torch.randn(k, n)
            out = torch.empty(m, n)
            ops.append((torch.mm, x, y, out))
        else:
            x, y = torch.randn(b, m, k), torch.randn(b, k, n)
            out = torch.empty(b, m, n)
            ops.append((torch.bmm, x, y, out))

    def run() -> None:
        for fn, x, y, out in ops:
            fn(x, y, out=out)

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="short run (fewer repeats)")
    parser.add_argument("--compile", action="store_true", help="also time the compiled step")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    n, repeats = (50, 3) if args.quick else (300, 7)

    big = torch.randn(512, 512)
    big_out = torch.empty(512, 512)
    t_big = timeit(lambda: torch.mm(big, big, out=big_out), max(n // 10, 5), repeats)
    peak = 2 * 512**3 / t_big / 1e9

    rows = []
    for task, cfg in SETUPS.items():
        k = len(cfg["slots"])
        batch = make_batch(BATCH, cfg["obs_dim"], k)
        variants = {"eager": {}, **({"compiled": {"compile_step": True}} if args.compile else {})}
        updaters = {name: make_updater(task, **kw) for name, kw in variants.items()}
        for name in updaters:
            updaters[name].step(batch)  # warm-up; compiles the compiled one
        recorder = GemmRecorder()
        with recorder:
            updaters["eager"].step(batch)
        products = recorder.products
        gemms = replay_products(products)
        fns = [lambda u=u, bt=batch: u.step(bt) for u in updaters.values()] + [gemms]
        times = dict(zip([*updaters, "gemms"], timeit_many(fns, n, repeats), strict=True))
        rows.append((task, products, times))

    lines = [
        f"Batch {BATCH}, one thread, multi-pass Q-network, the fused update "
        "(`PDQNUpdater`, the default); median ms over interleaved repeats. `GEMMs alone` replays "
        "the matrix products that one real step issued (recorded through a `TorchDispatchMode`, "
        "shapes below), nothing else. Floor = gradient steps of a full run x GEMM time: what the "
        "products alone cost a run at fp32 on one thread, before any collection, sampling or "
        f"element-wise work. sgemm peak of this thread (512x512x512): {peak:.0f} GFLOP/s.",
        "",
        "| task | matrix products | MFLOP / step | GEMMs alone (ms) | GFLOP/s | "
        + " | ".join(f"whole step, {v} (ms) | GEMM share, {v}" for v in variants)
        + " | gradient steps of a run | floor from GEMMs (s) | goal, whole run (s) |",
        "|---|---|---|---|---|" + "---|---|" * len(variants) + "---|---|---|",
    ]
    for task, products, ts in rows:
        steps, source = run_steps(task)
        mflop = flops(products) / 1e6
        cells = " | ".join(f"{ts[v] * 1e3:.3f} | {ts['gemms'] / ts[v]:.0%}" for v in variants)
        lines.append(
            f"| {task} | {len(products)} | {mflop:.1f} | {ts['gemms'] * 1e3:.3f} "
            f"| {mflop / 1e3 / ts['gemms']:.0f} | {cells} | {steps} ({source}) "
            f"| {steps * ts['gemms']:.0f} | {GOAL_S[task]:.0f} |"
        )
    for task, products, _ in rows:
        shapes = ", ".join(
            f"{b}x{m}x{kk}x{nn}" if b > 1 else f"{m}x{kk}x{nn}" for _, b, m, kk, nn in products
        )
        lines += ["", f"{task}: (batch x) m x k x n of each product, in order: {shapes}"]
    body = "\n".join(lines)
    print(body)
    update_section("update_floor", "The update's compute floor (matrix products alone)", body)


if __name__ == "__main__":
    main()
