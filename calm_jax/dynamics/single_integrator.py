"""The paper's robot: the holonomic single integrator p' = u (f = 0, g = I, relative degree 1),
integrated with one Euler step per control period."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class SingleIntegrator:
    """x = p (2,), u (2,) a planar velocity in the box |u_i| <= v_max; see
    :class:`calm_jax.dynamics.Dynamics`. B = h (the barrier of the position itself)."""

    state_dim: int = 2
    input_dim: int = 2
    error_blocks: int = 1
    barrier_offset: float = 0.0
    speed_bins = (math.inf,)  # no speed: one bin

    def drift(self, x):
        return jnp.zeros_like(x)

    def input_matrix(self, x):
        return jnp.eye(2, dtype=x.dtype)

    def position(self, x):
        return x

    def with_position(self, x, p):
        return p

    def tracking_point(self, x):
        return x

    def barrier_point(self, x):
        return x

    def cbf(self, h):
        return h

    def initial_state(self, start, heading):
        return start

    def input_box(self, v_max):
        return v_max  # a scalar half-width: the symmetric box [-v_max, v_max]^2

    def reach(self, v_max, speed, dt):
        return 2 * dt * v_max

    def track(self, x, v_des):
        return v_des

    def integrate(self, x, u, dt):
        return x + dt * u

    def error_bounds(self, eps_position):
        return (eps_position,)

    def estimate(self, key, x, p_hat):
        return p_hat

    def speed_bound(self, x_hat, bounds):
        return jnp.zeros((), x_hat.dtype)

    def table_states(self, p1, p2, w, spread, speed):
        return [(p1, p2)]

    def lipschitz_sup(self, rho, speed):
        """Exact for a circular barrier: L_f h = 0, ||D L_g h|| = 1 / rho, ||D h|| = 1."""
        return jnp.stack([jnp.zeros_like(rho), 1.0 / rho, jnp.ones_like(rho)])
