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


@pytest.mark.parametrize("transposed", [True, False])
def test_weight_grad_timer_computes_the_same_product_both_ways(transposed: bool) -> None:
    """Both orientations write dzᵀ·a: the timer's reoriented product is the plain one."""
    torch.manual_seed(0)
    outs = []
    real_mm = torch.mm

    def spy(a, b, out=None):
        r = real_mm(a, b) if out is None else real_mm(a, b, out=out)
        outs.append(tuple(r.shape))
        return r

    torch.mm = spy  # type: ignore[assignment]
    try:
        assert uv.weight_grad_timer(4, 8, 2, transposed, 3)() > 0
    finally:
        torch.mm = real_mm  # type: ignore[assignment]
    assert outs == [(2, 8) if transposed else (8, 2)] * 3


@pytest.mark.parametrize("column_major", [True, False])
def test_param_grad_timer_multiplies_by_the_parameter_columns(column_major: bool) -> None:
    seen = []
    real_mm = torch.mm

    def spy(a, b):
        seen.append((tuple(b.shape), b.stride()))
        return real_mm(a, b)

    torch.mm = spy  # type: ignore[assignment]
    try:
        assert uv.param_grad_timer(4, 8, 2, 5, column_major, 2)() > 0
    finally:
        torch.mm = real_mm  # type: ignore[assignment]
    assert seen == [((8, 2), (1, 8) if column_major else (5, 1))] * 2


def test_plain_orientation_step_is_the_same_update() -> None:
    """The baseline step (narrow products as written) updates the weights as the real one,
    to float rounding, so the timing compares two orientations of one computation."""
    real, plain = make_updater("relay"), make_updater("relay")
    plain._fused.__class__ = uv.PlainOrientationStep
    batches = [make_batch(32, 10, 3) for _ in range(3)]
    real.step_many(batches)
    plain.step_many(batches)
    torch.testing.assert_close(plain._fused.flat, real._fused.flat, rtol=1e-5, atol=1e-6)
    assert not torch.equal(plain._fused.flat, make_updater("relay")._fused.flat)
