"""benchmarks/update_variants.py: its timing helpers (the full script compiles, so it is run by
hand; its numbers are in benchmarks/RESULTS.md)."""

from __future__ import annotations

import pytest
import torch

from benchmarks import update_variants as uv
from benchmarks.update_throughput import make_batch, make_updater


def test_interleaved_runs_each_variant_once_per_repeat_in_turn() -> None:
    order: list[str] = []
    res = uv.interleaved(
        {"a": lambda: order.append("a") or 1.0, "b": lambda: order.append("b") or 2.0}, 3
    )
    assert order == ["a", "b"] * 3 and res == {"a": [1.0] * 3, "b": [2.0] * 3}
    assert uv.ratio([2.0, 4.0, 9.0], [1.0, 4.0, 3.0]) == 2.0  # median of 2, 1, 3


def test_timers_run_the_steps_they_time() -> None:
    """step_timer runs ``steps`` updates; many_timer ``episodes`` calls of step_many, each
    updating once per batch (the Adam step counter counts them)."""
    up = make_updater("direct")
    batches = [make_batch(16, 9, 2) for _ in range(3)]
    assert uv.step_timer(up, batches, 5)() > 0
    assert float(up._fused.steps[1]) == 5
    assert uv.many_timer(up, batches, 2)() > 0
    assert float(up._fused.steps[1]) == 5 + 2 * 3


@pytest.mark.parametrize("transposed", [True, False])
def test_product_timer_multiplies_the_shapes_it_names(transposed: bool) -> None:
    calls = []
    real_mm = torch.mm

    def spy(a, b):
        calls.append((tuple(a.shape), tuple(b.shape), a.dtype, b.dtype))
        return real_mm(a, b)

    torch.mm = spy  # type: ignore[assignment]
    try:
        assert uv.product_timer(8, 3, 5, transposed, torch.bfloat16, 2)() > 0
    finally:
        torch.mm = real_mm  # type: ignore[assignment]
    assert calls == [((8, 3), (3, 5), torch.bfloat16, torch.bfloat16)] * 2
