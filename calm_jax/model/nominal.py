"""The nominal controller: steer the robot's tracking point at a carrot a fixed lookahead ahead on
the route, at the current speed cap, through the dynamics' :meth:`track`."""

from __future__ import annotations

import jax.numpy as jnp

from calm_jax.core.math import smooth_norm2
from calm_jax.dynamics import Dynamics
from calm_jax.worlds.route import route_point, route_progress

LOOKAHEAD = 1.0
"""Carrot distance along the route [m]."""


def nominal_control(x_hat, route, v_max, gain, dyn: Dynamics):
    """u_nom = track(gain * (carrot - q_hat)), the planar velocity's norm capped at v_max, for
    the estimated state x_hat (n,) and its tracking point q_hat (the unicycle's look-ahead
    point; the position otherwise); -> (m,)."""
    p_hat = dyn.tracking_point(x_hat)
    carrot = route_point(route_progress(p_hat, route) + LOOKAHEAD, route)
    v = gain * (carrot - p_hat)
    return dyn.track(x_hat, v * jnp.minimum(1.0, v_max / smooth_norm2(v[0], v[1])))
