"""Statistics over seeds: mean ± std, the interquartile mean and bootstrap intervals.

One implementation for every table of the project: the sweep summary that a multirun writes
(:mod:`hermpdqn.app.sweep`) and benchmarks/aggregate.py's tables of benchmarks/RESULTS.md. The
IQM and the stratified bootstrap follow Agarwal et al. (2021), "Deep RL at the edge of the
statistical precipice" (rliable).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

BOOTSTRAP_RESAMPLES = 10_000
"""Bootstrap resamples of every interval."""
BOOTSTRAP_SEED = 0
"""Seed of the bootstrap's generator, so that a table is the same each time it is written."""


def mean_std(x: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1; 0 for a single value)."""
    a = np.asarray(x, dtype=np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def iqm(x: np.ndarray | Sequence[float]) -> float:
    """Interquartile mean: the mean of the middle 50 % (scipy.stats.trim_mean(x, 0.25), as rliable)."""
    x = np.sort(np.asarray(x, dtype=np.float64).reshape(-1))
    cut = int(0.25 * x.size)
    return float(x[cut : x.size - cut].mean())


def _percentile_interval(stats: np.ndarray, confidence: float) -> tuple[float, float]:
    """The central ``confidence`` percentile interval of bootstrap statistics."""
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def _resampled_means(x: np.ndarray, rng: np.random.Generator, n_resamples: int) -> np.ndarray:
    """Means of ``n_resamples`` resamples of ``x`` with replacement, each of ``x.size`` values."""
    return x[rng.integers(0, x.size, (n_resamples, x.size))].mean(1)


def stratified_bootstrap_ci(
    scores: Sequence[np.ndarray | Sequence[float]],
    statistic: Callable[[np.ndarray], float] = iqm,
    *,
    confidence: float = 0.95,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile interval of ``statistic`` under the stratified bootstrap (Agarwal et al. 2021).

    ``scores`` holds one array of per-run scores per task (stratum); every resample draws, with
    replacement, as many runs as each task has from that task alone, and applies ``statistic`` to
    all drawn scores together. With one task this is the ordinary bootstrap over runs.
    """
    strata = [np.asarray(s, dtype=np.float64).reshape(-1) for s in scores]
    if not strata or any(s.size == 0 for s in strata):
        raise ValueError("every stratum needs at least one score")
    rng = np.random.default_rng(seed)
    if len(strata) == 1 and statistic is iqm:
        # The same draws as the loop below (one row of indices per resample), at once.
        x = np.sort(strata[0][rng.integers(0, strata[0].size, (n_resamples, strata[0].size))], 1)
        cut = int(0.25 * x.shape[1])
        return _percentile_interval(x[:, cut : x.shape[1] - cut].mean(1), confidence)
    stats = np.empty(n_resamples)
    for i in range(n_resamples):
        stats[i] = statistic(np.concatenate([s[rng.integers(0, s.size, s.size)] for s in strata]))
    return _percentile_interval(stats, confidence)


def bootstrap_difference_ci(
    a: Sequence[float],
    b: Sequence[float],
    *,
    confidence: float = 0.95,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile interval of ``mean(a) - mean(b)``, resampling the seeds of each group apart."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.size == 0 or y.size == 0:
        raise ValueError("both groups need at least one score")
    rng = np.random.default_rng(seed)
    mx = _resampled_means(x, rng, n_resamples)
    return _percentile_interval(mx - _resampled_means(y, rng, n_resamples), confidence)


def paired_difference_ci(
    a: Sequence[float],
    b: Sequence[float],
    *,
    confidence: float = 0.95,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile interval of ``mean(a - b)`` for paired scores (the same seeds), resampling seeds."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if d.size == 0:
        raise ValueError("need at least one pair of scores")
    rng = np.random.default_rng(seed)
    return _percentile_interval(_resampled_means(d, rng, n_resamples), confidence)


def score_summary(x: Sequence[float]) -> dict[str, float | list[float] | int]:
    """The per-configuration statistics of every table: ``n``, ``mean``, ``std`` (ddof = 1),
    ``iqm`` and its 95 % bootstrap interval over seeds ``iqm_ci95``."""
    m, sd = mean_std(x)
    lo, hi = stratified_bootstrap_ci([x])
    return {"n": len(x), "mean": m, "std": sd, "iqm": iqm(x), "iqm_ci95": [lo, hi]}
