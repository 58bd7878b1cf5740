"""A unicycle: the nominal controller steers a look-ahead point; the barrier acts on it too
(default) or on the body.

State x = (p_x, p_y, theta), the axle position and heading. Inputs u = (v, w): the forward
speed v [m/s] and the turn input w = l omega [m/s], the turn rate omega scaled by the look-ahead
distance l, so that the look-ahead point q = p + l e(theta) moves with q' = R(theta) u
(e = (cos, sin), R the rotation by theta; the tracking point of :meth:`Unicycle.track`).

Two barriers (``barrier``), both relative degree 1 with L_f B = 0:

* ``lookahead`` (default): B(x) = ||q - c|| - (r + d_robot / 2 + l), the barrier of q, its
  radius inflated by l: since ||p - q|| = l, B >= 0 gives ||p - c|| >= r + d_robot / 2.
  L_g B = R(theta)^T n has norm 1, so the filter steers too (within the turn box
  |w| <= l turn_ratio v_max), at the price of l of clearance: l costs clearance, and the
  turn box is the steering authority.
* ``body``: B(x) = h(p), the body position's own circle barrier. L_g B = (n . e, 0) (n the
  obstacle's unit normal at p): u = 0 always satisfies B' >= -gamma B, so B is a valid CBF,
  and the heading error enters the margin only through b (|D_theta L_g B| <= 1), not a
  (D_theta B = 0); but the filter cannot steer, only slow down or reverse (docs/robots.md
  measures what that costs).

Input box at the speed cap v_max: v in [v_min_ratio v_max, v_max], |omega| <= turn_ratio v_max
(|w| <= l turn_ratio v_max): the supervisor's levels scale both bounds. The heading sensor's
error is at most ``heading_error`` [rad]: the error blocks are the position (eps_p) and the
heading (heading_error), each with its own Lipschitz constants.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from calm_jax.dynamics.noise import bounded_noise


@dataclasses.dataclass(frozen=True)
class Unicycle:
    """See the module doc and :class:`calm_jax.dynamics.Dynamics`."""

    lookahead: float = 0.01
    barrier: str = "lookahead"
    v_min_ratio: float = -0.5
    turn_ratio: float = 30.0
    heading_error: float = 0.05
    state_dim: int = 3
    input_dim: int = 2
    error_blocks: int = 2
    speed_bins = (math.inf,)  # no speed: one bin
    BARRIERS = ("lookahead", "body")

    @property
    def barrier_offset(self) -> float:
        return self.lookahead if self.barrier == "lookahead" else 0.0

    def drift(self, x):
        return jnp.zeros_like(x)

    def input_matrix(self, x):
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        z = jnp.zeros_like(c)
        return jnp.stack([jnp.stack([c, z]), jnp.stack([s, z]),
                          jnp.stack([z, z + 1.0 / self.lookahead])])

    def position(self, x):
        return x[:2]

    def with_position(self, x, p):
        return jnp.concatenate([p, x[2:]])

    def tracking_point(self, x):
        return x[:2] + self.lookahead * jnp.stack([jnp.cos(x[2]), jnp.sin(x[2])])

    def barrier_point(self, x):
        return self.tracking_point(x) if self.barrier == "lookahead" else x[:2]

    def cbf(self, h):
        return lambda x: h(self.barrier_point(x))

    def initial_state(self, start, heading):
        return jnp.concatenate([start, heading[None]])

    def input_box(self, v_max):
        w = self.lookahead * self.turn_ratio * v_max
        return jnp.stack([jnp.stack([self.v_min_ratio * v_max, -w]), jnp.stack([v_max, w])])

    def reach(self, v_max, speed, dt):
        return 2 * dt * max(1.0, abs(self.v_min_ratio)) * v_max

    def track(self, x, v_des):
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        return jnp.stack([c * v_des[0] + s * v_des[1], c * v_des[1] - s * v_des[0]])

    def integrate(self, x, u, dt):
        """Exact for u held over the step (an arc; a segment where the turn rate is 0)."""
        v, omega = u[0], u[1] / self.lookahead
        th = x[2] + dt * omega
        half = 0.5 * dt * omega
        # chord of the arc: dt v sinc(half) along the mid heading (sinc is smooth at 0)
        chord = dt * v * jnp.sinc(half / math.pi)
        mid = x[2] + half
        return jnp.stack([x[0] + chord * jnp.cos(mid), x[1] + chord * jnp.sin(mid), th])

    def error_bounds(self, eps_position):
        return (eps_position, self.heading_error)

    def estimate(self, key, x, p_hat):
        e = bounded_noise(key, self.heading_error, 1, x.dtype)
        return jnp.concatenate([p_hat, x[2:] + e])

    def speed_bound(self, x_hat, bounds):
        return jnp.zeros((), x_hat.dtype)

    def table_states(self, p1, p2, w, spread, speed):
        th1 = 2.0 * math.pi * w[0, :1] - math.pi
        th2 = th1 + spread * (2.0 * w[1, :1] - 1.0)
        x1 = jnp.concatenate([p1, th1])
        return [(x1, jnp.concatenate([p2, th1])), (x1, jnp.concatenate([p1, th2]))]

    def lipschitz_sup(self, rho, speed):
        """L_f B = 0 for both barriers, and ||D_p B|| = |n| = 1. Body: ||D_p L_g B|| =
        |e^T P| / rho <= 1 / rho (P = I - n n^T), |D_theta L_g B| = |n . e_perp| <= 1,
        D_theta B = 0. Look-ahead (rho of q): ||D_p L_g B|| = ||R^T P / rho|| <= 1 / rho,
        ||D_theta L_g B|| <= 1 + l / rho (the rotation of R^T plus the normal's turn),
        |D_theta B| = |l n . e_perp| <= l. The speed plays no part."""
        z, one = jnp.zeros_like(rho), jnp.ones_like(rho)
        if self.barrier == "body":
            return jnp.stack([z, 1.0 / rho, one, z, one, z])
        return jnp.stack([z, 1.0 / rho, one, z, 1.0 + self.lookahead / rho,
                          self.lookahead * one])

