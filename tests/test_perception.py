"""Perception module: sound ring worst case (eq. 17-18), P2, noise model (eq. 20). Costs about
6 s."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from calm_jax.model.perception import Perception, eps_hat, estimate, noise_sigma, sigma_star
from calm_jax.worlds.builders import gap_world, make_world


def _perc(smin=0.02, smax=0.1, s_max=6.0, trunc=np.inf):
    return Perception(*(jnp.asarray(v, jnp.float64) for v in (smin, smax, s_max, 3.0, trunc)))


def _random_world(rng, n_beacons):
    beacons = rng.uniform(-6, 6, size=(n_beacons, 2))
    return make_world([(50.0, 50.0)], [1.0], beacons, (-10, -10), (10, 10), (0, 0), (1, 1),
                      [(0, 0), (1, 1)], n_beacons=8)


@jax.jit
def _sigma_star_and_brute(x_hat, pts, world, perc):
    """(sigma*(x_hat), max of sigma over pts (N, 2)), jitted: the property test's examples (one
    world shape: 8 beacon slots) share one compile."""
    brute = jax.vmap(lambda p: noise_sigma(p, world, perc))(pts).max()
    return sigma_star(x_hat, world, perc), brute


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_beacons=st.integers(1, 8),
       s_max=st.floats(0.5, 8.0), smax=st.floats(0.05, 0.3))
def test_sigma_star_bounds_sigma_on_the_ball(seed, n_beacons, s_max, smax):
    """sigma* >= max of sigma over a dense sample of B(x_hat, eps_max) (brute force)."""
    rng = np.random.default_rng(seed)
    world = _random_world(rng, n_beacons)
    perc = _perc(smin=0.01, smax=smax, s_max=s_max)
    x_hat = jnp.asarray(rng.uniform(-5, 5, size=2))
    radius = float(perc.eps_max)
    r = np.sqrt(rng.uniform(0, 1, 4000)) * radius
    th = rng.uniform(0, 2 * np.pi, 4000)
    pts = np.asarray(x_hat) + np.stack([r * np.cos(th), r * np.sin(th)], -1)
    star, brute = _sigma_star_and_brute(x_hat, jnp.asarray(pts), world, perc)
    assert float(star) >= float(brute) - 1e-12


def test_eps_hat_is_admissible_p2(gap):
    """0 <= eps_hat <= eps_max everywhere (P2), and it varies along the Gap route."""
    perc = _perc()
    xs = jnp.stack([jnp.linspace(0, 28, 200), jnp.zeros(200)], -1)
    e = jax.vmap(lambda x: eps_hat(x, gap, perc))(xs)
    assert float(e.min()) >= 3 * 0.02 - 1e-12 and float(e.max()) <= float(perc.eps_max) + 1e-12
    assert float(e.max() - e.min()) > 0.1  # estimate quality varies along the route


def test_estimate_noise_statistics_and_truncation():
    world = gap_world()
    x = jnp.asarray([0.0, 0.0])
    keys = jax.random.split(jax.random.key(0), 20000)
    perc = _perc()
    xh, sig = jax.vmap(lambda k: estimate(k, x, world, perc))(keys)
    err = np.asarray(xh) - np.asarray(x)
    assert np.allclose(err.std(0), float(sig[0]), rtol=0.03)
    assert np.allclose(err.mean(0), 0.0, atol=4 * float(sig[0]) / np.sqrt(20000) * 1.5)
    xt, _ = jax.vmap(lambda k: estimate(k, x, world, _perc(trunc=3.0)))(keys)
    err_t = np.linalg.norm(np.asarray(xt) - np.asarray(x), axis=-1)
    assert float(err_t.max()) <= 3 * float(sig[0]) + 1e-12
