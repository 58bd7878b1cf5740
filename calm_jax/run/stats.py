"""Interval estimates and paired comparisons of run metrics, from ``scipy.stats`` (host-side).

Every figure is returned with the name of its method (``METHODS``), so that a summary says
how each of its numbers was made:

- a rate, k of n runs: the exact Clopper-Pearson interval (``binomtest(k, n).proportion_ci``),
  and for a rate that a safety claim quotes (collisions) its exact one-sided upper bound;
- a mean over a job's seeds: Student's t with n - 1 degrees of freedom (no interval at n < 2);
- a mean over a study's runs, which share worlds (runs in one world are not independent): a
  percentile bootstrap over worlds (``scipy.stats.bootstrap`` of the ratio of the resampled
  worlds' sums to their run counts);
- robot A against robot B on the same worlds and noise seeds (a study's common random
  numbers): the mean paired difference with its interval (t, or the bootstrap over worlds),
  and the Wilcoxon signed-rank test of the differences.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
from scipy import stats

LEVEL = 0.95
"""Confidence level of every interval."""
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
"""The bootstrap's resamples and seed (fixed: a study's summary is reproducible)."""
METHODS = {
    "rate": "Clopper-Pearson exact, 95 % two-sided",
    "upper": "Clopper-Pearson exact, 95 % one-sided upper bound",
    "mean": "Student t, 95 %, n - 1 degrees of freedom",
    "clustered": f"percentile bootstrap over worlds, 95 %, {BOOTSTRAP_RESAMPLES} resamples",
    "paired": "paired differences: Student t 95 % interval; Wilcoxon signed-rank p",
    "paired_clustered": f"paired differences: percentile bootstrap over worlds, 95 %, "
                        f"{BOOTSTRAP_RESAMPLES} resamples; Wilcoxon signed-rank p (pairs "
                        "taken as independent)",
}


def rate_interval(k: int, n: int, level: float = LEVEL) -> list[float] | None:
    """Exact (Clopper-Pearson) two-sided interval of a proportion k / n; None if n = 0."""
    if n == 0:
        return None
    ci = stats.binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="exact")
    return [float(ci.low), float(ci.high)]


def rate_upper_bound(k: int, n: int, level: float = LEVEL) -> float | None:
    """Exact one-sided upper confidence bound of a proportion k / n (at k = 0 it is
    ``1 - (1 - level)^(1/n)``); None if n = 0."""
    if n == 0:
        return None
    ci = stats.binomtest(int(k), int(n), alternative="less").proportion_ci(
        confidence_level=level, method="exact")
    return float(ci.high)


def _finite(values) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    return v[np.isfinite(v)]


def mean_interval(values: Sequence[float], level: float = LEVEL) -> list[float] | None:
    """Student-t interval of the mean of ``values`` (its non-finite entries dropped); None
    for fewer than 2 values."""
    v = _finite(values)
    if len(v) < 2:
        return None
    mean, sem = float(v.mean()), float(stats.sem(v))
    if sem == 0.0:
        return [mean, mean]
    lo, hi = stats.t.interval(level, len(v) - 1, loc=mean, scale=sem)
    return [float(lo), float(hi)]


def clustered_mean_interval(values: Sequence[float], clusters: Sequence, level: float = LEVEL
                            ) -> list[float] | None:
    """Bootstrap interval of the mean of ``values`` over runs grouped in ``clusters`` (a
    study's worlds): whole clusters are resampled and the statistic is the resampled runs'
    mean (the sum of their cluster sums over the sum of their counts). Non-finite values are
    dropped first; None with fewer than 2 clusters left."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    keys, index = np.unique(np.asarray(clusters)[ok], return_inverse=True)
    if len(keys) < 2:
        return None
    sums = np.bincount(index, weights=v[ok])
    counts = np.bincount(index).astype(float)
    if np.all(v[ok] == v[ok][0]):  # (a degenerate resampling distribution)
        return [float(v[ok][0])] * 2

    def ratio(s, c, axis=-1):
        return s.sum(axis=axis) / c.sum(axis=axis)

    res = stats.bootstrap((sums, counts), ratio, paired=True, vectorized=True,
                          confidence_level=level, n_resamples=BOOTSTRAP_RESAMPLES,
                          method="percentile", random_state=BOOTSTRAP_SEED)
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def paired_difference(a: Sequence[float], b: Sequence[float], clusters: Sequence | None = None,
                      level: float = LEVEL) -> dict:
    """A against B on matched runs (entry i of each): the pairs where both are finite, their
    mean difference ``a - b`` with its interval (Student t; given each pair's cluster, a
    study's world, the bootstrap over clusters of :func:`clustered_mean_interval`), and the
    two-sided Wilcoxon signed-rank p-value of the differences (1 where every difference is 0;
    None with fewer than 2 pairs). -> {"n", "mean_difference", "ci95", "p_signed_rank",
    "method"}."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    d = a[ok] - b[ok]
    if clusters is None:
        ci, method = mean_interval(d, level), METHODS["paired"]
    else:
        ci = clustered_mean_interval(d, np.asarray(clusters)[ok], level)
        method = METHODS["paired_clustered"]
    out = {"n": int(len(d)), "mean_difference": float(d.mean()) if len(d) else None,
           "ci95": ci, "p_signed_rank": None, "method": method}
    if len(d) >= 2:
        if np.all(d == 0):
            out["p_signed_rank"] = 1.0
        else:
            with warnings.catch_warnings():  # (few non-zero differences: scipy's own note)
                warnings.simplefilter("ignore")
                out["p_signed_rank"] = float(stats.wilcoxon(d).pvalue)
    return out
