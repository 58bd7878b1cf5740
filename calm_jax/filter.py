"""The MR-CBF safety filter: a 2-D second-order-cone QP solved branch-free.

Problem (DESIGN.md section 4)::

    minimise ||u - u_nom||^2  over u in R^2
    s.t.     G_k . u - b_k ||u|| >= c_k     for every unmasked row k
             |u_0| <= v_max, |u_1| <= v_max

Method. Write ``u = rho e(theta)`` with ``e = (cos, sin)``. Along a fixed direction every
constraint (cone row or box face) is an interval on ``rho >= 0``: with ``q = G_k . e - b_k`` the row
reads ``rho q >= c_k``. The best ``rho`` on a ray is a clip of ``u_nom . e`` into the intersection,
so only ``theta`` is left to choose. The four box faces are rows too (``-s e_i . u >= -v_max``, with
``b = 0``), so one formula covers cones, faces and corners. Candidate directions:

1. a ring of ``n_ring`` equally spaced directions;
2. the direction of ``u_nom``;
3. every pairwise vertex: both rows active gives ``(c_i G_j - c_j G_i) . e = c_i b_j - c_j b_i``,
   i.e. ``a . e = d``, two closed-form solutions;
4. the projection of ``u_nom`` on each row alone (the single-active optimum), exact for every
   row: ``u(mu) = shrink(u_nom + mu G_k, mu b_k)`` with the multiplier ``mu`` the root of a
   monotone scalar equation (Newton; one step for half-planes and box faces);
5. ``refine_rounds`` rounds of ``n_refine`` directions in a shrinking window around the best,
   then ``newton_steps`` safeguarded Newton steps on the 1-D cost ``f(theta)`` (a safety net
   for rounding, float32 and unconverged projections);
6. ``u = 0``.

In 2-D at most two constraints are active at the optimum, so for ``b >= 0`` (convex rows) the
candidates 2-4 and 6 contain the exact optimum; for ``b = 0`` they are closed forms. ``f(theta)``
has no spurious local minimum on the (connected) arc of feasible directions, so the bracketing
refinement also converges to the optimum on its own. Every candidate is checked by direct
evaluation of its slacks, so the selected ``u`` never violates a constraint beyond a
rounding-level tolerance whatever the search does.

Derivatives (``jax.grad`` through the result) are those of the winning closed form (vertex,
projection, nominal) or, at a smooth stationary point of ``f``, the implicit-function derivative
``-d f' / f''``; the search itself runs under ``stop_gradient``. At an infeasible problem the
least-violating input has no meaningful derivative (it is finite).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax._math import safe_sqrt

N_RING = 64
"""Directions in the coarse ring."""
N_REFINE = 16
"""Directions per refinement round."""
REFINE_ROUNDS = 5
"""Refinement rounds; each shrinks the window by ``2 / (N_REFINE - 1)``."""
NEWTON_STEPS = 2
"""Safeguarded Newton steps on ``f(theta)`` after the refinement."""
PROJECTION_STEPS = 16
"""Newton steps for the multiplier of each single-row projection of ``u_nom``."""
NORM_BOUNDS = ("exact", "conservative")

_SQRT2 = math.sqrt(2.0)
# Unit box rows: -s e_i . u >= -v_max for the faces u_0 <= v, u_0 >= -v, u_1 <= v, u_1 >= -v.
_BOX_G = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])


class FilterResult(NamedTuple):
    """Output of :func:`safety_filter`.

    u: ``(2,)`` filtered input, always inside the box.
    feasible: ``()`` bool, True iff ``u`` satisfies every unmasked row with its own ``||u||``
        (up to a relative tolerance of 1e-10 in float64, 1e-6 in float32).
    violation: ``()`` max over unmasked rows of ``max(0, c_k - G_k u + b_k ||u||)``; 0 if feasible.
    active: ``()`` bool, True iff the filter intervened (``u`` differs from ``u_nom``).
    """

    u: jax.Array
    feasible: jax.Array
    violation: jax.Array
    active: jax.Array


class _Rows(NamedTuple):
    """Constraint rows ``G . u - b ||u|| >= c``, each scaled to max-abs entry 1 by ``scale``."""

    G: jax.Array  # (K, 2)
    c: jax.Array  # (K,)
    b: jax.Array  # (K,)
    scale: jax.Array  # (K,) positive; raw row = scale * normalised row
    g_norm: jax.Array  # (K,) ||G_k|| of the normalised row


class _Candidates(NamedTuple):
    """Evaluated candidates ``u = rho e(theta)``, all fields ``(M,)``."""

    theta: jax.Array
    cap: jax.Array  # upper limit on rho (0 for the u = 0 candidate)
    rho: jax.Array
    cost: jax.Array  # ||u - u_nom||^2 - ||u_nom||^2
    feasible: jax.Array
    violation: jax.Array  # raw units


# ---------------------------------------------------------------------------------------------
# NaN-safe primitives (finite values and finite derivatives everywhere).


def _safe_norm2(x, y):
    """``hypot(x, y)`` with a zero (not NaN) derivative at the origin."""
    nz = (x != 0) | (y != 0)
    return jnp.where(nz, jnp.hypot(jnp.where(nz, x, 1.0), jnp.where(nz, y, 0.0)), 0.0)


def _safe_atan2(y, x):
    """``atan2(y, x)``, 0 at the origin with finite derivatives."""
    nz = (x != 0) | (y != 0)
    return jnp.arctan2(jnp.where(nz, y, 0.0), jnp.where(nz, x, 1.0))


def _norm(u):
    """``||u||`` of a ``(2,)`` vector."""
    return _safe_norm2(u[0], u[1])


# ---------------------------------------------------------------------------------------------
# Public helper.


def constraint_slack(u, G, c, b=None):
    """Slack ``G u - b ||u|| - c`` of every row: ``u`` ``(2,)``, ``G`` ``(K, 2)`` -> ``(K,)``."""
    u, G, c = jnp.asarray(u), jnp.asarray(G), jnp.asarray(c)
    b = jnp.zeros_like(c) if b is None else jnp.asarray(b)
    return G @ u - b * _norm(u) - c


# ---------------------------------------------------------------------------------------------
# Building blocks.


def _normalise(G, c, b):
    scale = jnp.maximum(jnp.max(jnp.abs(G), axis=-1), jnp.maximum(jnp.abs(c), jnp.abs(b)))
    scale = jnp.where(scale > 0, scale, 1.0)
    Gn = G / scale[:, None]
    return _Rows(Gn, c / scale, b / scale, scale, _safe_norm2(Gn[:, 0], Gn[:, 1]))


def _ray_bounds(theta, rows, reach):
    """Per-row interval ``[lo_k, hi_k]`` on ``rho`` along ``e(theta)``.

    Row k reads ``rho q_k >= c_k`` with ``q_k = G_k . e - b_k``. ``reach`` bounds every ``rho``
    (>= the box radius in any direction); a bound beyond it is replaced by ``reach`` before
    dividing, so no division overflows, and a row that cannot be met along the ray gets
    ``lo_k = reach`` (if ``q_k > 0``) or ``lo_k = 0`` (then it stays violated). Returns
    ``e (2,), q, lo_k, hi_k (K,)``.
    """
    e = jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    q = rows.G @ e - rows.b
    lower = rows.c > 0  # needs rho >= c/q (impossible if q <= 0)
    lower_in = lower & (q * reach >= rows.c)
    lo_k = jnp.where(
        lower_in,
        rows.c / jnp.where(lower_in, q, 1.0),
        jnp.where(lower & (q > 0), reach, 0.0),
    )
    upper_in = (rows.c <= 0) & (q < 0) & (q * reach < rows.c)  # rho <= c/q < reach
    hi_k = jnp.where(upper_in, rows.c / jnp.where(upper_in, q, -1.0), reach)
    return e, q, lo_k, hi_k


def _on_ray(theta, cap, rows, u_nom, reach, rtol):
    """Best ``rho`` in ``[0, cap]`` along ``e(theta)`` and its cost, feasibility and violation.

    ``rows`` ends with the 4 box rows. Scalars in, scalars out.
    """
    e, q, lo_k, hi_k = _ray_bounds(theta, rows, reach)
    along = u_nom @ e
    lo = jnp.maximum(jnp.max(lo_k), 0.0)
    hi = jnp.minimum(jnp.min(hi_k), cap)
    # Empty interval (an infeasible ray, or a vertex direction off by rounding): balance the
    # violations |q| |rho - bound| of the binding lower and upper rows, inside the box.
    w_lo, w_hi = jnp.abs(q[jnp.argmax(lo_k)]), jnp.abs(q[jnp.argmin(hi_k)])
    w = w_lo + w_hi
    balanced = jnp.where(w > 0, (lo * w_lo + hi * w_hi) / jnp.where(w > 0, w, 1.0), lo)
    hi_box = jnp.min(hi_k[-4:])  # the box rows come last
    rho = jnp.where(lo <= hi, jnp.clip(along, lo, hi), jnp.clip(balanced, 0.0, hi_box))
    rho = jnp.minimum(rho, cap)
    slack = rho * q - rows.c  # normalised units; equals G.u - b||u|| - c for rho >= 0
    tol = 0.5 * rtol * (1.0 / rows.scale + jnp.abs(rows.c) + (rows.g_norm + jnp.abs(rows.b)) * rho)
    cost = rho * (rho - 2.0 * along)
    feasible = jnp.all(slack >= -tol) & jnp.isfinite(cost)
    violation = jnp.maximum(jnp.max(-slack * rows.scale), 0.0)
    return _Candidates(theta, cap, rho, cost, feasible, violation)


def _cost_derivatives(theta, rows, u_nom, reach):
    """``f'(theta)``, ``f''(theta)`` of the ray cost ``f = rho^2 - 2 rho (u_nom . e)``.

    On the smooth piece at ``theta``: ``rho = u_nom . e`` (interior), ``rho = c_k / q_k`` (row k
    bounds the ray), or ``rho = 0`` (both 0). Derivatives w.r.t. ``theta`` use
    ``e' = e_perp``, ``e'' = -e``.
    """
    e, q, lo_k, hi_k = _ray_bounds(theta, rows, reach)
    e_perp = jnp.stack([-e[1], e[0]])
    along, along_1 = u_nom @ e, u_nom @ e_perp  # along'' = -along
    lo, hi = jnp.max(lo_k), jnp.min(hi_k)
    k = jnp.where(along < lo, jnp.argmax(lo_k), jnp.argmin(hi_k))
    bound = (along < lo) | (along > hi)
    zero = bound & (jnp.where(along < lo, lo, hi) <= 0)
    q_k, c_k = q[k], rows.c[k]
    q_1 = rows.G[k] @ e_perp
    q_2 = -(q_k + rows.b[k])
    q_safe = jnp.where(q_k != 0, q_k, 1.0)
    rho = c_k / q_safe
    rho_1 = -rho * q_1 / q_safe
    rho_2 = -(2.0 * rho_1 * q_1 + rho * q_2) / q_safe
    slope_bound = 2.0 * (rho * rho_1 - rho_1 * along - rho * along_1)
    curv_bound = 2.0 * (
        rho_1 * rho_1 + rho * rho_2 - rho_2 * along - 2.0 * rho_1 * along_1 + rho * along
    )
    slope_free = -2.0 * along * along_1
    curv_free = -2.0 * (along_1 * along_1 - along * along)
    slope = jnp.where(zero, 0.0, jnp.where(bound, slope_bound, slope_free))
    curvature = jnp.where(zero, 0.0, jnp.where(bound, curv_bound, curv_free))
    return slope, curvature


def _best_index(cand, rtol):
    """Index of the cheapest feasible candidate, else of the least violating (near-ties, within
    ``rtol``: the cheapest)."""
    big = jnp.asarray(jnp.inf, cand.cost.dtype)
    cost = jnp.where(jnp.isfinite(cand.cost), cand.cost, big)
    violation = jnp.where(jnp.isfinite(cand.violation), cand.violation, big)
    least = jnp.min(violation)
    i_feasible = jnp.argmin(jnp.where(cand.feasible, cost, big))
    i_least = jnp.argmin(jnp.where(violation <= least + rtol * (1.0 + least), cost, big))
    return jnp.where(jnp.any(cand.feasible), i_feasible, i_least)


def _take(cand, i):
    return jax.tree.map(lambda x: x[i][None], cand)


def _concat(a, b):
    return jax.tree.map(lambda x, y: jnp.concatenate([x, y]), a, b)


def _merge(best, new, rtol, scale):
    """Best of the ``(1,)`` incumbent and the ``(M,)`` new candidates, as a ``(1,)`` candidate.

    The incumbent wins ties up to the rounding error of the costs (``scale = ||u_nom||``), so a
    closed-form optimum is never displaced by a search direction that is merely as good.
    """
    eps = jnp.finfo(best.cost.dtype).eps
    rounding = 16.0 * eps * (best.rho + scale) ** 2
    both = _concat(best, new)
    return _take(both, _best_index(_concat(best._replace(cost=best.cost - rounding), new), rtol))


def _vertex_directions(rows):
    """Directions where rows i and j are active together.

    ``rho q_i = c_i`` and ``rho q_j = c_j`` give ``(c_i G_j - c_j G_i) . e = c_i b_j - c_j b_i``,
    i.e. ``a . e = d``. ``(K, ...)`` rows -> ``(2 P,)`` angles for the ``P`` pairs (both roots;
    spurious ones are harmless candidates).
    """
    i, j = np.triu_indices(rows.c.shape[0], 1)
    a = rows.c[i, None] * rows.G[j] - rows.c[j, None] * rows.G[i]
    d = rows.c[i] * rows.b[j] - rows.c[j] * rows.b[i]
    norm_a = _safe_norm2(a[:, 0], a[:, 1])
    phi = _safe_atan2(a[:, 1], a[:, 0])
    cos_half = jnp.clip(d / jnp.where(norm_a > 0, norm_a, 1.0), -1.0, 1.0)
    half = jnp.arctan2(safe_sqrt(1.0 - cos_half * cos_half), cos_half)
    return jnp.concatenate([phi + half, phi - half])


def _shrink_path(mu, rows, u_nom):
    """Single-row Lagrangian minimiser ``u(mu) = max(|w| - mu b, 0) w / |w|``, ``w = u_nom + mu G``.

    It minimises ``||u - u_nom||^2 / 2 - mu (G . u - b ||u||)`` for each row; ``mu (K,)``.
    Returns ``w (K, 2)`` and ``phi = G . u(mu) - b ||u(mu)|| - c``, ``phi' = d phi / d mu``
    (``(K,)``; ``phi`` is non-decreasing in ``mu``).
    """
    w = u_nom[None, :] + mu[:, None] * rows.G
    norm_w = _safe_norm2(w[:, 0], w[:, 1])
    safe_w = jnp.where(norm_w > 0, norm_w, 1.0)
    along = jnp.sum(rows.G * w, axis=-1) / safe_w  # G . w / |w|
    radius = jnp.maximum(norm_w - mu * rows.b, 0.0)  # ||u(mu)||
    phi = radius * (along - rows.b) - rows.c
    gg = jnp.sum(rows.G * rows.G, axis=-1)
    # Where u(mu) = 0 (|w| <= mu b) phi is flat; the right-limit slope is used there instead,
    # so Newton keeps moving out of the flat stretch.
    dphi = (along - rows.b) ** 2 + radius * (gg - along * along) / safe_w
    return w, phi, dphi


def _projection_directions(rows, u_nom, n_iter):
    """Direction of the projection of ``u_nom`` on each row's boundary alone: ``(K,)``.

    The projection on ``{G . u - b ||u|| >= c}`` is ``u(mu)`` of :func:`_shrink_path` at the
    root ``mu >= 0`` of the monotone ``phi`` (``mu = 0`` if ``u_nom`` satisfies the row), found
    by ``n_iter`` Newton steps from 0 (exact after one step for ``b = 0`` and box faces). The
    iterations carry no derivative; a last Newton step gives the implicit-function one.
    """

    fixed_rows, fixed_u = jax.lax.stop_gradient((rows, u_nom))

    def newton(mu, _):
        _, phi, dphi = _shrink_path(mu, fixed_rows, fixed_u)
        ok = dphi > 0
        return jnp.maximum(mu - jnp.where(ok, phi / jnp.where(ok, dphi, 1.0), 0.0), 0.0), None

    # For c > 0 the root lies beyond the stretch where u(mu) = 0, i.e. beyond the larger root of
    # |u_nom + mu G|^2 = mu^2 b^2: start there.
    quad_a = jnp.sum(fixed_rows.G * fixed_rows.G, axis=-1) - fixed_rows.b**2
    quad_b = fixed_rows.G @ fixed_u
    disc = quad_b**2 - quad_a * (fixed_u @ fixed_u)
    beyond = (fixed_rows.c > 0) & (quad_a > 0) & (disc > 0)
    exit_mu = (safe_sqrt(disc) - quad_b) / jnp.where(beyond, quad_a, 1.0)
    mu0 = jnp.where(beyond, jnp.maximum(exit_mu, 0.0), 0.0)
    mu, _ = jax.lax.scan(newton, mu0, None, length=n_iter)
    _, phi, dphi = _shrink_path(mu, rows, u_nom)
    ok = (mu > 0) & (dphi > 0)
    mu = mu - jnp.where(ok, phi / jnp.where(ok, dphi, 1.0), 0.0)
    w, _, _ = _shrink_path(mu, rows, u_nom)
    return _safe_atan2(w[:, 1], w[:, 0])


def _newton_direction(theta, slope, curvature, max_step):
    """Safeguarded Newton step from ``theta``, limited to ``+-max_step``."""
    ok = (curvature > 0) & jnp.isfinite(curvature) & jnp.isfinite(slope)
    newton = -slope / jnp.where(ok, curvature, 1.0)
    down = jnp.where(jnp.isfinite(slope), -jnp.sign(slope), 0.0) * max_step
    return theta + jnp.clip(jnp.where(ok, newton, down), -max_step, max_step)


def _search(rows, u_nom, reach, rtol, n_ring, n_refine, refine_rounds, newton_steps, n_proj):
    """Candidates 1-6 of the module docstring; returns the best as a ``(1,)`` candidate and the
    final sample spacing (the optimum lies within it of the best direction).

    Candidates are evaluated on stop-gradient copies of the rows: only the closed-form
    directions (2-4) carry derivatives; the search directions (1, 5) carry none.
    """
    dtype = u_nom.dtype
    fixed_rows, fixed_u, fixed_reach = jax.lax.stop_gradient((rows, u_nom, reach))

    def on_rays(thetas, caps):
        return jax.vmap(_on_ray, in_axes=(0, 0, None, None, None, None))(
            thetas, caps, fixed_rows, fixed_u, fixed_reach, rtol
        )

    def on_rays_uncapped(thetas):
        return on_rays(thetas, jnp.broadcast_to(fixed_reach, thetas.shape))

    # 2-4 and 6 (nominal direction, vertices, projections, u = 0 with cap 0), then the ring (1).
    closed_form = jnp.concatenate(
        [
            _safe_atan2(u_nom[1], u_nom[0])[None],
            _vertex_directions(rows),
            _projection_directions(rows, u_nom, n_proj),
            jnp.zeros((1,), dtype),
        ]
    )
    n_closed = closed_form.shape[0]
    ring = jnp.arange(n_ring, dtype=dtype) * (2.0 * math.pi / n_ring)
    caps = jnp.full(n_closed + n_ring, fixed_reach).at[n_closed - 1].set(0.0)
    cand = on_rays(jnp.concatenate([closed_form, ring]), caps)
    closed, ringed = (
        jax.tree.map(lambda x, sl=sl: x[sl], cand)
        for sl in (slice(None, n_closed), slice(n_closed, None))
    )
    scale = _norm(fixed_u)
    best = _merge(_take(closed, _best_index(closed, rtol)), ringed, rtol, scale)

    # 5: bracketing refinement (the optimum lies within one sample spacing of the best sample),
    # then safeguarded Newton steps. Loops are scans so the body compiles once.
    shrink = 2.0 / (n_refine - 1)
    half_widths = jnp.asarray(2.0 * math.pi / n_ring * shrink ** np.arange(refine_rounds), dtype)
    offsets = jnp.linspace(-1.0, 1.0, n_refine, dtype=dtype)

    def refine(best, half_width):
        theta = jax.lax.stop_gradient(best.theta[0])
        return _merge(best, on_rays_uncapped(theta + half_width * offsets), rtol, scale), None

    best, _ = jax.lax.scan(refine, best, half_widths)
    window = 2.0 * math.pi / n_ring * shrink**refine_rounds

    # Newton from the best direction and from its two grid neighbours: the optimum lies between
    # the neighbours, possibly on a different smooth piece of f than the best (near a kink).
    starts = jnp.asarray([-window, 0.0, window], dtype)

    def newton(best, _):
        theta = jax.lax.stop_gradient(best.theta[0]) + starts
        slope, curvature = jax.vmap(_cost_derivatives, in_axes=(0, None, None, None))(
            theta, fixed_rows, fixed_u, fixed_reach
        )
        theta = _newton_direction(theta, slope, curvature, window)
        return _merge(best, on_rays_uncapped(theta), rtol, scale), None

    best, _ = jax.lax.scan(newton, best, None, length=newton_steps)
    return best, window


def _implicit_direction(best, rows, u_nom, reach, window):
    """The best direction, with the implicit-function derivative ``-d f' / f''`` attached where it
    is a smooth stationary point of ``f`` (``|f' / f''| <= window``, ``f'' > 0``); elsewhere the
    derivative of its closed form. The value is unchanged."""
    theta = jax.lax.stop_gradient(best.theta[0])
    slope, curvature = _cost_derivatives(theta, rows, u_nom, reach)
    smooth = (curvature > 0) & jnp.isfinite(curvature) & jnp.isfinite(slope)
    step = jnp.where(smooth, -slope / jnp.where(smooth, curvature, 1.0), 0.0)
    stationary = smooth & (jnp.abs(jax.lax.stop_gradient(step)) <= window)
    return jnp.where(stationary, theta + (step - jax.lax.stop_gradient(step)), best.theta[0])


def _check_static(
    top_k, norm_bound, n_ring, n_refine, refine_rounds, newton_steps, projection_steps
):
    if norm_bound not in NORM_BOUNDS:
        raise ValueError(f"norm_bound must be one of {NORM_BOUNDS}, got {norm_bound!r}")
    if top_k is not None and (isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1):
        raise ValueError(f"top_k must be None or a positive int, got {top_k!r}")
    for name, value, least in (
        ("n_ring", n_ring, 4),
        ("n_refine", n_refine, 3),
        ("refine_rounds", refine_rounds, 0),
        ("newton_steps", newton_steps, 0),
        ("projection_steps", projection_steps, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name} must be an int >= {least}, got {value!r}")


# ---------------------------------------------------------------------------------------------
# The filter.


def safety_filter(
    u_nom,
    G,
    c,
    v_max,
    b=None,
    *,
    mask=None,
    top_k=None,
    norm_bound="exact",
    n_ring=N_RING,
    n_refine=N_REFINE,
    refine_rounds=REFINE_ROUNDS,
    newton_steps=NEWTON_STEPS,
    projection_steps=PROJECTION_STEPS,
) -> FilterResult:
    """Minimise ``||u - u_nom||^2`` s.t. ``G_k u - b_k ||u|| >= c_k`` and ``|u_i| <= v_max``.

    Args:
      u_nom: ``(2,)`` nominal input.
      G: ``(K, 2)`` constraint gradients; c: ``(K,)`` right-hand sides.
      v_max: ``()`` box half-width (negative values are treated as 0).
      b: ``(K,)`` norm coefficients (``b >= 0`` for the MR-CBF margin); zeros if None.
      mask: ``(K,)`` bool, rows with False are ignored whatever their values; all True if None.
      top_k: static; only the ``top_k`` rows with the smallest lower bound of their slack over the
        box enter the candidate search (rows with a non-negative bound are provably inert). All
        rows are still checked against the returned ``u``, so ``feasible`` stays truthful.
      norm_bound: static; ``"exact"`` keeps ``||u||``; ``"conservative"`` replaces it by the box
        bound ``sqrt(2) v_max`` (rows become half-planes ``G_k u >= c_k + b_k sqrt(2) v_max``),
        and ``feasible``/``violation`` refer to those half-planes.
      n_ring, n_refine, refine_rounds, newton_steps, projection_steps: static search
        resolution (module docstring, items 1, 5 and 4).

    Returns:
      :class:`FilterResult` (``u`` ``(2,)``; ``feasible``, ``violation``, ``active`` scalars).
      When no input is feasible, ``u`` is the least violating candidate and ``feasible`` is False.
    """
    _check_static(
        top_k, norm_bound, n_ring, n_refine, refine_rounds, newton_steps, projection_steps
    )
    operands = (u_nom, G, c, v_max) + (() if b is None else (b,))
    dtype = jnp.result_type(*operands, float)
    u_nom = jnp.asarray(u_nom, dtype)
    G = jnp.asarray(G, dtype)
    c = jnp.asarray(c, dtype)
    K = c.shape[0] if c.ndim == 1 else -1
    b = jnp.zeros((max(K, 0),), dtype) if b is None else jnp.asarray(b, dtype)
    mask = jnp.ones((max(K, 0),), bool) if mask is None else jnp.asarray(mask, bool)
    if u_nom.shape != (2,) or G.shape != (K, 2) or b.shape != (K,) or mask.shape != (K,):
        raise ValueError(
            "safety_filter expects u_nom (2,), G (K, 2), c, b, mask (K,); got "
            f"u_nom {u_nom.shape}, G {G.shape}, c {c.shape}, b {b.shape}, mask {mask.shape}"
        )
    v = jnp.maximum(jnp.asarray(v_max, dtype), 0.0)
    if v.shape != ():
        raise ValueError(f"v_max must be a scalar, got shape {v.shape}")
    rtol = 1e-10 if dtype == jnp.float64 else 1e-6
    reach = _SQRT2 * v

    if norm_bound == "conservative":
        c = c + b * reach
        b = jnp.zeros_like(b)
    # Masked rows become the inert row 0 . u - 0 ||u|| >= -1 (their values never enter arithmetic).
    G_live = jnp.where(mask[:, None], G, 0.0)
    c_live = jnp.where(mask, c, -1.0)
    b_live = jnp.where(mask, b, 0.0)

    rows = _normalise(G_live, c_live, b_live)
    if top_k is not None and top_k < K:
        slack_lower_bound = (
            -(jnp.abs(rows.G[:, 0]) + jnp.abs(rows.G[:, 1])) * v
            - jnp.maximum(rows.b, 0.0) * reach
            - rows.c
        )
        _, keep = jax.lax.top_k(-slack_lower_bound, top_k)
        rows = jax.tree.map(lambda x: x[keep], rows)
    box = _normalise(jnp.asarray(_BOX_G, dtype), -jnp.broadcast_to(v, (4,)), jnp.zeros((4,), dtype))
    rows = _concat(rows, box)

    best, window = _search(
        rows, u_nom, reach, rtol, n_ring, n_refine, refine_rounds, newton_steps, projection_steps
    )
    theta = _implicit_direction(best, rows, u_nom, reach, window)
    rho = _on_ray(theta, best.cap[0], rows, u_nom, reach, rtol).rho
    u_polar = jnp.clip(rho * jnp.stack([jnp.cos(theta), jnp.sin(theta)]), -v, v)

    # The box projection of u_nom minimises over the box; if it is feasible it is the optimum
    # (u_nom itself when feasible): return it bit-exactly.
    u_box = jnp.clip(u_nom, -v, v)
    box_ok = jnp.all(constraint_slack(u_box, G_live, c_live, b_live) >= 0)
    u = jnp.where(box_ok, u_box, u_polar)

    # Truthful flags: every unmasked row (pruned or not) against the returned u.
    slack = constraint_slack(u, G_live, c_live, b_live)
    norm_u = _norm(u)
    g_norm = _safe_norm2(G_live[:, 0], G_live[:, 1])
    tol = rtol * (1.0 + jnp.abs(c_live) + (g_norm + jnp.abs(b_live)) * norm_u)
    feasible = jnp.all(slack >= -tol)
    violation = jnp.where(feasible, 0.0, jnp.max(jnp.maximum(-slack, 0.0), initial=0.0))
    step_tol = max(1e-9, 100.0 * float(jnp.finfo(dtype).eps))
    active = _norm(u - u_nom) > step_tol * (1.0 + _norm(u_nom))
    return FilterResult(u, feasible, violation.astype(dtype), active)
