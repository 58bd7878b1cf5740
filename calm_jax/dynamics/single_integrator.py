"""The paper's robot: the holonomic single integrator p' = u (f = 0, g = I, relative degree 1),
integrated with one Euler step per control period."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class SingleIntegrator:
    """x = p (2,), u (2,) a planar velocity; see :class:`calm_jax.dynamics.Dynamics`."""

    state_dim: int = 2
    input_dim: int = 2

    def drift(self, x):
        return jnp.zeros_like(x)

    def input_matrix(self, x):
        return jnp.eye(2, dtype=x.dtype)

    def position(self, x):
        return x

    def with_position(self, x, p):
        return p

    def initial_state(self, start):
        return start

    def input_half_width(self, v_max):
        return v_max

    def track(self, x, v_des):
        return v_des

    def integrate(self, x, u, dt):
        return x + dt * u
