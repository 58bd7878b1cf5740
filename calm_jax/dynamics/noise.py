"""Bounded sensor noise for the robots' extra state coordinates (heading, velocity)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from calm_jax.core.math import safe_norm


def bounded_noise(key, bound, n: int, dtype):
    """A sensor error of n coordinates within a known bound: e ~ N(0, (bound / 3)^2 I), scaled
    back onto the ball ||e|| <= bound where it leaves it (the heading and velocity sensors of
    :mod:`calm_jax.dynamics`); -> (n,)."""
    e = (bound / 3.0) * jax.random.normal(key, (n,), dtype=dtype)
    return e * jnp.minimum(1.0, bound / jnp.maximum(safe_norm(e), 1e-30))
