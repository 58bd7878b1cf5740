"""A double integrator p'' = a under a high-order CBF (relative degree 2 made 1).

State x = (p_x, p_y, v_x, v_y), input u = a (2,), the acceleration, in the box
|a_i| <= accel_ratio v_max (the supervisor's levels scale it with the speed cap). With the
position barrier h(p) = ||p - c|| - (r + d_robot / 2) and alpha_1 > 0, the filter enforces

    B(x) = psi_1 / alpha_1 = h(p) + (n . v) / alpha_1     (n = grad h, the unit normal)

with B' + gamma B >= 0 (gamma = alpha_2, the robot's gamma). L_g B = n / alpha_1 (one row
linear in a per obstacle) and L_f B = n . v + (|v|^2 - (n . v)^2) / (alpha_1 ||p - c||).
B is psi_1 scaled by 1 / alpha_1 so that it reads in metres (B = h at rest), as the
supervisor's clearance thresholds expect.

Guarantee (continuous time): B >= 0 is kept by the filter, and B >= 0 means
h' >= -alpha_1 h, so h >= 0 is kept from h(0) >= 0 (the robot starts at rest, B(0) = h(0)).
It needs (i) every step's filter feasible inside the acceleration box (the filter reports the
steps where it is not), and (ii) the velocity inside the box |v_i| <= velocity_bound, over
which the Lipschitz constants are taken (the run's window flag reports a state outside it).
The velocity sensor's error is at most ``velocity_error`` [m/s]: the error blocks are the
position (eps_p) and the velocity (velocity_error). The step is integrated exactly (zero-order
hold).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from calm_jax.dynamics.noise import bounded_noise


@dataclasses.dataclass(frozen=True)
class DoubleIntegrator:
    """See the module doc and :class:`calm_jax.dynamics.Dynamics`."""

    alpha1: float = 2.0
    accel_ratio: float = 2.0
    velocity_bound: float = 1.0
    velocity_error: float = 0.05
    velocity_gain: float = 4.0
    state_dim: int = 4
    input_dim: int = 2
    error_blocks: int = 2
    barrier_offset: float = 0.0

    def drift(self, x):
        return jnp.concatenate([x[2:], jnp.zeros_like(x[2:])])

    def input_matrix(self, x):
        return jnp.concatenate([jnp.zeros((2, 2), x.dtype), jnp.eye(2, dtype=x.dtype)])

    def position(self, x):
        return x[:2]

    def with_position(self, x, p):
        return jnp.concatenate([p, x[2:]])

    def barrier_point(self, x):
        return x[:2]

    def cbf(self, h):
        def B(x):
            hp, dh = jax.jvp(h, (x[:2],), (x[2:],))
            return hp + dh / self.alpha1
        return B

    def initial_state(self, start, heading):
        return jnp.concatenate([start, jnp.zeros_like(start)])

    def input_box(self, v_max):
        a = self.accel_ratio * v_max
        return jnp.stack([jnp.stack([-a, -a]), jnp.stack([a, a])])

    def position_rate(self, v_max):
        return self.velocity_bound

    def track(self, x, v_des):
        return self.velocity_gain * (v_des - x[2:])

    def integrate(self, x, u, dt):
        p, v = x[:2], x[2:]
        return jnp.concatenate([p + dt * v + (0.5 * dt * dt) * u, v + dt * u])

    def error_bounds(self, eps_position):
        return (eps_position, self.velocity_error)

    def estimate(self, key, x, p_hat):
        return jnp.concatenate([p_hat, x[2:] + bounded_noise(key, self.velocity_error, 2,
                                                              x.dtype)])

    def table_states(self, p1, p2, w, spread):
        V = self.velocity_bound
        v1 = V * (2.0 * w[0] - 1.0)
        v2 = jnp.clip(v1 + spread * (2.0 * w[1] - 1.0), -V, V)
        x1 = jnp.concatenate([p1, v1])
        return [(x1, jnp.concatenate([p2, v1])), (x1, jnp.concatenate([p1, v2]))]

    def lipschitz_sup(self, rho):
        """With s = sqrt(2) velocity_bound (the largest |v| in the box), P = I - n n^T, per
        block. Position: D_p B = n + P v / (alpha_1 rho) (orthogonal parts);
        D_p L_g B = P / (alpha_1 rho); |D_p L_f B| <= s / rho + 2 s^2 / (sqrt(3) alpha_1 rho^2)
        (the max of |P v| sqrt(4 (n.v)^2 + |P v|^2) over |v| <= s is 2 s^2 / sqrt(3)).
        Velocity: D_v B = n / alpha_1; D_v L_g B = 0; D_v L_f B = n + 2 P v / (alpha_1 rho)."""
        a1, s = self.alpha1, math.sqrt(2.0) * self.velocity_bound
        q = s / (a1 * rho)
        d_p_f = s / rho + 2.0 * s * s / (math.sqrt(3.0) * a1 * rho**2)
        z, one = jnp.zeros_like(rho), jnp.ones_like(rho)
        return jnp.stack([d_p_f, 1.0 / (a1 * rho), jnp.sqrt(1.0 + q**2),
                          jnp.sqrt(1.0 + 4.0 * q**2), z, one / a1])

    def in_box(self, x):
        return jnp.all(jnp.abs(x[2:]) <= self.velocity_bound)
