"""Risk-aware percentile supervisor (Definition 3): invariants over random input streams. Costs
about 2 s (a compile per drawn level count, 1-5)."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from calm_jax.model import supervisor as sup

DT = 0.02


def _params(n_levels, T, hold, source="odometry", reading="distance", smoothing=0.2):
    f = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    i = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
    return sup.SupervisorParams(
        betas=f(np.linspace(40, 100, n_levels)), v_maxs=f(np.linspace(0.5, 1.0, n_levels)),
        window=i(T), hold=i(hold), eta_rel=f(0.02), eta_up=f(0.05), h_rel=f(0.02),
        h_up=f(0.06), source=i(sup.SOURCES.index(source)),
        reading=i(sup.READINGS.index(reading)), smoothing=f(smoothing))


@jax.jit
def _run(sp, d_prog, h_hat, s_hat=None):
    s_hat = jnp.cumsum(d_prog) if s_hat is None else s_hat

    def step(state, inp):
        dp, sh, hh = inp
        new, switched = sup.step(state, sp, sup.next_progress(state, sp, dp, sh), hh, DT)
        pi = sup.progress_metric(new, sp, DT)
        return new, (new.level, switched, pi, state.level, state.tau, new.progress)

    return jax.lax.scan(step, sup.init_state(sp, jnp.float64), (d_prog, s_hat, h_hat))[1]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_levels=st.integers(1, 5), T=st.integers(1, 128),
       hold=st.integers(1, 40), source=st.sampled_from(sup.SOURCES),
       reading=st.sampled_from(sup.READINGS), smoothing=st.floats(0.01, 1.0))
def test_supervisor_invariants(seed, n_levels, T, hold, source, reading, smoothing):
    """For every progress source and reading: levels stay in range and move one at a time,
    never twice within T_hold, and relax / up fire only under their conditions; Pi_T is the
    signal's change over the last min(T, t) steps (over their duration for a rate)."""
    rng = np.random.default_rng(seed)
    n = 400
    d_prog = jnp.asarray(rng.choice([0.0, 0.0004, 0.002, 0.02], size=n))
    s_hat = jnp.cumsum(d_prog) + jnp.asarray(rng.normal(0.0, 0.05, n))  # a noisy estimate
    h_hat = jnp.asarray(rng.choice([-0.1, 0.01, 0.04, 0.2], size=n))
    sp = _params(n_levels, T, hold, source, reading, smoothing)
    level, switched, pi, prev, tau, sig = (np.asarray(a) for a in _run(sp, d_prog, h_hat, s_hat))
    assert level.min() >= 0 and level.max() <= n_levels - 1  # stays within 1..L
    assert np.all(np.abs(np.diff(np.concatenate([[n_levels - 1], level]))) <= 1)  # one level
    sw = np.flatnonzero(switched)
    assert np.all(np.diff(sw) >= hold)  # never twice within T_hold steps
    down = switched & (level < prev)
    hh = np.asarray(h_hat)
    assert np.all((pi[down] < 0.02) & (hh[down] < 0.02))  # relax needs both below thresholds
    up = switched & (level > prev)
    assert np.all((pi[up] > 0.05) & (hh[up] > 0.06))
    # the signal of each source
    if source == "odometry":
        ref_sig = np.cumsum(np.asarray(d_prog))
    elif source == "estimate":
        ref_sig = np.asarray(s_hat)
    else:
        ref_sig, p = [], 0.0
        for x in np.asarray(s_hat):
            p = p + smoothing * (x - p)
            ref_sig.append(p)
    assert np.allclose(sig, ref_sig)
    # Pi_T is the signal's change over the last min(T, t) steps
    t = np.arange(1, n + 1)
    lag = np.minimum(T, t)
    ref = sig - np.where(t - lag > 0, sig[np.maximum(t - lag - 1, 0)], 0.0)
    if reading == "rate":
        ref = ref / (lag * DT)
    assert np.allclose(pi, ref)


def test_supervisor_relaxes_when_stuck_and_climbs_back():
    sp = _params(4, 5, 5)
    stuck = 60
    d_prog = jnp.asarray([0.0] * stuck + [0.02] * 100)
    h_hat = jnp.asarray([0.0] * stuck + [0.3] * 100)
    level = np.asarray(_run(sp, d_prog, h_hat)[0])
    assert level[stuck - 1] == 0 and level[-1] == 3
