"""A double integrator p'' = a under a high-order CBF or a braking-distance barrier.

State x = (p_x, p_y, v_x, v_y), input u = a (2,), the acceleration, in the box
|a_i| <= accel_ratio v_max (the supervisor's levels scale it with the speed cap). With the
position barrier h(p) = ||p - c|| - (r + d_robot / 2), its unit normal n = grad h, rho =
||p - c||, P = I - n n^T and the closing speed w = max(0, -n . v), the filter enforces
B' + gamma B >= 0 (gamma the robot's) for one of two relative-degree-1 CBFs (``barrier``):

* ``hocbf`` (default): B = psi_1 / alpha_1 = h + (n . v) / alpha_1, psi_1 = h' + alpha_1 h;
  L_g B = n / alpha_1 and L_f B = n . v + |P v|^2 / (alpha_1 rho). B >= 0 gives
  h' >= -alpha_1 h.
* ``braking``: B = h - w^2 / (2 a_b), the clearance left after braking along n at
  a_b = ``braking`` [m/s^2] (validated below every level's acceleration box). L_g B = w n / a_b
  and L_f B = n . v + w |P v|^2 / (a_b rho); B <= h. At rest |D_v B| = w / a_b = 0, so the
  velocity error costs the margin nothing through B; but L_g B = D_v B, so at rest the input
  has no authority over B' either, and a margin above gamma B leaves the filter infeasible
  (docs/robots.md measures how often).

Both read in metres (B = h at rest), as the supervisor's clearance thresholds expect, and both
keep h >= 0 from a start at rest (B(0) = h(0); the braking barrier's B <= h) as long as every
step's filter is feasible inside the acceleration box (the filter reports the steps where it
is not).

Speed-local constants: the Lipschitz constants grow with the speed, so the tables are binned
over nested speed discs |v| <= s_i (:attr:`DoubleIntegrator.speed_bins`, equal steps up to
``table_speed``: the margin jumps where a step crosses a bin edge, and equal bins keep the
jump small) and read at the true speed's bound |v_hat| + eps_v; above the last bin the
layer takes :meth:`DoubleIntegrator.lipschitz_sup` at that speed, so no velocity box is a
precondition. The velocity sensor's error is at most ``velocity_error`` [m/s]: the error blocks
are the position (eps_p) and the velocity (velocity_error). The step is integrated exactly
(zero-order hold).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from calm_jax.core.math import safe_norm
from calm_jax.dynamics.noise import bounded_noise


@dataclasses.dataclass(frozen=True)
class DoubleIntegrator:
    """See the module doc and :class:`calm_jax.dynamics.Dynamics`."""

    barrier: str = "hocbf"
    braking: float = 0.6
    alpha1: float = 2.0
    accel_ratio: float = 2.0
    table_speed: float = 1.6
    velocity_error: float = 0.05
    velocity_gain: float = 4.0
    state_dim: int = 4
    input_dim: int = 2
    error_blocks: int = 2
    barrier_offset: float = 0.0
    BARRIERS = ("hocbf", "braking")
    SPEED_BINS = 4
    """How many speed bins: s_i = table_speed i / S, i = 1..S."""

    @property
    def speed_bins(self) -> tuple:
        return tuple(self.table_speed * i / self.SPEED_BINS
                     for i in range(1, self.SPEED_BINS + 1))

    def drift(self, x):
        return jnp.concatenate([x[2:], jnp.zeros_like(x[2:])])

    def input_matrix(self, x):
        return jnp.concatenate([jnp.zeros((2, 2), x.dtype), jnp.eye(2, dtype=x.dtype)])

    def position(self, x):
        return x[:2]

    def with_position(self, x, p):
        return jnp.concatenate([p, x[2:]])

    def tracking_point(self, x):
        return x[:2]

    def barrier_point(self, x):
        return x[:2]

    def cbf(self, h):
        def B(x):
            hp, dh = jax.jvp(h, (x[:2],), (x[2:],))  # h(p), n . v
            if self.barrier == "hocbf":
                return hp + dh / self.alpha1
            w = jnp.maximum(-dh, 0.0)
            return hp - w * w / (2.0 * self.braking)
        return B

    def initial_state(self, start, heading):
        return jnp.concatenate([start, jnp.zeros_like(start)])

    def input_box(self, v_max):
        a = self.accel_ratio * v_max
        return jnp.stack([jnp.stack([-a, -a]), jnp.stack([a, a])])

    def reach(self, v_max, speed, dt):
        """2 dt |v| + (2 dt)^2 / 2 |a|, with |a| <= sqrt(2) accel_ratio v_max."""
        return 2 * dt * speed + 2 * dt * dt * math.sqrt(2.0) * self.accel_ratio * v_max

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

    def speed_bound(self, x_hat, bounds):
        return safe_norm(x_hat[2:]) + bounds[1]

    def table_states(self, p1, p2, w, spread, speed):
        """Velocities uniform on the disc |v| <= speed; the velocity pair's second within
        min(spread, speed) per axis, pulled back onto the disc."""
        v1 = speed * jnp.sqrt(w[0, 0]) * jnp.stack([jnp.cos(2 * math.pi * w[0, 1]),
                                                   jnp.sin(2 * math.pi * w[0, 1])])
        v2 = v1 + jnp.minimum(spread, speed) * (2.0 * w[1] - 1.0)
        v2 = v2 * jnp.minimum(1.0, speed / jnp.maximum(safe_norm(v2), 1e-30))
        x1 = jnp.concatenate([p1, v1])
        return [(x1, jnp.concatenate([p2, v1])), (x1, jnp.concatenate([p1, v2]))]

    def lipschitz_sup(self, rho, speed):
        """Per block over |v| <= s = speed, with k = 1 / (a rho) (a = a_b, or alpha_1).

        Braking (w = max(0, -n . v), q = |P v|, w^2 + q^2 <= s^2; where w = 0 every bound
        below holds with B = h, L_f B = n . v, L_g B = 0):
        D_p L_f B = P v / rho + P v (2 w^2 - q^2) k / rho - n w q^2 k / rho, so
        |D_p L_f B| <= s / rho + s^3 k / rho (q^2 ((2 w^2 - q^2)^2 + w^2 q^2) <= s^6);
        D_p L_g B = (w P - n (P v)^T) k: ||.|| <= s k; D_p B = n + w P v k:
        <= sqrt(1 + (s^2 k / 2)^2);
        D_v L_f B = n + (2 w P v - n q^2) k: its norm^2 is at most 1 + max(0, 2 k s^2 - 1)^2 / 3
        (the max over q^2 of (1 - k q^2)^2 + 4 k^2 (s^2 - q^2) q^2); D_v L_g B = -n n^T / a_b:
        1 / a_b; D_v B = w n / a_b: s / a_b.

        HOCBF: D_p B = n + P v k (orthogonal parts): sqrt(1 + (s k)^2); D_p L_g B = P k;
        |D_p L_f B| <= s / rho + 2 s^2 k / (sqrt(3) rho) (the max of q sqrt(4 (n.v)^2 + q^2)
        over |v| <= s is 2 s^2 / sqrt(3)); D_v B = n / alpha_1; D_v L_g B = 0;
        D_v L_f B = n + 2 P v k: sqrt(1 + 4 (s k)^2)."""
        s, z, one = speed, jnp.zeros_like(rho), jnp.ones_like(rho)
        if self.barrier == "hocbf":
            a1 = self.alpha1
            k = 1.0 / (a1 * rho)
            return jnp.stack([s / rho + 2.0 * s * s * k / (math.sqrt(3.0) * rho), k,
                              jnp.sqrt(1.0 + (s * k) ** 2), jnp.sqrt(1.0 + 4.0 * (s * k) ** 2),
                              z, one / a1])
        ab = self.braking
        k = 1.0 / (ab * rho)
        return jnp.stack([s / rho + s**3 * k / rho, s * k, jnp.sqrt(1.0 + (s * s * k / 2) ** 2),
                          jnp.sqrt(1.0 + jnp.maximum(0.0, 2.0 * k * s * s - 1.0) ** 2 / 3.0),
                          one / ab, s / ab * one])
