"""The dynamics protocol: a control-affine system x' = f(x) + g(x) u (eq. 1) whose planar
position is what barriers, perception and the route see."""

from __future__ import annotations

from typing import Protocol

import jax


class Dynamics(Protocol):
    """A control-affine robot. Implementations are frozen dataclasses (hashable: they are part
    of the compiled program's static signature, :class:`calm_jax.params.Static`).

    Shapes: state x (n,), input u (m,), position (2,). Lie derivatives of barriers are taken by
    autodiff through :meth:`drift` and :meth:`input_matrix` (:mod:`calm_jax.barrier`).
    """

    state_dim: int
    input_dim: int

    def drift(self, x: jax.Array) -> jax.Array:
        """f(x) of eq. (1); (n,) -> (n,)."""

    def input_matrix(self, x: jax.Array) -> jax.Array:
        """g(x) of eq. (1); (n,) -> (n, m)."""

    def position(self, x: jax.Array) -> jax.Array:
        """The planar position barriers, perception and the route see; (n,) -> (2,)."""

    def with_position(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """The state x with its position replaced by p (an estimate's); -> (n,)."""

    def initial_state(self, start: jax.Array) -> jax.Array:
        """The state at rest at the world's start position; (2,) -> (n,)."""

    def input_half_width(self, v_max: jax.Array) -> jax.Array:
        """The filter's input box |u_i| <= this at the speed cap v_max (same on every axis:
        :func:`calm_jax.filter.safety_filter` solves over a symmetric box); () -> ()."""

    def track(self, x: jax.Array, v_des: jax.Array) -> jax.Array:
        """The input that moves the position with planar velocity v_des (the nominal
        controller's command); (n,), (2,) -> (m,)."""

    def integrate(self, x: jax.Array, u: jax.Array, dt) -> jax.Array:
        """The state after holding u for one step dt; -> (n,)."""
