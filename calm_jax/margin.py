"""MR-CBF margin (eq. 7, 9, 14) and the robust constraint (6) in filter form.

Per obstacle k with Lipschitz constants (L_Lfh, L_Lgh, L_h) and error radius eps:
    a_k = (L_Lfh + gamma L_h) eps,   b_k = L_Lgh eps                     (eq. 9 / 14)
    L_g h(x_hat) u - b_k ||u|| >= -gamma h(x_hat) - L_f h(x_hat) + a_k      (eq. 6, with eq. 7)
i.e. rows G_k u - b_k ||u|| >= c_k of :func:`calm_jax.filter.safety_filter`.
"""

from __future__ import annotations

from calm_jax._math import safe_norm


def margin_coefficients(L, eps, gamma):
    """(a, b) of eq. (9) from L (K, 3) = (L_Lfh, L_Lgh, L_h) and eps (); -> (K,), (K,)."""
    a = (L[:, 0] + gamma * L[:, 2]) * eps
    b = L[:, 1] * eps
    return a, b


def constraint_rows(h, lfh, lgh, a, gamma):
    """Rows (G (K, 2), c (K,)) of constraint (6) for the single-integrator barriers."""
    return lgh, -gamma * h - lfh + a


def safety_margin(a, b, u):
    """M(x_hat) = a + b ||u|| of eq. (7) per obstacle; -> (K,)."""
    return a + b * safe_norm(u)


def robust_barrier(h, a, gamma):
    """h(x_hat) - a / gamma: the barrier value beyond the standstill margin, (K,).

    This is what the supervisor reads as its clearance h_hat (DESIGN §6: raw h(x_hat) is never
    below h_rel where the margin stops the robot, so relax would never fire).
    """
    return h - a / gamma
