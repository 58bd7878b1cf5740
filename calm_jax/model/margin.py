"""MR-CBF margin (eq. 7, 9, 14) and the robust constraint (6) in filter form.

Per obstacle k with Lipschitz constants (L_LfB, L_LgB, L_B) of each error block j and the
block's error bound eps_j (the position's first; the single integrator has only it):
    a_k = sum_j (L_LfB,j + gamma L_B,j) eps_j,   b_k = sum_j L_LgB,j eps_j      (eq. 9 / 14)
    L_g B(x_hat) u - b_k ||u|| >= -gamma B(x_hat) - L_f B(x_hat) + a_k           (eq. 6, 7)
i.e. rows G_k u - b_k ||u|| >= c_k of :func:`calm_jax.model.filter.qp.safety_filter`. The blocks add
because |m(x) - m(x_hat)| <= |m(x) - m(x')| + |m(x') - m(x_hat)| through the state x' that
takes x_hat's position and x's other coordinates.
"""

from __future__ import annotations

from calm_jax.core.math import safe_norm


def margin_coefficients(L, eps, gamma):
    """(a, b) of eq. (9) from L (K, 3J) (block-major (L_LfB, L_LgB, L_B)) and eps (J bounds,
    or one () for J = 1); -> (K,), (K,)."""
    eps = eps if isinstance(eps, tuple | list) else (eps,)
    a = (L[:, 0] + gamma * L[:, 2]) * eps[0]
    b = L[:, 1] * eps[0]
    for j in range(1, len(eps)):
        a = a + (L[:, 3 * j] + gamma * L[:, 3 * j + 2]) * eps[j]
        b = b + L[:, 3 * j + 1] * eps[j]
    return a, b


def constraint_rows(h, lfh, lgh, a, gamma):
    """Rows (G (K, 2), c (K,)) of constraint (6) for the single-integrator barriers."""
    return lgh, -gamma * h - lfh + a


def safety_margin(a, b, u):
    """M(x_hat) = a + b ||u|| of eq. (7) per obstacle; -> (K,)."""
    return a + b * safe_norm(u)


def robust_barrier(h, a, gamma):
    """h(x_hat) - a / gamma: the barrier value beyond the standstill margin, (K,).

    This is what the supervisor reads as its clearance h_hat (docs/design.md, 'Supervisor':
    raw h(x_hat) is never below h_rel where the margin stops the robot, so relax would never
    fire).
    """
    return h - a / gamma
