"""The dynamics protocol: a control-affine system x' = f(x) + g(x) u (eq. 1) with a planar
position (what perception, collisions and the route see), a tracking point (what the nominal
controller steers), a barrier point (what the barriers act on), and the CBF it enforces with
the closed-form filter."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import jax


class Dynamics(Protocol):
    """A control-affine robot. Implementations are frozen dataclasses of Python floats
    (hashable: they are part of the compiled program's static signature,
    :class:`calm_jax.sim.params.Static`).

    Shapes: state x (n,), input u (m,) with m = 2 (the filter's closed form is 2-D), planar
    points (2,). The state is split into J error blocks (the position first, then the
    coordinates with their own sensor, e.g. the heading), each with an error bound
    (:meth:`error_bounds`) and its own Lipschitz constants (:mod:`calm_jax.model.lipschitz`):
    |m(x) - m(x_hat)| <= sum_j L_j eps_j over the full state.
    """

    state_dim: int
    input_dim: int
    error_blocks: int
    """J: the position, then one block per further sensor."""
    barrier_offset: float
    """Largest distance between :meth:`barrier_point` and :meth:`position` [m]: barrier radii
    are inflated by it, so the body (a disc at the position) is clear when the point is."""
    speed_bins: tuple
    """The nested speed radii s_1 < ... < s_S [m/s] the Lipschitz tables are binned over: bin i
    covers every state with speed |v| <= s_i (:meth:`speed_bound` picks the bin). ``(inf,)``
    for a robot whose constants do not depend on a speed."""

    def drift(self, x: jax.Array) -> jax.Array:
        """f(x) of eq. (1); (n,) -> (n,)."""

    def input_matrix(self, x: jax.Array) -> jax.Array:
        """g(x) of eq. (1); (n,) -> (n, m)."""

    def position(self, x: jax.Array) -> jax.Array:
        """The body's planar position (perception, route progress, collisions); -> (2,)."""

    def with_position(self, x: jax.Array, p: jax.Array) -> jax.Array:
        """The state x with its position replaced by p; -> (n,)."""

    def tracking_point(self, x: jax.Array) -> jax.Array:
        """The point the nominal controller steers along the route and that reaches the goal
        (the unicycle's look-ahead point; the position otherwise); -> (2,)."""

    def barrier_point(self, x: jax.Array) -> jax.Array:
        """The point the barriers act on; -> (2,)."""

    def cbf(self, h: Callable) -> Callable:
        """The relative-degree-1 CBF B(x) the filter enforces, from a barrier h(q) of the
        barrier point q (radius already inflated by :attr:`barrier_offset`); -> x -> ()."""

    def initial_state(self, start: jax.Array, heading: jax.Array) -> jax.Array:
        """The state at rest at ``start`` (2,) facing ``heading`` () [rad]; -> (n,)."""

    def input_box(self, v_max: jax.Array) -> jax.Array:
        """The filter's input box at the speed cap v_max: (2, m) rows (lower, upper), or a
        scalar half-width for the symmetric box (:func:`calm_jax.model.filter.qp.safety_filter`)."""

    def reach(self, v_max, speed, dt):
        """Bound on how far the position moves per axis in two steps of dt at the speed cap
        v_max, from a state of speed at most ``speed`` (:meth:`speed_bound`; the envelope
        window's reach, eq. 12)."""

    def track(self, x: jax.Array, v_des: jax.Array) -> jax.Array:
        """The input that moves the tracking point with planar velocity v_des (the nominal
        controller's command); (n,), (2,) -> (m,)."""

    def integrate(self, x: jax.Array, u: jax.Array, dt) -> jax.Array:
        """The state after holding u for one step dt; -> (n,)."""

    def error_bounds(self, eps_position) -> tuple:
        """The error bound of each block (J,), the position's first: eps_position."""

    def estimate(self, key: jax.Array, x: jax.Array, p_hat: jax.Array) -> jax.Array:
        """The state estimate: position p_hat, other coordinates from their own sensor (errors
        within its bound); -> (n,)."""

    def speed_bound(self, x_hat: jax.Array, bounds: tuple) -> jax.Array:
        """Bound on the true state's speed given the estimate x_hat and the blocks' error
        bounds (|v_hat| + eps_v; 0 for a robot without a speed); -> ()."""

    def table_states(self, p1, p2, w, spread, speed) -> list:
        """One pair of states per error block for the Lipschitz slopes, differing only in that
        block: the positions p1, p2 (2,); the other coordinates drawn over the states of speed
        at most ``speed`` (a bin of :attr:`speed_bins`) from uniforms w[0] (n - 2,), the
        second pair's within ``spread`` from w[1]; -> J pairs ((n,), (n,))."""

    def lipschitz_sup(self, rho: jax.Array, speed) -> jax.Array:
        """Upper bounds of ||D_j L_f B||, ||D_j L_g B||, ||D_j B|| per block j (block-major)
        over the states of speed at most ``speed`` whose barrier point is at least rho from
        the obstacle's centre; -> (3 J,)."""
