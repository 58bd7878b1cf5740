"""The MR-CBF safety filter: a 2-D second-order-cone QP solved exactly by KKT enumeration on
a working set of rows.

Problem (docs/design.md, 'Filter'; docs/filter.md)::

    minimise ||u - u_nom||^2  over u in R^2
    s.t.     G_k . u - b_k ||u|| >= c_k     for every unmasked row k   (b_k >= 0)
             lo_i <= u_i <= hi_i            for i = 0, 1               (the input box)

The box is per axis and may be asymmetric (a unicycle's forward speed in ``[v_min, v_max]``,
``v_min`` 0 or negative, with a symmetric turn input; a double integrator's acceleration
box), so ``u = 0`` may lie on a face or even outside the box. Its faces are the rows
``-u_0 >= -hi_0``, ``u_0 >= lo_0``, ``-u_1 >= -hi_1``, ``u_1 >= lo_1`` (``G = -e_0, e_0,
-e_1, e_1``, ``b = 0``; ``c = 0`` for a face through the origin). A scalar half-width ``v`` is
the box ``[-v, v]^2``.

Every row is convex (``-b ||u||`` is concave for ``b >= 0``), so the problem is convex and its
optimum is the unique KKT point. In 2-D at most two pieces are active there (among rows, box
faces and the apex ``u = 0`` of the cones), so the optimum is one of these closed-form
candidates (the active set of each in brackets):

1. ``clip(u_nom)`` (per axis, into ``[lo_i, hi_i]``) [box faces only; the optimum of the box
   alone, hence of the whole problem whenever it satisfies every row];
2. ``u = 0`` [the apex of the cones, where ``||u||`` is not differentiable, alone or with a
   face through it; where the box excludes 0 its clipped copy is merely an extra candidate];
3. the projection of ``u_nom`` on each cone row alone, ``u(mu) = shrink(u_nom + mu G, mu b)``
   with the multiplier ``mu`` the root of a monotone scalar equation (Newton; exact after one
   step for a half-plane) [one row];
4. the boundary intersections of every pair of rows, cone/cone and cone/box face: with
   ``u = rho e``, ``||e|| = 1``, both rows active means ``rho (G_i . e - b_i) = c_i`` and
   ``rho (G_j . e - b_j) = c_j``; eliminating ``rho`` gives the line
   ``(c_i G_j - c_j G_i) . e = c_i b_j - c_j b_i`` met by the unit circle at two directions
   ``e``, each with one ``rho`` [two rows; a face through the origin, ``c_j = 0``, gives the
   two directions along the face, and where also ``c_i = 0`` both boundaries meet only at the
   apex, candidate 2 (or, degenerately, along a common ray: then candidate 1 or 2)].

Pairs of box faces are not needed: if only faces are active the optimum is candidate 1. Each
candidate is clipped into the box and checked by direct evaluation of its slacks; the cheapest
one that satisfies every row up to a rounding-level tolerance wins (extra candidates are
therefore harmless).

**Half-plane rows** (``b`` None, or ``norm_bound="conservative"``; static) need fewer
candidates: where ``clip(u_nom)`` is infeasible, some row is active at the optimum, and on
that row's boundary line the optimum is the point nearest ``u_nom`` that the other rows and
the box allow, a clipped interval of the line's parameter. So ``clip(u_nom)`` and one such
point per row are all the candidates (:func:`_line_points`).

**Working set (exact pruning).** Enumerating all K rows costs O(K^2) candidates times O(K)
slack evaluations. The problem restricted to a subset W of the rows is a relaxation of the full
one, so its optimum is the full optimum exactly when it satisfies every row. The filter
therefore solves on ``working_set`` rows (first: the rows most violated at ``clip(u_nom)``),
checks all K rows at the result (O(K)), and, while some row is violated, swaps the most
violated rows in for rows that are inactive at the current solution (the two tightest rows of
W stay: at most two are active at a 2-D optimum). The dropped rows were inactive, so the new
relaxation's optimum costs strictly more than the old one: no working set repeats, and the loop
ends at the full optimum (a :func:`calm_jax.core.lanes.while_live` loop: under ``vmap`` each round,
the first included, runs only on the instances that still need it). If the relaxation itself
is infeasible, so is the full problem.

**Infeasible problems** return the exact minimiser of the worst raw violation
``max_k (c_k - G_k . u + b_k ||u||)`` over the box (docs/design.md, 'Filter'), again on a
working set with the same relaxation argument. Its epigraph is convex in ``(u, t)``, so the
minimiser has at most three active pieces among rows, box faces and the apex, and the
candidates are closed forms too: the box corners ``(lo_0 or hi_0, lo_1 or hi_1)``, ``u = 0``,
one row's minimum along each box face, two rows equal on a face, two rows equal where their
gradients balance (a quadratic in the weight), and three rows equal. On half-plane rows the
epigraph is a linear program, and its candidates are the crossings of two lines among the box
faces and the rows' equal-violation lines (:func:`_minmax_line_candidates`).

Derivatives (``jax.grad`` through the result) are those of the winning closed form (for a
projection, the implicit-function derivative of its multiplier); the working-set rounds run on
stop-gradient copies. At an infeasible problem the returned input has no derivative (it is
finite).
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax.core import tree
from calm_jax.core.lanes import while_live
from calm_jax.core.math import INT_OF_WIDTH, norm2, ordered_bits, safe_norm, safe_sqrt

PROJECTION_STEPS = 16
"""Newton steps for the multiplier of each single-row projection of ``u_nom``."""
WORKING_SET = 4
"""Rows per working set (the rollout's ``sim.working_set``)."""
MAX_ROUNDS = 16
"""Working-set rounds per phase (QP, then min-max violation) before the loop gives up; never
reached on the test and study instances (a result that did is flagged ``converged = False``)."""
QP_KEEP = 2
"""Rows of a QP working set that stay in the next one (its tightest at the round's solution): at
most two pieces are active at a 2-D optimum."""
MINMAX_ROWS = 4
"""Fewest rows in a min-max working set (else the QP's ``k``): at most three pieces are active
at the min-max point, and a fourth row makes room for an incoming one (fewer rows would need
more rounds; docs/design.md, "Performance choices")."""
MINMAX_LINE_ROWS = 6
"""The same for half-plane rows, whose min-max candidates are cheap (``4 + 4 C(k, 2) + C(k,
3)`` line crossings, :func:`_minmax_line_candidates`): larger working sets conclude in fewer
rounds on degenerate rows (docs/design.md, "Performance choices")."""
MINMAX_ONE_ROUND_ROWS = 2
"""Most rows at which a half-plane min-max phase whose working set holds every row runs one
round with no loop, paid by every instance, instead of the compacted loop paid by the
infeasible ones (docs/design.md, "Performance choices")."""
NORM_BOUNDS = ("exact", "conservative")

_SQRT2 = math.sqrt(2.0)
# Unit box face rows G . u >= c for the faces u_0 <= hi_0, u_0 >= lo_0, u_1 <= hi_1, u_1 >= lo_1
# (c = -hi_0, lo_0, -hi_1, lo_1: see _Box.face_c).
_BOX_G = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])


class FilterResult(NamedTuple):
    """Output of :func:`safety_filter`.

    u: ``(2,)`` filtered input, always inside the box.
    feasible: ``()`` bool, True iff ``u`` satisfies every unmasked row with its own ``||u||``
        (up to a relative tolerance of 1e-10 in float64, 1e-6 in float32).
    violation: ``()`` max over unmasked rows of ``max(0, c_k - G_k u + b_k ||u||)``; 0 if feasible.
    active: ``()`` bool, True iff the filter intervened (``u`` differs from ``u_nom``).
    converged: ``()`` bool, True iff the working-set loop certified its result (the optimum, or
        the minimiser of the worst violation) within ``max_rounds``.
    rounds: ``()`` int32, working-set rounds run (0 when ``clip(u_nom)`` is feasible).
    """

    u: jax.Array
    feasible: jax.Array
    violation: jax.Array
    active: jax.Array
    converged: jax.Array
    rounds: jax.Array


class _Box(NamedTuple):
    """The input box ``lo_i <= u_i <= hi_i`` (``hi >= lo``): ``lo``, ``hi`` ``(2,)``. For a
    scalar half-width ``v`` it is ``lo = -v``, ``hi = v``, and every quantity below has the
    symmetric box's value bit for bit; ``half`` then keeps ``v`` itself, from which the
    differentiated quantities (:meth:`clip`, :meth:`face_c`, :meth:`max_norm`) are formed as
    they always were, so that derivatives with respect to ``v`` are summed in the same order
    too. (``half`` is None for a ``(2, 2)`` box.)"""

    lo: jax.Array
    hi: jax.Array
    half: jax.Array | None = None

    def clip(self, u):
        """``u`` ``(2,)`` clipped into the box, per axis."""
        if self.half is not None:
            return jnp.clip(u, -self.half, self.half)
        return jnp.clip(u, self.lo, self.hi)

    def reach(self):
        """Largest ``|u_i|`` in the box per axis, ``max(|lo_i|, |hi_i|)`` -> ``(2,)`` (``v``
        for the symmetric box)."""
        return jnp.maximum(jnp.abs(self.lo), jnp.abs(self.hi))

    def face_c(self):
        """Right-hand sides of the face rows ``_BOX_G . u >= c``: ``(-hi_0, lo_0, -hi_1, lo_1)``
        -> ``(4,)``."""
        if self.half is not None:
            return -jnp.broadcast_to(self.half, (4,))
        return jnp.stack([-self.hi[0], self.lo[0], -self.hi[1], self.lo[1]])

    def max_norm(self):
        """Largest ``||u||`` over the box, the norm of :meth:`reach` (``sqrt(2) v`` for equal
        reaches, as a product, so the symmetric box gets exactly its old bound)."""
        if self.half is not None:
            return _SQRT2 * self.half
        r = self.reach()
        return jnp.where(r[0] == r[1], _SQRT2 * r[0], norm2(r[0], r[1]))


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
    sign = jnp.asarray(sign, jnp.result_type(ci, cj))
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
    # G . w / |w|; at w = 0 its right limit |G| (w = delta G just beyond), so that the slope
    # below is right there too (else Newton stalls at u_nom = 0 on a half-plane)
    along = jnp.where(nz, _safe_div(row.gx * wx + row.gy * wy, norm_w, nz), row.g_norm)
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


def _flat_index(shape, dtype, offset):
    """``offset`` + the C-order flat index of every element of an array of ``shape``."""
    index = jnp.asarray(offset, dtype)
    for axis, stride in enumerate(np.cumprod((1,) + shape[:0:-1])[::-1]):
        index = index + int(stride) * jax.lax.broadcasted_iota(dtype, shape, axis)
    return index


def _evaluate(cx, cy, rows, u_nom, box, rtol, offset, n_bits, minmax):
    """Clip candidates ``(...)`` into the box, check them against ``rows``, rank them;
    -> the smallest ``packed`` rank (an integer scalar).

    Rank: the cost ``||u - u_nom||^2`` if feasible, else ``worst + violation`` with ``worst``
    above every cost in the box, so the smallest picks the cheapest feasible candidate, or the
    least violating one when none is; with ``minmax`` the raw worst violation itself (0 where
    feasible). The rank's bits (non-negative floats order like their bit patterns) keep the
    candidate's index ``offset + flat index`` in their low ``n_bits``: ONE integer min finds
    the winner (ranks closer than a relative 2^(n_bits - mantissa bits) tie, lowest index
    first). This, and the unrolled rows loop, keep the whole evaluation one vectorised
    reduction: an argmin, a second consumer of the candidates or a reduction over a short row
    axis each cost several times more on CPU."""
    cx, cy = jnp.clip(cx, box.lo[0], box.hi[0]), jnp.clip(cy, box.lo[1], box.hi[1])
    n = norm2(cx, cy)
    feasible = jnp.ones(cx.shape, bool)
    violation = jnp.full(cx.shape, -jnp.inf if minmax else 0.0, cx.dtype)
    for k in range(rows.c.shape[0]):
        slack = cx * rows.gx[k] + cy * rows.gy[k] - n * rows.b[k] - rows.c[k]
        tol = 0.5 * rtol * (1.0 / rows.scale[k] + jnp.abs(rows.c[k])
                            + (rows.g_norm[k] + rows.b[k]) * n)
        feasible = feasible & (slack >= -tol)
        violation = jnp.maximum(violation, -slack * rows.scale[k])
    if minmax:
        rank = violation
    else:
        # (|u - u_nom| <= |u_nom| + reach per axis; reach_0 + reach_1 = 2 v when symmetric)
        reach = box.reach()
        worst = 1.0 + (jnp.abs(u_nom[0]) + jnp.abs(u_nom[1]) + (reach[0] + reach[1])) ** 2
        cost = (cx - u_nom[0]) ** 2 + (cy - u_nom[1]) ** 2
        rank = jnp.where(feasible, cost, worst + violation)
    bits = ordered_bits(rank)
    # (no ravel: a reshape of the candidates splits the fusion and costs several times more)
    return jnp.min(((bits >> n_bits) << n_bits) | _flat_index(cx.shape, bits.dtype, offset))


def _select(groups, rows, u_nom, box, rtol, minmax):
    """The winning candidate of ``groups`` (a list of ``(cx, cy)`` arrays) against ``rows``;
    -> ``(group, index)`` int32 scalars (index: C-order flat index within its group)."""
    offsets = np.cumsum([0] + [g[0].size for g in groups])
    n_bits = int(offsets[-1] - 1).bit_length()
    packed = jnp.min(jnp.stack([_evaluate(cx, cy, rows, u_nom, box, rtol, int(o), n_bits, minmax)
                                for (cx, cy), o in zip(groups, offsets, strict=False)]))
    flat = (packed & ((1 << n_bits) - 1)).astype(jnp.int32)
    group = jnp.sum(flat >= offsets[1:-1]).astype(jnp.int32)
    return group, flat - jnp.asarray(offsets[:-1], jnp.int32)[group]


def _pick(x, i):
    """``x[i]`` for a small static-size ``x`` and a traced index (a one-hot sum, which keeps
    the derivative with respect to ``x``)."""
    return jnp.sum(jnp.where(jnp.arange(x.shape[0]) == i, x, 0))


def _top(key, k):
    """Indices of the ``k`` largest entries of ``key`` ``(K,)``, largest first, ties to the
    lower index (as ``lax.top_k``; NaN counts as -inf); -> ``(k,)`` int32.

    Each entry is packed into one integer, its order-preserving float bits above its reversed
    index, and ``k`` successive maxima (each below the last) read the winners off: O(k K) work
    in ``k`` reductions. (``lax.top_k`` is a full sort on CPU; pairwise ranks cost O(K^2).)
    With x64 on, a float32 key keeps all its bits (an int64 pack). Otherwise (float64 keys;
    float32 keys without x64, as in the rollout) the key's lowest ``bit_length(K - 1)`` bits
    give way to the index, so keys that close tie (to the lower index). Either way the result
    stays exact: a working set is only a first guess, and every row is checked."""
    n = key.shape[0]
    key = jnp.where(jnp.isnan(key), -jnp.inf, key)
    n_bits = max(int(n - 1).bit_length(), 1)
    bits = ordered_bits(key)
    int_t = bits.dtype
    reverse = (n - 1 - jnp.arange(n)).astype(int_t)
    wide = jnp.dtype(INT_OF_WIDTH[8]) if jax.config.jax_enable_x64 else int_t
    if wide != int_t:
        packed = (bits.astype(wide) << n_bits) | reverse.astype(wide)
    else:
        packed = ((bits >> n_bits) << n_bits) | reverse
    floor = jnp.iinfo(packed.dtype).min
    picks, last = [], None
    for _ in range(k):
        last = jnp.max(packed if last is None else jnp.where(packed < last, packed, floor))
        picks.append(last)
    mask = (1 << n_bits) - 1
    return (n - 1 - (jnp.stack(picks) & mask)).astype(jnp.int32)


def _take_rows(rows, W):
    """Rows ``W`` (``(k,)`` int) of ``rows`` (fields ``(K,)``): one gather of the fields
    stacked ``(K, 6)``."""
    picked = jnp.stack(rows, -1)[W]
    return _Rows(*(picked[:, f] for f in range(len(rows))))


def _with_box(rows, faces):
    return _Rows(*(jnp.concatenate([x, y]) for x, y in zip(rows, faces, strict=True)))


# ---------------------------------------------------------------------------------------------
# The QP on a working set.


def _qp_candidates(rows, with_box, ux, uy, projection_steps):
    """Candidates 1-4 on ``rows`` (k) -> (groups, multipliers ``(k,)``)."""
    mu = _multipliers(rows, ux, uy, projection_steps)
    px, py = _shrink_path(mu, rows, ux, uy)[0]
    vx, vy, valid = _vertices(with_box, rows.c.shape[0])
    return [(jnp.stack([ux, 0.0 * ux]), jnp.stack([uy, 0.0 * uy])),  # clip(u_nom), u = 0
            (px, py),
            (jnp.where(valid, vx, 0.0), jnp.where(valid, vy, 0.0))], mu  # invalid: u = 0


def _qp_point(group, index, rows, with_box, u_nom, box, mu_k):
    """The closed form of QP candidate ``(group, index)`` on ``rows`` (k), clipped into the
    box; ``mu_k`` is the multiplier of the projection row ``min(index, k - 1)``."""
    n_cone = rows.c.shape[0]
    u_box = box.clip(u_nom)
    row = _Rows(*(_pick(x, jnp.minimum(index, n_cone - 1)) for x in rows))
    u_proj = jnp.stack(_projection(mu_k, row, u_nom[0], u_nom[1]))
    width = n_cone + 4
    root, i, j = index // (n_cone * width), (index // width) % n_cone, index % width
    fields = (with_box.gx, with_box.gy, with_box.c, with_box.b)
    vx, vy, valid = _vertex(tuple(_pick(x, i) for x in fields), tuple(_pick(x, j) for x in fields),
                            jnp.where(root == 0, 1.0, -1.0))
    u_vertex = jnp.where(valid, jnp.stack([vx, vy]), 0.0)
    u = jnp.where(group == 0, jnp.where(index == 0, u_box, 0.0),
                  jnp.where(group == 1, u_proj, u_vertex))
    return box.clip(u)


# ---------------------------------------------------------------------------------------------
# The QP on a working set of half-plane rows (b = 0), along the rows' boundary lines.

LINE_DEAD_ZONE = 8.0
"""Rows whose direction along a line is below this many ulps of ``|G_i| |G_j|`` bound no
parameter on it (parallel rows: their slack is constant along the line, and is checked at the
line's point). Identical rows give exactly 0 in exact arithmetic, but XLA may contract the
products into fused multiply-adds differently in different copies of the expression, so the
rounded value can take either sign."""


def _line_points(rows, with_box, ux, uy):
    """For each half-plane row ``i`` of ``rows`` (k, ``b = 0``), the point nearest
    ``u_nom = (ux, uy)`` on its boundary line ``G_i . u = c_i`` subject to every other row and
    the box faces of ``with_box`` (k + 4 rows: ``rows`` then the faces).

    On the line ``u(t) = p_i + t d_i`` (``p_i`` the foot of the perpendicular from ``u_nom``,
    ``d_i = (-G_i,y, G_i,x)``) each row ``j`` is ``q_j t >= -r_j`` with ``q_j = G_j . d_i``,
    ``r_j = G_j . p_i - c_j``: a lower bound on ``t`` where ``q_j > 0``, an upper one where
    ``q_j < 0``. The point is ``t = clip(0, t_lo, t_hi)``; it satisfies every row when the
    interval is not empty (the caller checks it by evaluation, which also decides rows parallel
    to the line and empty intervals). The QP on these rows has its optimum at ``clip(u_nom)``
    when that is feasible, and otherwise on the line of a row active there, where it is that
    line's point: so the cheapest feasible candidate is the optimum, exactly.

    -> ``(px, py, stop)``, each ``(k,)``: the points, and the row of ``with_box`` whose bound
    stops each (-1 where ``t = 0``, the foot itself), which names its closed form
    (:func:`_line_point`)."""
    k, width = rows.c.shape[0], with_box.c.shape[0]
    gx, gy = rows.gx[:, None], rows.gy[:, None]  # (k, 1): line i
    g2 = gx * gx + gy * gy
    lam = _safe_div(rows.c[:, None] - gx * ux - gy * uy, g2, g2 > 0)
    px, py = ux + lam * gx, uy + lam * gy
    hx, hy, hc = with_box.gx[None, :], with_box.gy[None, :], with_box.c[None, :]  # (1, k + 4)
    q = hx * -gy + hy * gx  # (k, k + 4)
    r = hx * px + hy * py - hc
    eps = float(jnp.finfo(q.dtype).eps)
    zone = LINE_DEAD_ZONE * eps * rows.g_norm[:, None] * with_box.g_norm[None, :]
    other = np.arange(k)[:, None] != np.arange(width)[None, :]  # (a line's own row: no bound)
    t = _safe_div(-r, q, jnp.abs(q) > zone)
    lower, upper = other & (q > zone), other & (q < -zone)
    t_lo = jnp.max(jnp.where(lower, t, -jnp.inf), 1)
    t_hi = jnp.min(jnp.where(upper, t, jnp.inf), 1)
    j = np.arange(width)[None, :]
    j_lo = jnp.min(jnp.where(lower & (t == t_lo[:, None]), j, width), 1)
    j_hi = jnp.min(jnp.where(upper & (t == t_hi[:, None]), j, width), 1)
    floor = jnp.maximum(t_lo, 0.0)
    stop = jnp.where(t_hi < floor, j_hi, jnp.where(t_lo > 0.0, j_lo, -1)).astype(jnp.int32)
    t = jnp.minimum(floor, t_hi)
    t = jnp.where(jnp.isfinite(t), t, 0.0)  # (a bound that overflowed: the point is checked)
    return px[:, 0] - t * rows.gy, py[:, 0] + t * rows.gx, stop


def _line_point(group, index, rows, with_box, u_nom, box):
    """The closed form of line candidate ``(group, index)`` on half-plane ``rows`` (k),
    clipped into the box: group 0 is ``clip(u_nom)``; group 1, ``index = i (k + 5) + stop + 1``
    (:func:`_line_points`' ``stop``), the foot of the perpendicular from ``u_nom`` on row
    ``i``'s line (``stop = -1``) or that line's crossing with row ``stop`` of ``with_box``."""
    k = rows.c.shape[0]
    i, j = index // (k + 5), index % (k + 5) - 1
    gxi, gyi, ci = (_pick(x, i) for x in (rows.gx, rows.gy, rows.c))
    gxj, gyj, cj = (_pick(x, jnp.maximum(j, 0)) for x in (with_box.gx, with_box.gy, with_box.c))
    g2 = gxi * gxi + gyi * gyi
    lam = _safe_div(ci - gxi * u_nom[0] - gyi * u_nom[1], g2, g2 > 0)
    foot = jnp.stack([u_nom[0] + lam * gxi, u_nom[1] + lam * gyi])
    det = gxi * gyj - gyi * gxj
    cross = jnp.stack([_safe_div(ci * gyj - cj * gyi, det, det != 0),
                       _safe_div(gxi * cj - gxj * ci, det, det != 0)])
    return box.clip(jnp.where(group == 0, u_nom, jnp.where(j < 0, foot, cross)))


# ---------------------------------------------------------------------------------------------
# The minimiser of the worst violation on a working set (infeasible problems).


def _quadratic_roots(qa, qb, qc):
    """Both real roots of ``qa x^2 + qb x + qc = 0`` (the stable form; one root when
    ``qa = 0``) -> ``(roots (2, ...), valid (2, ...))``."""
    disc = qb * qb - 4.0 * qa * qc
    q = -0.5 * (qb + jnp.where(qb >= 0, 1.0, -1.0) * safe_sqrt(disc))
    real = disc >= 0
    return (jnp.stack([_safe_div(q, qa, qa != 0), _safe_div(qc, q, q != 0)]),
            jnp.stack([real & (qa != 0), real & (q != 0)]))


def _combinations(fields, r):
    """Every ``r``-combination ``i < j < ...`` of the rows of ``fields`` (a tuple of ``(k,)``
    arrays), built from static slices (no gather) -> ``r`` tuples of ``(C(k, r),)`` arrays."""
    k = fields[0].shape[0]
    parts = [[] for _ in range(r)]
    for prefix in itertools.combinations(range(k), r - 1):
        n = k - prefix[-1] - 1
        if n <= 0:
            continue
        for pos, i in enumerate(prefix):
            parts[pos].append(tuple(jnp.broadcast_to(x[i], (n,)) for x in fields))
        parts[r - 1].append(tuple(x[prefix[-1] + 1:] for x in fields))
    return [tuple(jnp.concatenate(col) for col in zip(*p, strict=True)) for p in parts]


def _minmax_candidates(m, box):
    """Candidates for ``min_u max_k f_k(u)`` over the box, ``f_k = c_k - G_k . u + b_k ||u||``,
    on rows ``m = (gx, gy, c, b)`` (each ``(k,)``, one common scale); -> list of ``(cx, cy)``.

    In the epigraph ``(u, t)`` at most three pieces are active (rows, box faces or the apex),
    so the minimiser is one of: a corner ``(lo_0 or hi_0, lo_1 or hi_1)`` or ``u = 0``; one
    row's minimum along each face ``u_i = a`` (``a`` one of ``lo_i``, ``hi_i``; where
    ``b > |G_other|``, ``u_other = |a| G_other / sqrt(b^2 - G_other^2)``, the stationary point
    of ``-G_other u_other + b sqrt(a^2 + u_other^2)``); two rows equal on a face (the difference
    row's boundary met by the face row, :func:`_vertex`); two rows equal where
    ``w (lam) = lam G_i + (1 - lam) G_j`` has norm ``lam b_i + (1 - lam) b_j`` (their gradients
    balance: ``u`` along ``w``); three rows equal (two difference rows' boundaries)."""
    gx, gy, c, b = m
    k = c.shape[0]
    (lo_x, lo_y), (hi_x, hi_y) = box.lo, box.hi
    zero = jnp.zeros_like(hi_x)
    corners = (jnp.stack([hi_x, hi_x, lo_x, lo_x, zero]), jnp.stack([hi_y, lo_y, hi_y, lo_y, zero]))

    def along_face(g_other):
        d = b * b - g_other * g_other
        root = safe_sqrt(jnp.where(d > 0, d, 1.0))
        return lambda a: jnp.where(d > 0, jnp.abs(a) * g_other / root, 0.0)

    y_on_x, x_on_y = along_face(gy), along_face(gx)  # face value -> (k,)

    def full(a):
        return jnp.broadcast_to(a, (k,))

    one_row = (jnp.stack([full(hi_x), full(lo_x), x_on_y(hi_y), x_on_y(lo_y)]),
               jnp.stack([y_on_x(hi_x), y_on_x(lo_x), full(hi_y), full(lo_y)]))

    def minus(p, q):
        return tuple(x - y for x, y in zip(p, q, strict=True))

    cands = [corners, one_row]
    if k >= 2:
        ri, rj = _combinations(m, 2)
        d = minus(ri, rj)  # row i minus row j: its boundary is where f_i = f_j, (P,)
        dtype = zero.dtype
        faces = (jnp.asarray(_BOX_G[:, 0], dtype), jnp.asarray(_BOX_G[:, 1], dtype),
                 box.face_c(), jnp.zeros((4,), dtype))
        fx, fy, ok = _vertex(tuple(x[None, :, None] for x in d),
                             tuple(x[None, None, :] for x in faces), _SIGNS[:, None, None])
        cands.append((jnp.where(ok, fx, 0.0), jnp.where(ok, fy, 0.0)))

        dgx, dgy, dc, db = (x[None] for x in d)  # (1, P): the roots' axis comes first
        gxj, gyj, _, bj = (x[None] for x in rj)
        lam, ok = _quadratic_roots(dgx * dgx + dgy * dgy - db * db,
                                   2.0 * (gxj * dgx + gyj * dgy - bj * db),
                                   gxj * gxj + gyj * gyj - bj * bj)
        lam, ok = lam[:, 0], ok[:, 0]  # (2, P)
        wx, wy, beta = gxj + lam * dgx, gyj + lam * dgy, bj + lam * db
        nw = norm2(wx, wy)
        ex, ey = _safe_div(wx, nw, nw > 0), _safe_div(wy, nw, nw > 0)
        q = dgx * ex + dgy * ey - db
        rho = _safe_div(dc, q, q != 0)
        ok = ok & (lam >= 0) & (lam <= 1) & (beta > 0) & (nw > 0) & (q != 0) & (rho >= 0)
        cands.append((jnp.where(ok, rho * ex, 0.0), jnp.where(ok, rho * ey, 0.0)))
    if k >= 3:
        ti, tj, tl = _combinations(m, 3)
        tx, ty, ok = _vertex(tuple(x[None] for x in minus(ti, tj)),
                             tuple(x[None] for x in minus(ti, tl)), _SIGNS[:, None])
        cands.append((jnp.where(ok, tx, 0.0), jnp.where(ok, ty, 0.0)))
    return cands


def _minmax_line_candidates(m, box):
    """Candidates for ``min_u max_k f_k(u)`` over the box on half-plane rows ``m = (gx, gy, c,
    b)`` (``b = 0``, each ``(k,)``, one common scale: every ``f_k = c_k - G_k . u`` is linear);
    -> ``[(cx, cy)]``.

    The epigraph is then a linear program in ``(u, t)``, minimised at a vertex: three active
    pieces among the graphs ``t = f_k`` and the box faces. Each vertex is the crossing of two
    lines in ``u``: two faces (a corner), a face with an equality line ``f_i = f_j``, i.e.
    ``(G_i - G_j) . u = c_i - c_j``, or two equality lines sharing a row (three rows equal);
    one 2x2 formula gives them all (``4 + 4 C(k, 2) + C(k, 3)`` crossings, 32 at ``k = 4``,
    where :func:`_minmax_candidates` has 89)."""
    gx, gy, c, _ = m
    k = c.shape[0]
    pairs = list(itertools.combinations(range(k), 2))
    i, j = (np.array([p[n] for p in pairs], np.int32).reshape(-1) for n in (0, 1))
    (lo_x, lo_y), (hi_x, hi_y) = box.lo, box.hi
    dtype = c.dtype
    # lines a . u = d: the faces u_0 = hi_0, lo_0 and u_1 = hi_1, lo_1, then each f_i = f_j
    ax = jnp.concatenate([jnp.asarray([1.0, 1.0, 0.0, 0.0], dtype), gx[i] - gx[j]])
    ay = jnp.concatenate([jnp.asarray([0.0, 0.0, 1.0, 1.0], dtype), gy[i] - gy[j]])
    d = jnp.concatenate([jnp.stack([hi_x, lo_x, hi_y, lo_y]), c[i] - c[j]])
    line = {p: 4 + n for n, p in enumerate(pairs)}
    crossings = ([(0, 2), (0, 3), (1, 2), (1, 3)]
                 + [(f, 4 + n) for f in range(4) for n in range(len(pairs))]
                 + [(line[(p, q)], line[(p, r)])
                    for p, q, r in itertools.combinations(range(k), 3)])
    a, b = (np.array([x[n] for x in crossings], np.int32) for n in (0, 1))
    det = ax[a] * ay[b] - ay[a] * ax[b]
    ok = det != 0
    return [(_safe_div(d[a] * ay[b] - ay[a] * d[b], det, ok),
             _safe_div(ax[a] * d[b] - d[a] * ax[b], det, ok))]


def _take_candidate(cx, cy, index):
    """``(cx[index], cy[index])`` of flat candidate arrays by one-hot sums -> ``(2,)``."""
    hot = jnp.arange(cx.shape[0]) == index
    return jnp.stack([jnp.sum(jnp.where(hot, cx, 0.0)), jnp.sum(jnp.where(hot, cy, 0.0))])


# ---------------------------------------------------------------------------------------------
# Working-set rounds.


class _Round(NamedTuple):
    """State of one working-set phase after a round (all stop-gradient)."""

    W: jax.Array  # (k,) int32 rows in the working set
    group: jax.Array  # () the round's winner (QP phase: for the live recomputation)
    index: jax.Array
    mu: jax.Array  # () QP: the multiplier of the winner's projection row (min-max: unused)
    u: jax.Array  # (2,) QP: the round's solution; min-max: the least violating one so far
    worst: jax.Array  # () min-max: the worst raw violation of every row at u
    key: jax.Array  # (K,) the next working set's ranking of the rows (_swap_key)
    done: jax.Array  # () the phase has concluded (certified, or the relaxation is infeasible)
    certified: jax.Array  # () its result is exact for ALL rows
    rounds: jax.Array  # () int32
    anchor: jax.Array  # () int32 min-max: the row that stands in for constant rows (QP: 0)


def _norm_slack(rows, u, rtol):
    """Normalised slack of every row at ``u`` and its tolerance (the final flag's, in
    normalised units) -> ``(slack (K,), tol (K,))``."""
    n = norm2(u[0], u[1])
    slack = rows.gx * u[0] + rows.gy * u[1] - rows.b * n - rows.c
    return slack, rtol * (1.0 / rows.scale + jnp.abs(rows.c) + (rows.g_norm + rows.b) * n)


def _one_hot(W, K):
    """``(k, K)`` bool: slot ``i`` of the working set ``W`` ``(k,)`` holds row ``j``; its
    ``any`` over the slots says which rows are in ``W``."""
    return W[:, None] == jnp.arange(K)[None, :]


def _swap_key(hot, badness, violated, n_keep):
    """The ranking whose ``k`` largest rows (:func:`_top`) are the next working set after one
    on ``hot`` (:func:`_one_hot` of it): the ``n_keep`` rows of the working set with the
    largest ``badness`` ``(K,)`` stay, the ``violated`` rows come in, most violated first,
    other rows of the working set fill what is left; -> ``(K,)``, in ``badness``'s dtype (it
    is carried between rounds)."""
    k = hot.shape[0]
    bad_w = jnp.sum(jnp.where(hot, badness[None, :], 0.0), 1)
    slot = np.arange(k)
    ahead = (bad_w[None, :] > bad_w[:, None]) | ((bad_w[None, :] == bad_w[:, None])
                                                  & (slot[None, :] < slot[:, None]))
    slot_key = jnp.where(jnp.sum(ahead, 1) < n_keep, 4.0, 1.0)
    pos = jnp.maximum(badness, 0.0)
    key = jnp.where(violated, 2.0 + pos / (1.0 + pos), 0.0)
    return jnp.maximum(key, jnp.max(jnp.where(hot, slot_key[:, None], 0.0), 0)).astype(
        badness.dtype)


def _rounds(solve, first, args, init, max_rounds, k, loop=True):
    """``solve(args, state, W)`` on the working set of the ``k`` rows that rank highest by
    ``first(args, init)`` ``(K,)``, then by each round's ``key``, while not done. (One
    :func:`_top` per round serves both rankings.) Under ``vmap`` each round (the first working
    set's choice included) runs on the instances still in the loop only
    (:func:`calm_jax.core.lanes.while_live`), and not at all when every instance starts done.
    ``loop=False`` (static; only where the working set holds every row, ``k = K``, so the first
    round solves the whole problem and concludes) runs that round once with no loop, on every
    instance, its result kept where the instance was not done: for rounds cheap enough that
    every instance can pay one (half-planes), this saves the loop's compaction."""
    def round_(a, s):
        return solve(a, s, _top(jnp.where(s.rounds == 0, first(a, s), s.key), k))

    def live(s):
        return ~s.done & (s.rounds < max_rounds)

    if not loop:
        assert k == init.key.shape[0], "one round is exact only on every row"
        return tree.where(live(init), round_(args, init), init)
    return while_live(live, round_, args, init)


def _qp_phase(rows, faces, u_nom, box, k, box_ok, rtol, projection_steps, max_rounds,
              half_planes):
    """The QP on stop-gradient ``rows`` (K), box ``box`` (:class:`_Box`) and its normalised
    face rows ``faces`` (4) on working sets of ``k`` rows, the first the rows most violated at
    ``clip(u_nom)`` -> :class:`_Round`
    (``certified``: the optimum of all rows; done and not certified: the relaxation on ``W``
    is infeasible, hence so is the full problem). ``box_ok``: ``clip(u_nom)`` is feasible,
    nothing to do. ``half_planes`` (static): every row has ``b = 0``; a round then solves its
    relaxation along the rows' boundary lines (:func:`_line_points`: ``k + 1`` candidates),
    else by the closed forms 1-4 (:func:`_qp_candidates`)."""
    zero = jnp.zeros((), jnp.int32)

    @jax.named_scope("qp_round")
    def solve(a, s, W):
        rows, faces, u_nom, box = a
        rw = _take_rows(rows, W)
        wb = _with_box(rw, faces)
        if half_planes:
            px, py, stop = _line_points(rw, wb, u_nom[0], u_nom[1])
            group, line = _select([(u_nom[0][None], u_nom[1][None]), (px, py)], rw, u_nom,
                                  box, rtol, minmax=False)
            u = box.clip(jnp.where(group == 0, u_nom,
                                   jnp.stack([_pick(px, line), _pick(py, line)])))
            index = jnp.where(group == 0, 0,
                              line * (k + 5) + _pick(stop, line) + 1).astype(jnp.int32)
            mu_k = jnp.zeros((), u.dtype)
        else:
            groups, mu = _qp_candidates(rw, wb, u_nom[0], u_nom[1], projection_steps)
            group, index = _select(groups, rw, u_nom, box, rtol, minmax=False)
            mu_k = _pick(mu, jnp.minimum(index, rw.c.shape[0] - 1))
            u = _qp_point(group, index, rw, wb, u_nom, box, mu_k)
        slack, tol = _norm_slack(rows, u, rtol)
        violated = slack < -tol
        optimal = ~jnp.any(violated)
        hot = _one_hot(W, rows.c.shape[0])
        done = optimal | jnp.any(violated & jnp.any(hot, 0))
        return _Round(W, group, index, mu_k, u, s.worst,
                      _swap_key(hot, -slack, violated, QP_KEEP), done, optimal, s.rounds + 1,
                      s.anchor)

    def first(a, s):  # s.u is clip(u_nom)
        return -_norm_slack(a[0], s.u, rtol)[0]

    K = rows.c.shape[0]
    init = _Round(jnp.zeros((k,), jnp.int32), zero, zero, jnp.zeros((), u_nom.dtype),
                  box.clip(u_nom), jnp.zeros((), u_nom.dtype), jnp.zeros((K,), u_nom.dtype),
                  box_ok, box_ok, zero, zero)
    # (half-plane rounds are cheap: with every row in the working set, one round, no loop)
    return _rounds(solve, first, (rows, faces, u_nom, box), init, max_rounds, k,
                   loop=not (half_planes and k == K))


def _qp_winner(qp: _Round, rows, faces, u_nom, box, half_planes):
    """The QP phase's solution ``qp.u`` with the derivative of its winning closed form on the
    live ``rows``, ``faces``, ``u_nom`` and ``box``. Only a derivative recomputes the closed
    form (a ``custom_jvp``; its value is ``qp.u`` bit for bit): a plain rollout does not pay
    for it. (``qp`` is an argument, not a closure: a closed-over tracer would leak from a
    rematerialised rollout step.)"""

    @jax.custom_jvp
    def point(qp, rows, faces, u_nom, box):
        return qp.u

    @point.defjvp
    def _jvp(primals, tangents):
        qp = primals[0]

        def closed_form(rows, faces, u_nom, box):
            live = _take_rows(rows, qp.W)
            if half_planes:
                return _line_point(qp.group, qp.index, live, _with_box(live, faces), u_nom, box)
            return _qp_point(qp.group, qp.index, live, _with_box(live, faces), u_nom, box, qp.mu)

        return qp.u, jax.jvp(closed_form, primals[1:], tangents[1:])[1]

    return point(qp, rows, faces, u_nom, box)


def _minmax_phase(rows, u0, box, k, skip, rtol, max_rounds, half_planes):
    """``min_u max_k`` raw violation over ``box`` (:class:`_Box`) on stop-gradient ``rows``
    (K) on working sets of ``k`` rows, the first the rows most violated at the point ``u0`` ->
    :class:`_Round` (``certified``: the minimiser for all rows). ``skip``: nothing to do (the
    QP phase was certified). ``half_planes`` (static): every row has ``b = 0``; the candidates
    are then :func:`_minmax_line_candidates`, else :func:`_minmax_candidates`.

    A constant row (G = 0, b = 0) only floors the worst violation: any minimiser of the other
    rows' worst violation minimises it too. The phase sees it as a copy of the row most
    violated at ``u0`` (a constant would make the minimiser set a plateau, on which a working
    set can cycle)."""
    K = rows.c.shape[0]
    zero = jnp.zeros((), jnp.int32)

    def constant(rows):
        return (rows.g_norm == 0) & (rows.b == 0)

    def first(a, s):  # s.u is u0
        rows = a[0]
        return jnp.where(constant(rows), -jnp.inf, -_norm_slack(rows, s.u, rtol)[0] * rows.scale)

    @jax.named_scope("minmax_round")
    def solve(a, s, W):
        rows, box = a
        anchor = jnp.where(s.rounds == 0, W[0], s.anchor)
        rows = _Rows(*(jnp.where(constant(rows), _pick(x, anchor), x) for x in rows))
        f_u = jnp.zeros((2,), rows.c.dtype)  # (the QP cost does not enter the min-max ranks)
        rw = _take_rows(rows, W)
        common = rw.scale / jnp.max(rw.scale)
        candidates = _minmax_line_candidates if half_planes else _minmax_candidates
        groups = candidates((rw.gx * common, rw.gy * common, rw.c * common, rw.b * common), box)
        # one flat array: one evaluation to trace and compile (this phase runs rarely)
        # (as one complex array: XLA on CPU computes both coordinates in one pass, where two
        # real arrays would each recompute the candidates' shared intermediates)
        z = jnp.concatenate([jnp.ravel(jax.lax.complex(*g)) for g in groups])
        cx, cy = jnp.real(z), jnp.imag(z)
        group, index = _select([(cx, cy)], rw, f_u, box, rtol, minmax=True)
        u = box.clip(_take_candidate(cx, cy, index))
        slack, tol = _norm_slack(rows, u, rtol)
        raw, tol = -slack * rows.scale, tol * rows.scale
        hot = _one_hot(W, K)
        in_w = jnp.any(hot, 0)
        t_w = jnp.max(jnp.where(in_w, raw, -jnp.inf))
        violated = raw > t_w + tol
        done = ~jnp.any(violated)
        n_keep = jnp.minimum(jnp.sum(in_w & (raw >= t_w - tol)), W.shape[0] - 1).astype(jnp.int32)
        worst = jnp.max(raw)
        better = done | (worst < s.worst)
        return _Round(W, group, index, s.mu, jnp.where(better, u, s.u),
                      jnp.where(better, worst, s.worst), _swap_key(hot, raw, violated, n_keep),
                      done, done, s.rounds + 1, anchor)

    init = _Round(jnp.zeros((k,), jnp.int32), zero, zero, jnp.zeros((), u0.dtype), u0,
                  jnp.asarray(jnp.inf, u0.dtype), jnp.zeros((K,), u0.dtype), skip, skip, zero,
                  zero)
    # (with every row in the working set, one half-plane round and no loop where that round
    # is cheap for every instance to pay)
    return _rounds(solve, first, (rows, box), init, max_rounds, k,
                   loop=not (half_planes and k == K <= MINMAX_ONE_ROUND_ROWS))


def _as_box(box, dtype):
    """The ``box`` argument of :func:`safety_filter` (a half-width ``()`` or bounds ``(2, 2)``)
    -> :class:`_Box`."""
    box = jnp.asarray(box, dtype)
    if box.shape == ():
        v = jnp.maximum(box, 0.0)
        return _Box(jnp.broadcast_to(-v, (2,)), jnp.broadcast_to(v, (2,)), v)
    if box.shape == (2, 2):
        return _Box(box[0], jnp.maximum(box[1], box[0]))
    raise ValueError("box must be a scalar half-width or a (2, 2) array [lo, hi] of per-axis "
                     f"bounds, got shape {box.shape}")


def _check_static(working_set, norm_bound, projection_steps, max_rounds):
    if norm_bound not in NORM_BOUNDS:
        raise ValueError(f"norm_bound must be one of {NORM_BOUNDS}, got {norm_bound!r}")
    for name, value, low in (("working_set", working_set, 3),
                             ("projection_steps", projection_steps, 1),
                             ("max_rounds", max_rounds, 1)):
        if value is None and name == "working_set":
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            allowed = "None or an int" if name == "working_set" else "an int"
            raise ValueError(f"{name} must be {allowed} >= {low}, got {value!r}")


# ---------------------------------------------------------------------------------------------
# The filter.


def safety_filter(
    u_nom,
    G,
    c,
    box,
    b=None,
    *,
    mask=None,
    working_set=WORKING_SET,
    max_rounds=MAX_ROUNDS,
    norm_bound="exact",
    projection_steps=PROJECTION_STEPS,
) -> FilterResult:
    """Minimise ``||u - u_nom||^2`` s.t. ``G_k u - b_k ||u|| >= c_k`` and
    ``lo_i <= u_i <= hi_i``.

    Args:
      u_nom: ``(2,)`` nominal input.
      G: ``(K, 2)`` constraint gradients; c: ``(K,)`` right-hand sides.
      box: the input box, either ``()``: a half-width ``v``, the box ``[-v, v]^2`` (negative
        values are treated as 0); or ``(2, 2)``: ``box[0] = (lo_0, lo_1)`` the lower bounds,
        ``box[1] = (hi_0, hi_1)`` the upper bounds, per axis and possibly asymmetric (``u = 0``
        may lie on a face or outside the box). Where ``hi_i < lo_i``, ``hi_i = lo_i`` is used
        (the axis is pinned to ``lo_i``). A scalar ``v >= 0`` and the array
        ``[[-v, -v], [v, v]]`` give the same result.
      b: ``(K,)`` norm coefficients, ``b >= 0`` (the MR-CBF margin's); zeros if None. Negative
        entries are raised to 0, a sound tightening of the row.
      mask: ``(K,)`` bool, rows with False are ignored whatever their values; all True if None.
      working_set: static; rows per working-set round (>= 3), or None for all K rows in one
        round. The result is the same (exact) either way; this sets the cost: O(k^3) per round
        plus O(K k) for the check of every row and the swap.
      max_rounds: static; rounds per phase before the loop gives up (``converged`` False).
      norm_bound: static; ``"exact"`` keeps ``||u||``; ``"conservative"`` replaces it by its
        largest value over the box, ``r = ||(max(|lo_0|, |hi_0|), max(|lo_1|, |hi_1|))||``
        (``sqrt(2) v`` for a half-width ``v``; rows become half-planes
        ``G_k u >= c_k + b_k r``), and ``feasible``/``violation`` refer to those half-planes.
      projection_steps: static; Newton steps of each single-row projection (candidate 3).
        Half-plane rows (``b`` None, or ``norm_bound="conservative"``) take none: their
        rounds solve along the rows' boundary lines instead (``k + 1`` candidates per round
        instead of ``2 k (k + 4) + k + 2``; "Half-plane rows" above).

    Returns:
      :class:`FilterResult` (``u`` ``(2,)``; scalars ``feasible``, ``violation``, ``active``,
      ``converged``, ``rounds``). When no input is feasible, ``u`` minimises the worst raw
      violation over the box and ``feasible`` is False.
    """
    _check_static(working_set, norm_bound, projection_steps, max_rounds)
    half_planes = b is None or norm_bound == "conservative"
    # (bounds given as a nested list or tuple take the other operands' dtype, as a Python float)
    operands = ((u_nom, G, c) + (() if isinstance(box, list | tuple) else (box,))
                + (() if b is None else (b,)))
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
    box = _as_box(box, dtype)
    rtol = 1e-10 if dtype == jnp.float64 else 1e-6
    b = jnp.maximum(b, 0.0)

    if norm_bound == "conservative":
        c = c + b * box.max_norm()
        b = jnp.zeros_like(b)
    # Masked rows become the inert row 0 . u - 0 ||u|| >= -1 (their values never enter arithmetic).
    G_live = jnp.where(mask[:, None], G, 0.0)
    c_live = jnp.where(mask, c, -1.0)
    b_live = jnp.where(mask, b, 0.0)

    # (no rows at all: one inert row keeps every shape non-empty)
    rows = _normalise(*((G_live[:, 0], G_live[:, 1], c_live, b_live) if K else
                        (jnp.zeros(1, dtype), jnp.zeros(1, dtype), -jnp.ones(1, dtype),
                         jnp.zeros(1, dtype))))
    n_rows = rows.c.shape[0]
    k = n_rows if working_set is None else min(working_set, n_rows)
    faces = _normalise(*(jnp.asarray(g, dtype) for g in _BOX_G.T), box.face_c(),
                       jnp.zeros((4,), dtype))

    # The phases run on stop-gradient copies; under differentiation the QP winner is recomputed
    # from its closed form on the live rows (_qp_winner), so derivatives are those of the
    # winning closed form.
    f_rows, f_faces, f_u, f_box = jax.lax.stop_gradient((rows, faces, u_nom, box))
    u_box = f_box.clip(f_u)
    slack0 = _norm_slack(f_rows, u_box, rtol)[0]
    box_ok = jnp.all(slack0 >= 0)  # clip(u_nom) minimises over the box: then it is the optimum
    qp = _qp_phase(f_rows, f_faces, f_u, f_box, k, box_ok, rtol, projection_steps, max_rounds,
                   half_planes)
    k_minmax = max(k, MINMAX_LINE_ROWS if half_planes else MINMAX_ROWS)
    mm = _minmax_phase(f_rows, qp.u, f_box, min(n_rows, k_minmax), qp.certified, rtol,
                       max_rounds, half_planes)

    u_qp = _qp_winner(qp, rows, faces, u_nom, box, half_planes)
    u = jnp.where(box_ok, box.clip(u_nom), jnp.where(qp.certified, u_qp, mm.u))

    # Truthful flags: every unmasked row against the returned u.
    slack = constraint_slack(u, G_live, c_live, b_live)
    norm_u = safe_norm(u)
    g_norm = norm2(G_live[:, 0], G_live[:, 1])
    tol = rtol * (1.0 + jnp.abs(c_live) + (g_norm + jnp.abs(b_live)) * norm_u)
    feasible = jnp.all(slack >= -tol)
    violation = jnp.where(feasible, 0.0, jnp.max(jnp.maximum(-slack, 0.0), initial=0.0))
    step_tol = max(1e-9, 100.0 * float(jnp.finfo(dtype).eps))
    active = safe_norm(u - u_nom) > step_tol * (1.0 + safe_norm(u_nom))
    return FilterResult(u, feasible, violation.astype(dtype), active,
                        qp.certified | mm.certified, qp.rounds + mm.rounds)
