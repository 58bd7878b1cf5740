"""The summaries' statistics (calm_jax.run.stats), each checked against an independent
computation: Clopper-Pearson against beta quantiles, the one-sided bound against its closed
form at k = 0, Student t against t quantiles, the signed-rank p-value against the exact
enumeration of sign flips, the cluster bootstrap against a plain numpy cluster bootstrap.
Host-side only (no compile): about 3 s."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as sps

from calm_jax.run import report, stats


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 400).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_rate_interval_is_the_beta_quantiles(kn):
    k, n = kn
    lo, hi = stats.rate_interval(k, n)
    want_lo = 0.0 if k == 0 else sps.beta.ppf(0.025, k, n - k + 1)
    want_hi = 1.0 if k == n else sps.beta.ppf(0.975, k + 1, n - k)
    assert lo == pytest.approx(want_lo, abs=1e-12) and hi == pytest.approx(want_hi, abs=1e-12)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_zero_events_bounds():
    """0 of 10,000: the one-sided 95 % upper bound is 1 - 0.05^(1/n) (about 3 in 10,000, the
    'rule of three'); 0 of 700: the two-sided interval's upper end is 0.53 %."""
    assert stats.rate_upper_bound(0, 10_000) == pytest.approx(1 - 0.05 ** (1 / 10_000),
                                                              rel=1e-9)
    assert stats.rate_upper_bound(0, 10_000) == pytest.approx(3.0e-4, rel=0.01)
    assert stats.rate_interval(0, 700)[1] == pytest.approx(1 - 0.025 ** (1 / 700), rel=1e-9)
    assert round(100 * stats.rate_interval(0, 700)[1], 2) == 0.53
    assert stats.rate_interval(0, 0) is None and stats.rate_upper_bound(3, 0) is None


def test_mean_interval_is_student_t():
    v = [0.31, 0.35, 0.42]  # n = 3: t with 2 degrees of freedom, 2.2x the normal's width
    half = sps.t.ppf(0.975, 2) * np.std(v, ddof=1) / math.sqrt(3)
    lo, hi = stats.mean_interval(v)
    assert lo == pytest.approx(np.mean(v) - half, rel=1e-12)
    assert hi == pytest.approx(np.mean(v) + half, rel=1e-12)
    assert (hi - lo) / (2 * 1.96 * np.std(v, ddof=1) / math.sqrt(3)) == pytest.approx(2.2, 0.01)
    assert stats.mean_interval([0.4]) is None  # no interval from one value
    assert stats.mean_interval([0.4, 0.4]) == [0.4, 0.4]


def test_seed_summary_has_no_interval_for_one_seed():
    row = {k: 1.0 for k in report.METRIC_KEYS + report.EXTRA_KEYS} | {"reached_goal": True}
    s = report.seed_summary([row])
    assert s["c_eff"] == {"mean": 1.0, "n": 1, "ci95": None, "method": stats.METHODS["mean"]}
    assert s["reached_goal"]["ci95"] == stats.rate_interval(1, 1)
    assert s["reached_goal"]["method"] == stats.METHODS["rate"]


def _exact_signed_rank_p(d):
    """Two-sided p of the signed-rank statistic by enumerating every sign assignment."""
    ranks = sps.rankdata(np.abs(d))
    observed = ranks[d > 0].sum()
    total = ranks.sum()
    w = [sum(r for r, s in zip(ranks, signs, strict=True) if s)
         for signs in itertools.product([0, 1], repeat=len(d))]
    w = np.array(w)
    extreme = min(observed, total - observed)
    return min(1.0, np.mean(w <= extreme) + np.mean(w >= total - extreme))


def test_paired_difference():
    rng = np.random.default_rng(1)
    a = rng.normal(0.4, 0.1, 10)
    b = a + rng.normal(0.25, 0.1, 10)  # no ties, no zero differences: the exact test applies
    b[3] = np.nan  # an unmatched pair is dropped
    out = stats.paired_difference(a, b)
    d = (a - b)[np.isfinite(b)]
    assert out["n"] == 9 and out["mean_difference"] == pytest.approx(d.mean(), rel=1e-12)
    assert out["ci95"] == pytest.approx(stats.mean_interval(d), rel=1e-12)
    assert out["p_signed_rank"] == pytest.approx(_exact_signed_rank_p(d), rel=1e-9)
    assert out["ci95"][1] < 0  # b is larger: the interval excludes 0
    worlds = np.repeat([0, 1, 2, 3, 4], 2)  # pairs in the same world: the bootstrap over worlds
    by_world = stats.paired_difference(a, b, worlds)
    assert by_world["ci95"] == stats.clustered_mean_interval(a - b, worlds)
    assert by_world["method"] == stats.METHODS["paired_clustered"]
    assert by_world["p_signed_rank"] == out["p_signed_rank"]
    same = stats.paired_difference([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert same["p_signed_rank"] == 1.0 and same["ci95"] == [0.0, 0.0]
    assert stats.paired_difference([1.0], [2.0])["p_signed_rank"] is None


def _numpy_cluster_bootstrap(values, clusters, n=4000, seed=5):
    keys = np.unique(clusters)
    groups = [values[clusters == k] for k in keys]
    rng = np.random.default_rng(seed)
    means = []
    for _ in range(n):
        pick = rng.integers(0, len(keys), len(keys))
        means.append(np.concatenate([groups[i] for i in pick]).mean())
    return np.percentile(means, [2.5, 97.5])


def test_cluster_bootstrap_resamples_whole_worlds():
    """Worlds whose runs agree with each other (a world effect): the interval matches a
    plain numpy bootstrap over worlds, and is wider than Student's t, which takes the 240 runs
    as independent."""
    rng = np.random.default_rng(0)
    world_effect = rng.normal(0.0, 1.0, 30)
    clusters = np.repeat(np.arange(30), 8)
    values = world_effect[clusters] + rng.normal(0.0, 0.1, clusters.size)
    lo, hi = stats.clustered_mean_interval(values, clusters)
    ref = _numpy_cluster_bootstrap(values, clusters)
    width = ref[1] - ref[0]
    assert abs(lo - ref[0]) < 0.1 * width and abs(hi - ref[1]) < 0.1 * width
    t_lo, t_hi = stats.mean_interval(values)
    assert (hi - lo) > 2 * (t_hi - t_lo)
    assert lo < values.mean() < hi
    assert stats.clustered_mean_interval(values[:8], clusters[:8]) is None  # one world
