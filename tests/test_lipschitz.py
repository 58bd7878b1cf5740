"""Lipschitz constants: global (R0/R1), per-cell percentile tables and runtime envelope (R2)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from calm_jax.core.tree import stack
from calm_jax.dynamics import SINGLE_INTEGRATOR
from calm_jax.model.barrier import circle_barrier, lie_derivatives
from calm_jax.model.lipschitz import active_window, envelope, window_size


def test_global_constants_match_the_analytic_values(gap, gap_tables):
    L = np.asarray(gap_tables.global_L)[0][np.asarray(gap.obstacle_mask)]  # the one speed bin
    R = np.asarray(gap.barrier_radii)[np.asarray(gap.obstacle_mask)]
    assert np.allclose(L[:, 0], 0.0)  # L_f h = 0 for the single integrator
    assert np.allclose(L[:, 1], 1.0 / R, rtol=1e-6)  # sup ||D grad h|| = 1/R on the safe set
    assert np.allclose(L[:, 2], 1.0, rtol=1e-6)  # h is a distance function


@settings(max_examples=30, deadline=None)
@given(x=st.floats(0.0, 28.0), y=st.floats(-4.0, 4.0), b1=st.floats(1.0, 100.0),
       b2=st.floats(1.0, 100.0), eps=st.floats(0.0, 0.6))
def test_envelope_is_monotone_in_beta(gap_tables, x, y, b1, b2, eps):
    """eq. (15): beta1 <= beta2 => L~(beta1) <= L~(beta2), elementwise."""
    tabs = stack([gap_tables])
    lo, hi = sorted((b1, b2))
    xh = jnp.asarray([x, y])
    w = window_size(0.5, 0.7)
    e_lo, _ = envelope(tabs, 0, xh, eps + 0.04, lo, w)
    e_hi, _ = envelope(tabs, 0, xh, eps + 0.04, hi, w)
    assert np.all(np.asarray(e_lo) <= np.asarray(e_hi) + 1e-12)


@jax.jit
def _dense_local_lipschitz(centers, radii, pts):
    """Largest ||Dm|| (m = L_g h, h) over the sample points of each obstacle's safe set
    (autodiff; -inf where none is safe), and whether any is: -> (K, 2), (K,) (one compiled
    call for every obstacle and example)."""
    def one(c, r):
        def dm(p):
            jac = jax.jacfwd(lambda z: lie_derivatives(lambda q: circle_barrier(q, c, r),
                                                        z, SINGLE_INTEGRATOR)[2])(p)
            g = jax.grad(lambda q: circle_barrier(q, c, r))(p)
            return jnp.stack([jnp.linalg.norm(jac, 2), jnp.linalg.norm(g)])

        safe = jax.vmap(lambda p: circle_barrier(p, c, r))(pts) >= 0
        vals = jnp.where(safe[:, None], jax.vmap(dm)(pts), -jnp.inf)
        return jnp.max(vals, axis=0), jnp.any(safe)

    return jax.vmap(one)(centers, radii)


@settings(max_examples=25, deadline=None)
@given(x=st.floats(1.0, 27.0), y=st.floats(-3.5, 3.5), eps=st.floats(0.05, 0.6),
       seed=st.integers(0, 1000))
def test_beta_100_envelope_bounds_the_true_local_constant(gap, gap_tables, x, y, eps, seed):
    """Prop. 2 (certified tables): at beta = 100 the envelope upper-bounds the local Lipschitz
    constant of L_g h and h over B(x_hat, eps) and the reachable box (dense sampling)."""
    tabs = stack([gap_tables])
    xh = jnp.asarray([x, y])
    hw = eps + 0.04
    env, covered = envelope(tabs, 0, xh, hw, 100.0, window_size(0.5, 0.7))
    assert bool(covered)
    pts = xh[None] + jax.random.uniform(jax.random.key(seed), (400, 2), minval=-hw, maxval=hw)
    true, any_safe = _dense_local_lipschitz(gap.centers, gap.radii, pts)
    real = np.asarray(gap.obstacle_mask) & np.asarray(any_safe)
    assert real.any()
    env, true = np.asarray(env), np.asarray(true)
    assert np.all(env[real, 1] >= true[real, 0] - 1e-9)
    assert np.all(env[real, 2] >= true[real, 1] - 1e-9)


@settings(max_examples=50, deadline=None)
@given(x=st.floats(-1.9, 29.9), y=st.floats(-4.9, 4.9), hw=st.floats(0.0, 0.7))
def test_active_cells_cover_the_ball_and_reachable_set(gap_tables, x, y, hw):
    """Every point of the box x_hat +/- hw that lies in the grid falls in an active cell."""
    w = window_size(0.5, 0.7)
    n = gap_tables.slopes.shape[:2]
    xh = jnp.asarray([x, y])
    start, mask, covered = active_window(gap_tables.origin, gap_tables.cell, n, xh, hw, w)
    pts = np.asarray(xh) + np.random.default_rng(0).uniform(-hw, hw, size=(500, 2))
    idx = np.floor((pts - np.asarray(gap_tables.origin)) / 0.5).astype(int)
    inside = np.all((idx >= 0) & (idx < np.asarray(n)), axis=1)
    rel = idx[inside] - np.asarray(start)
    assert np.all((rel >= 0) & (rel < w))
    assert np.all(np.asarray(mask)[rel[:, 0], rel[:, 1]])
    assert bool(covered) == bool(inside.all())


def test_low_percentiles_shrink_the_envelope(gap_tables):
    """The effect R2 relies on: percentiles below 100 give smaller constants near a gap."""
    tabs = stack([gap_tables])
    xh = jnp.asarray([23.6, 0.0])  # just before opening 6
    e40, _ = envelope(tabs, 0, xh, 0.3, 40.0, window_size(0.5, 0.7))
    e100, _ = envelope(tabs, 0, xh, 0.3, 100.0, window_size(0.5, 0.7))
    assert float(e40[10, 2]) < 0.8 * float(e100[10, 2])


@settings(max_examples=25, deadline=None)
@given(x=st.floats(-1.9, 29.9), y=st.floats(-4.9, 4.9), hw=st.floats(0.0, 0.7),
       beta=st.floats(1.0, 100.0))
def test_envelope_is_the_linear_percentile_over_the_active_cells(gap_tables, x, y, hw, beta):
    """The table layout the envelope reads: slopes (nx, ny, S, N, K, 3J), sorted along N; the
    envelope is numpy's 'linear' percentile of each active cell's slope set, maxed over the
    active cells (the single integrator's one speed bin, S = 1)."""
    slopes = np.asarray(gap_tables.slopes)[:, :, 0]
    assert np.all(np.diff(slopes, axis=2) >= 0)
    w = window_size(0.5, 0.7)
    xh = jnp.asarray([x, y])
    env, _ = envelope(stack([gap_tables]), 0, xh, hw, beta, w)
    start, mask, _ = active_window(gap_tables.origin, gap_tables.cell, slopes.shape[:2], xh, hw, w)
    (i0, j0), mask = np.asarray(start), np.asarray(mask)
    window = slopes[i0:i0 + w, j0:j0 + w]  # (w, w, N, K, 3J)
    pct = np.percentile(window, beta, axis=2, method="linear")  # (w, w, K, 3J)
    want = np.max(np.where(mask[:, :, None, None], pct, 0.0), axis=(0, 1))
    np.testing.assert_allclose(np.asarray(env), want, rtol=1e-5, atol=1e-6)


SORT_SIZES = (1, 2, 7, 16, 31, 32, 33, 40)
"""Row lengths the sort is checked at: both sides of RANK_SORT_MAX = 32 (the rank sort below,
jnp.sort above) and the studies' N = 16; one compile each."""


@functools.cache
def _jitted_sort_rows():
    from calm_jax.model.lipschitz import _sort_rows, table_compiler_options

    return jax.jit(_sort_rows, compiler_options=table_compiler_options())  # as the build runs it


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(SORT_SIZES), st.integers(0, 2**31 - 1), st.booleans())
def test_sort_rows_is_a_sort(n, seed, ties):
    rng = np.random.default_rng(seed)
    x = rng.integers(0, 4, (3, 5, n)).astype(float) if ties else rng.normal(size=(3, 5, n))
    np.testing.assert_array_equal(np.asarray(_jitted_sort_rows()(jnp.asarray(x))),
                                  np.sort(x, -1))
