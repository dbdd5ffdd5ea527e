"""The statistics of every table (hermpdqn.stats): hand cases, scipy, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from hermpdqn.stats import (
    bootstrap_difference_ci,
    iqm,
    paired_difference_ci,
    score_summary,
    stratified_bootstrap_ci,
)


def test_iqm_matches_scipy_trim_mean() -> None:
    scipy_stats = pytest.importorskip("scipy.stats")
    assert iqm(np.array([100.0, 1, 2, 3, 4, 5, 6, 7])) == pytest.approx(4.5)  # mean of 3..6
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 5, 7, 14):
        x = rng.random(n)
        assert iqm(x) == pytest.approx(float(scipy_stats.trim_mean(x, 0.25)))


def test_stratified_bootstrap_keeps_task_sizes_and_is_deterministic() -> None:
    # Stratified: every resample has exactly 3 zeros and 5 ones, so the mean is always 5/8; an
    # unstratified bootstrap over the 8 pooled scores would spread.
    lo, hi = stratified_bootstrap_ci([np.zeros(3), np.ones(5)], np.mean, n_resamples=500)
    assert lo == hi == pytest.approx(5 / 8)
    x = [np.array([0.1, 0.5, 0.6, 0.7, 0.9, 0.95, 0.2])]
    a = stratified_bootstrap_ci(x, n_resamples=2000)
    assert a == stratified_bootstrap_ci(x, n_resamples=2000)  # fixed seed
    assert 0.1 <= a[0] < iqm(x[0]) < a[1] <= 0.95
    assert stratified_bootstrap_ci([np.full(4, 0.3)]) == pytest.approx((0.3, 0.3))
    with pytest.raises(ValueError, match="at least one score"):
        stratified_bootstrap_ci([np.array([])])


@pytest.mark.parametrize("n", [1, 2, 5, 7, 13])
def test_the_vectorised_iqm_bootstrap_is_the_loop(n: int) -> None:
    """One stratum with the IQM takes all resamples at once: the same draws, the same interval
    as the per-resample loop (which a statistic other than ``iqm`` itself runs)."""
    x = np.random.default_rng(n).random(n)
    assert stratified_bootstrap_ci([x]) == stratified_bootstrap_ci([x], lambda v: iqm(v))


def test_bootstrap_difference_ci_hand_cases() -> None:
    assert bootstrap_difference_ci([1.0, 1.0], [0.0, 0.0]) == pytest.approx((1.0, 1.0))
    assert bootstrap_difference_ci([0.4] * 3, [0.4] * 5) == pytest.approx((0.0, 0.0))
    # Two seeds each, 0/1 vs 0/1: the resampled difference of means spans -1 ... 1.
    lo, hi = bootstrap_difference_ci([0.0, 1.0], [0.0, 1.0], n_resamples=4000)
    assert lo == pytest.approx(-1.0) and hi == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least one"):
        bootstrap_difference_ci([], [1.0])


def test_paired_difference_ci_hand_cases() -> None:
    # Every seed gains exactly 0.1: no spread at all.
    assert paired_difference_ci([0.6, 0.8, 0.9], [0.5, 0.7, 0.8]) == pytest.approx((0.1, 0.1))
    lo, hi = paired_difference_ci([0.0, 1.0], [0.0, 0.0], n_resamples=4000)
    assert lo == pytest.approx(0.0) and hi == pytest.approx(1.0)
    a, b = [0.1, 0.5, 0.9], [0.0, 0.4, 0.8]  # large seed spread, constant gain of 0.1
    assert paired_difference_ci(a, b) == pytest.approx((0.1, 0.1))
    assert bootstrap_difference_ci(a, b)[0] < 0.0  # unpaired: not resolved
    with pytest.raises(ValueError, match="at least one"):
        paired_difference_ci([], [])


def test_score_summary_hand_case() -> None:
    s = score_summary([0.5, 0.7, 0.9, 1.0])
    assert s["n"] == 4 and s["mean"] == pytest.approx(0.775)
    assert s["std"] == pytest.approx(np.std([0.5, 0.7, 0.9, 1.0], ddof=1))
    assert s["iqm"] == pytest.approx(0.8)  # mean of the middle two
    lo, hi = s["iqm_ci95"]
    assert 0.5 <= lo <= 0.8 <= hi <= 1.0
    assert score_summary([0.3])["std"] == 0.0
