"""The MR-CBF safety filter: a 2-D second-order-cone QP solved exactly by KKT enumeration.

Problem (DESIGN.md section 4)::

    minimise ||u - u_nom||^2  over u in R^2
    s.t.     G_k . u - b_k ||u|| >= c_k     for every unmasked row k   (b_k >= 0)
             |u_0| <= v_max, |u_1| <= v_max

Every row is convex (``-b ||u||`` is concave for ``b >= 0``), so the problem is convex and its
optimum is the unique KKT point. In 2-D at most two constraints are active there, so the
optimum is one of these closed-form candidates (the active set of each in brackets):

1. ``clip(u_nom)`` [box faces only; the optimum of the box alone, hence of the whole problem
   whenever it satisfies every row];
2. ``u = 0`` [the apex of the cones, where ``||u||`` is not differentiable];
3. the projection of ``u_nom`` on each cone row alone, ``u(mu) = shrink(u_nom + mu G, mu b)``
   with the multiplier ``mu`` the root of a monotone scalar equation (Newton; exact after one
   step for a half-plane) [one row];
4. the boundary intersections of every pair of rows, cone/cone and cone/box face: with
   ``u = rho e``, ``||e|| = 1``, both rows active means ``rho (G_i . e - b_i) = c_i`` and
   ``rho (G_j . e - b_j) = c_j``; eliminating ``rho`` gives the line
   ``(c_i G_j - c_j G_i) . e = c_i b_j - c_j b_i`` met by the unit circle at two directions
   ``e``, each with one ``rho`` [two rows].

Pairs of box faces are not needed: if only faces are active the optimum is candidate 1. Each
candidate is clipped into the box and checked by direct evaluation of its slacks; the result is
the cheapest candidate that satisfies every row up to a rounding-level tolerance. No angle, no
search: a solve costs O(top_k^2) closed forms and O(top_k^3) slack evaluations.

Derivatives (``jax.grad`` through the result) are those of the winning closed form (for a
projection, the implicit-function derivative of its multiplier). At an infeasible problem the
least-violating candidate is returned; it has no meaningful derivative (it is finite).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax._math import norm2, safe_norm, safe_sqrt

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
    """Constraint rows ``gx u_0 + gy u_1 - b ||u|| >= c``, each scaled to max-abs entry 1 by
    ``scale``; all fields ``(K,)`` (components kept apart: no size-2 axes in the batched
    program)."""

    gx: jax.Array
    gy: jax.Array
    c: jax.Array
    b: jax.Array
    scale: jax.Array  # positive; raw row = scale * normalised row
    g_norm: jax.Array  # ||G_k|| of the normalised row


# ---------------------------------------------------------------------------------------------
# NaN-safe primitives (finite values and finite derivatives everywhere).


def _safe_div(num, den, ok):
    """``num / den`` where ``ok``, else 0 (no inf/NaN in values or gradients)."""
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


# ---------------------------------------------------------------------------------------------
# Public helper.


def constraint_slack(u, G, c, b=None):
    """Slack ``G u - b ||u|| - c`` of every row: ``u`` ``(2,)``, ``G`` ``(K, 2)`` -> ``(K,)``."""
    u, G, c = jnp.asarray(u), jnp.asarray(G), jnp.asarray(c)
    b = jnp.zeros_like(c) if b is None else jnp.asarray(b)
    return G[:, 0] * u[0] + G[:, 1] * u[1] - b * safe_norm(u) - c


# ---------------------------------------------------------------------------------------------
# Candidates.


def _normalise(gx, gy, c, b):
    scale = jnp.maximum(jnp.maximum(jnp.abs(gx), jnp.abs(gy)), jnp.maximum(jnp.abs(c), jnp.abs(b)))
    scale = jnp.where(scale > 0, scale, 1.0)
    gx, gy = gx / scale, gy / scale
    return _Rows(gx, gy, c / scale, b / scale, scale, norm2(gx, gy))


def _vertex(i, j, sign):
    """Boundary intersection of rows ``i`` and ``j`` (each a ``(gx, gy, c, b)`` tuple of
    broadcastable arrays) on the root ``sign`` (+-1); -> ``ux, uy, valid``.

    With ``u = rho e``, ``||e|| = 1``, both rows active means ``rho (G . e - b) = c`` for each;
    eliminating ``rho`` gives ``a . e = d`` with ``a = c_i G_j - c_j G_i`` and
    ``d = c_i b_j - c_j b_i``, so ``e = t a^ + sign sqrt(1 - t^2) a^_perp``, ``t = d / ||a||``
    (no angle is formed: ``e`` is a unit vector and meets the line to rounding). ``rho`` comes
    from the row with the larger ``|G . e - b|``. Valid where ``a != 0``, ``|t| <= 1`` and
    ``rho >= 0``.
    """
    (gxi, gyi, ci, bi), (gxj, gyj, cj, bj) = i, j
    ax, ay = ci * gxj - cj * gxi, ci * gyj - cj * gyi
    d = ci * bj - cj * bi
    norm_a = norm2(ax, ay)
    has_line = norm_a > 0
    ax, ay = _safe_div(ax, norm_a, has_line), _safe_div(ay, norm_a, has_line)
    t = _safe_div(d, norm_a, has_line)
    meets = has_line & (jnp.abs(t) <= 1.0)
    t = jnp.clip(t, -1.0, 1.0)
    s = sign * safe_sqrt(1.0 - t * t)
    ex, ey = t * ax - s * ay, t * ay + s * ax
    qi = gxi * ex + gyi * ey - bi
    qj = gxj * ex + gyj * ey - bj
    use_i = jnp.abs(qi) >= jnp.abs(qj)
    q = jnp.where(use_i, qi, qj)
    rho = _safe_div(jnp.where(use_i, ci, cj), q, q != 0)
    return rho * ex, rho * ey, meets & (q != 0) & (rho >= 0)


_SIGNS = np.array([1.0, -1.0])


def _vertices(rows, n_cone: int):
    """Candidate 4 for every pair (i, j), i < j, of a cone row i with a later row j (cone or
    box face; face/face pairs are not needed): ``ux, uy, valid`` of shape
    ``(2, n_cone, n_cone + 4)`` (root, i, j). Pairs with ``j <= i`` are invalid: an outer
    product is cheaper than a gather."""
    fields = (rows.gx, rows.gy, rows.c, rows.b)
    ux, uy, valid = _vertex(tuple(x[None, :n_cone, None] for x in fields),
                            tuple(x[None, None, :] for x in fields), _SIGNS[:, None, None])
    later = np.arange(n_cone)[:, None] < np.arange(rows.c.shape[0])[None, :]
    return ux, uy, valid & later[None]


def _shrink_path(mu, row, ux, uy):
    """Single-row Lagrangian minimiser ``u(mu) = max(|w| - mu b, 0) w / |w|``, ``w = u_nom + mu G``.

    It minimises ``||u - u_nom||^2 / 2 - mu (G . u - b ||u||)``; ``row`` is a :class:`_Rows`
    whose fields broadcast with ``mu``, ``u_nom = (ux, uy)``. Returns ``u(mu)`` as ``(x, y)``
    and ``phi = G . u(mu) - b ||u(mu)|| - c``, ``phi' = d phi / d mu`` (``phi`` is
    non-decreasing in ``mu``).
    """
    wx, wy = ux + mu * row.gx, uy + mu * row.gy
    norm_w = norm2(wx, wy)
    nz = norm_w > 0
    along = _safe_div(row.gx * wx + row.gy * wy, norm_w, nz)  # G . w / |w|
    radius = jnp.maximum(norm_w - mu * row.b, 0.0)  # ||u(mu)||
    phi = radius * (along - row.b) - row.c
    # Where u(mu) = 0 (|w| <= mu b) phi is flat; the right-limit slope is used there instead,
    # so Newton keeps moving out of the flat stretch.
    dphi = (along - row.b) ** 2 + _safe_div(radius * (row.g_norm**2 - along * along), norm_w, nz)
    shrink = _safe_div(radius, norm_w, nz)
    return (shrink * wx, shrink * wy), phi, dphi


def _multipliers(rows, ux, uy, n_iter):
    """Multiplier ``mu >= 0`` of the projection of ``u_nom = (ux, uy)`` on each row's set
    alone (candidate 3): the root of the monotone ``phi`` of :func:`_shrink_path` (``mu = 0``
    if ``u_nom`` satisfies the row), by ``n_iter`` Newton steps (exact after one for
    ``b = 0``); -> ``(K,)``. Carries no derivative (:func:`_projection` attaches it)."""
    rows, ux, uy = jax.lax.stop_gradient((rows, ux, uy))

    def newton(mu, _):
        _, phi, dphi = _shrink_path(mu, rows, ux, uy)
        return jnp.maximum(mu - _safe_div(phi, dphi, dphi > 0), 0.0), None

    # For c > 0 the root lies beyond the stretch where u(mu) = 0, i.e. beyond the larger root of
    # |u_nom + mu G|^2 = mu^2 b^2: start there.
    quad_a = rows.g_norm**2 - rows.b**2
    quad_b = rows.gx * ux + rows.gy * uy
    disc = quad_b**2 - quad_a * (ux**2 + uy**2)
    beyond = (rows.c > 0) & (quad_a > 0) & (disc > 0)
    mu0 = jnp.maximum(_safe_div(safe_sqrt(disc) - quad_b, quad_a, beyond), 0.0)
    return jax.lax.scan(newton, mu0, None, length=n_iter)[0]


def _projection(mu, row, ux, uy):
    """``u(mu)`` after one more Newton step, which carries the implicit-function derivative
    of the multiplier (its value is unchanged at a converged ``mu``); -> ``(x, y)``."""
    _, phi, dphi = _shrink_path(mu, row, ux, uy)
    mu = mu - _safe_div(phi, dphi, (mu > 0) & (dphi > 0))
    return _shrink_path(mu, row, ux, uy)[0]


def _evaluate(cx, cy, rows, u_nom, v, rtol, offset, n_bits):
    """Clip candidates ``(...)`` into the box, check them against every row, rank them;
    -> the smallest ``packed`` rank (an integer scalar).

    Rank: the cost ``||u - u_nom||^2`` if feasible, else ``worst + violation`` with ``worst``
    above every cost in the box, so the smallest picks the cheapest feasible candidate, or the
    least violating one when none is. The rank's bits (non-negative floats order like their
    bit patterns) keep the candidate's index ``offset + flat index`` in their low ``n_bits``:
    ONE integer min finds the winner (ranks closer than a relative 2^(n_bits - mantissa bits)
    tie, lowest index first; flat index in C order). This, and the unrolled rows loop, keep
    the whole evaluation one vectorised reduction: an argmin, a second consumer of the
    candidates or a reduction over a short row axis each cost several times more on CPU."""
    cx, cy = jnp.clip(cx, -v, v), jnp.clip(cy, -v, v)
    n = norm2(cx, cy)
    feasible = jnp.ones(cx.shape, bool)
    violation = jnp.zeros_like(cx)
    for k in range(rows.c.shape[0]):
        slack = cx * rows.gx[k] + cy * rows.gy[k] - n * rows.b[k] - rows.c[k]
        tol = 0.5 * rtol * (1.0 / rows.scale[k] + jnp.abs(rows.c[k])
                            + (rows.g_norm[k] + rows.b[k]) * n)
        feasible = feasible & (slack >= -tol)
        violation = jnp.maximum(violation, -slack * rows.scale[k])
    worst = 1.0 + (jnp.abs(u_nom[0]) + jnp.abs(u_nom[1]) + 2.0 * v) ** 2
    cost = (cx - u_nom[0]) ** 2 + (cy - u_nom[1]) ** 2
    rank = jnp.where(feasible, cost, worst + violation)
    bits = jax.lax.bitcast_convert_type(rank, _INT[rank.dtype.itemsize])
    index = jnp.asarray(offset, bits.dtype)
    for axis, stride in enumerate(np.cumprod((1,) + cx.shape[:0:-1])[::-1]):
        index = index + int(stride) * jax.lax.broadcasted_iota(bits.dtype, cx.shape, axis)
    # (no ravel: a reshape of the candidates splits the fusion and costs several times more)
    return jnp.min(((bits >> n_bits) << n_bits) | index)


_INT = {4: jnp.int32, 8: jnp.int64}


def _check_static(top_k, norm_bound, projection_steps):
    if norm_bound not in NORM_BOUNDS:
        raise ValueError(f"norm_bound must be one of {NORM_BOUNDS}, got {norm_bound!r}")
    if top_k is not None and (isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1):
        raise ValueError(f"top_k must be None or a positive int, got {top_k!r}")
    if (isinstance(projection_steps, bool) or not isinstance(projection_steps, int)
            or projection_steps < 1):
        raise ValueError(f"projection_steps must be an int >= 1, got {projection_steps!r}")


def _pick(x, i):
    """``x[i]`` for a small static-size ``x`` and a traced index (a one-hot sum, which keeps
    the derivative with respect to ``x``)."""
    return jnp.sum(jnp.where(jnp.arange(x.shape[0]) == i, x, 0.0))


def _solve(rows, with_box, u_nom, v, rtol, projection_steps):
    """Candidates 1-4 on the kept ``rows`` (``with_box``: the same plus the 4 box faces);
    -> the selected ``u (2,)``.

    The search runs on stop-gradient copies; the winner is then recomputed from its closed
    form on the live inputs, so derivatives are those of the winning closed form."""
    f_rows, f_box, f_u, f_v = jax.lax.stop_gradient((rows, with_box, u_nom, v))
    n_cone = rows.c.shape[0]
    mu = _multipliers(f_rows, f_u[0], f_u[1], projection_steps)
    px, py = _shrink_path(mu, f_rows, f_u[0], f_u[1])[0]
    vx, vy, valid = _vertices(f_box, n_cone)
    groups = [(jnp.stack([f_u[0], 0.0]), jnp.stack([f_u[1], 0.0])),  # clip(u_nom), u = 0
              (px, py),
              (jnp.where(valid, vx, 0.0), jnp.where(valid, vy, 0.0))]  # invalid: u = 0
    sizes = [g[0].size for g in groups]
    offsets = np.cumsum([0] + sizes)
    n_bits = int(offsets[-1] - 1).bit_length()
    packed = jnp.min(jnp.stack([_evaluate(cx, cy, f_rows, f_u, f_v, rtol, int(o), n_bits)
                                for (cx, cy), o in zip(groups, offsets, strict=False)]))
    flat = (packed & ((1 << n_bits) - 1)).astype(jnp.int32)
    group = jnp.sum(flat >= offsets[1:-1])
    index = flat - jnp.asarray(offsets[:-1], jnp.int32)[group]

    # The winner's closed form on the live inputs.
    u_box = jnp.clip(u_nom, -v, v)
    k = jnp.minimum(index, n_cone - 1)
    row = _Rows(*(_pick(x, k) for x in rows))
    u_proj = jnp.stack(_projection(_pick(mu, k), row, u_nom[0], u_nom[1]))
    width = n_cone + 4
    root, i, j = index // (n_cone * width), (index // width) % n_cone, index % width
    fields = (with_box.gx, with_box.gy, with_box.c, with_box.b)
    vx, vy, valid = _vertex(tuple(_pick(x, i) for x in fields), tuple(_pick(x, j) for x in fields),
                            jnp.where(root == 0, 1.0, -1.0))
    u_vertex = jnp.where(valid, jnp.stack([vx, vy]), 0.0)
    u = jnp.where(group == 0, jnp.where(index == 0, u_box, 0.0),
                  jnp.where(group == 1, u_proj, u_vertex))
    return jnp.clip(u, -v, v)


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
    projection_steps=PROJECTION_STEPS,
) -> FilterResult:
    """Minimise ``||u - u_nom||^2`` s.t. ``G_k u - b_k ||u|| >= c_k`` and ``|u_i| <= v_max``.

    Args:
      u_nom: ``(2,)`` nominal input.
      G: ``(K, 2)`` constraint gradients; c: ``(K,)`` right-hand sides.
      v_max: ``()`` box half-width (negative values are treated as 0).
      b: ``(K,)`` norm coefficients, ``b >= 0`` (the MR-CBF margin's); zeros if None. Negative
        entries are raised to 0, a sound tightening of the row.
      mask: ``(K,)`` bool, rows with False are ignored whatever their values; all True if None.
      top_k: static; only the ``top_k`` rows with the smallest lower bound of their slack over the
        box enter the candidates (rows with a non-negative bound are provably inert). All rows
        are still checked against the returned ``u``, so ``feasible`` stays truthful.
      norm_bound: static; ``"exact"`` keeps ``||u||``; ``"conservative"`` replaces it by the box
        bound ``sqrt(2) v_max`` (rows become half-planes ``G_k u >= c_k + b_k sqrt(2) v_max``),
        and ``feasible``/``violation`` refer to those half-planes.
      projection_steps: static; Newton steps of each single-row projection (candidate 3).

    Returns:
      :class:`FilterResult` (``u`` ``(2,)``; ``feasible``, ``violation``, ``active`` scalars).
      When no input is feasible, ``u`` is the least violating candidate and ``feasible`` is False.
    """
    _check_static(top_k, norm_bound, projection_steps)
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
    b = jnp.maximum(b, 0.0)

    if norm_bound == "conservative":
        c = c + b * (_SQRT2 * v)
        b = jnp.zeros_like(b)
    # Masked rows become the inert row 0 . u - 0 ||u|| >= -1 (their values never enter arithmetic).
    G_live = jnp.where(mask[:, None], G, 0.0)
    c_live = jnp.where(mask, c, -1.0)
    b_live = jnp.where(mask, b, 0.0)

    rows = _normalise(G_live[:, 0], G_live[:, 1], c_live, b_live)
    if top_k is not None and top_k < K:
        reach = (jnp.abs(rows.gx) + jnp.abs(rows.gy)) * v + rows.b * (_SQRT2 * v)
        _, keep = jax.lax.top_k(reach + rows.c, top_k)  # smallest slack lower bound -reach - c
        rows = jax.tree.map(lambda x: x[keep], rows)
    box = _normalise(*(jnp.asarray(g, dtype) for g in _BOX_G.T), -jnp.broadcast_to(v, (4,)),
                     jnp.zeros((4,), dtype))
    with_box = jax.tree.map(lambda x, y: jnp.concatenate([x, y]), rows, box)

    # The box projection minimises over the box: if it is feasible it is the optimum (u_nom
    # itself when feasible), returned bit-exactly.
    u_box = jnp.clip(u_nom, -v, v)
    box_ok = jnp.all(constraint_slack(u_box, G_live, c_live, b_live) >= 0)
    u = jnp.where(box_ok, u_box, _solve(rows, with_box, u_nom, v, rtol, projection_steps))

    # Truthful flags: every unmasked row (pruned or not) against the returned u.
    slack = constraint_slack(u, G_live, c_live, b_live)
    norm_u = safe_norm(u)
    g_norm = norm2(G_live[:, 0], G_live[:, 1])
    tol = rtol * (1.0 + jnp.abs(c_live) + (g_norm + jnp.abs(b_live)) * norm_u)
    feasible = jnp.all(slack >= -tol)
    violation = jnp.where(feasible, 0.0, jnp.max(jnp.maximum(-slack, 0.0), initial=0.0))
    step_tol = max(1e-9, 100.0 * float(jnp.finfo(dtype).eps))
    active = safe_norm(u - u_nom) > step_tol * (1.0 + safe_norm(u_nom))
    return FilterResult(u, feasible, violation.astype(dtype), active)
