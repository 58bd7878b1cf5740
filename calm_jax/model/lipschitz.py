"""Lipschitz constants of m in {L_f B, L_g B, B} per obstacle, with respect to the full state
(alpha o B = gamma B scales the third by gamma at run time). B is the CBF the filter enforces
(:func:`calm_jax.model.barrier.obstacle_barrier`; B = h for the single integrator).

* :func:`global_constants`: one constant per obstacle and quantity over the safe part of the
  workspace (R0, R1), from pairs sampled with vmap.
* :func:`build_tables`: per-cell sorted slope sets (eq. 10) so that the percentile (eq. 11) can be
  read at ANY beta at run time (beta is data). Cells are over the position; a pair's other
  coordinates (heading, velocity) are drawn over the states the dynamics covers
  (:meth:`calm_jax.dynamics.Dynamics.table_states`), per nested speed bin
  (:attr:`calm_jax.dynamics.Dynamics.speed_bins`; one bin for a robot without a speed).
* :func:`envelope`: the runtime envelope (eq. 12-13) over the cells meeting the box that covers
  B(x_hat, eps) and the two-step reachable set, as a static-size window with a mask.

Sampled pairs give a LOWER estimate of a Lipschitz constant. With ``certified=True`` (default)
the largest order statistic of every slope set (beta = 100) and the global constants are raised
to an upper bound of ||Dm|| over cell-or-workspace intersected with the safe set
(:meth:`calm_jax.dynamics.Dynamics.lipschitz_sup`; exact for the single integrator's circular
barriers: L(L_f h) = 0, L(h) = 1, L(L_g h) = 1 / max(R_k, dist(c_k, cell))).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax.core.math import norm2, safe_norm, smooth_norm2
from calm_jax.core.tree import pytree_dataclass
from calm_jax.dynamics import SINGLE_INTEGRATOR, Dynamics
from calm_jax.model.barrier import lie_derivatives, obstacle_barrier
from calm_jax.worlds.world import World


@pytree_dataclass
class LipschitzTables:
    """Per-world Lipschitz data.

    global_L (S, K, 3J): global constants (R0, R1) per speed bin, per error block j
    (block-major: L_f B, L_g B, B of block 0, then block 1, ...). slopes (nx, ny, S, N, K, 3J):
    per-cell and per-bin slope sets sorted ascending along the N pairs (R2), that axis before
    the obstacles' so that the two order statistics the envelope reads are two contiguous
    (K, 3J) blocks per cell (with N last, each of the K * 3J pairs of values would be a cache
    line of its own; docs/design.md, "Performance choices"). origin (2,), cell (): the grid's
    lower corner and cell size.
    """

    global_L: jax.Array
    slopes: jax.Array
    origin: jax.Array
    cell: jax.Array


def _project_safe(z, center, radius_b):
    """Radial projection of z onto the closed safe set ||z - c|| >= R of one obstacle."""
    dx, dy = z[0] - center[0], z[1] - center[1]  # components (see calm_jax.core.math)
    n = smooth_norm2(dx, dy)
    grow = jnp.maximum(n, radius_b) / n
    return jnp.stack([center[0] + dx * grow, center[1] + dy * grow])


def _state_distance(x1, x2):
    d = x1 - x2
    return norm2(d[0], d[1]) if d.shape[0] == 2 else safe_norm(d)


def pair_slopes(pairs, center, radius, radius_b, dyn: Dynamics = SINGLE_INTEGRATOR):
    """Finite-difference slopes (eq. 10) of m = (L_f B, L_g B, B) for each error block's pair
    of states (``pairs``: J tuples ((n,), (n,)) differing in that block,
    :meth:`Dynamics.table_states`), each state first moved (translated) so that its barrier
    point lies in the safe set ||q - c|| >= radius_b + dyn.barrier_offset; -> (3 J,)
    block-major. For the single integrator the one pair is two positions."""
    rb = radius_b + dyn.barrier_offset if dyn.barrier_offset else radius_b
    h_fn = obstacle_barrier(dyn, center, radius)

    def project(x):
        q = dyn.barrier_point(x)
        if not dyn.barrier_offset:  # the barrier point is the position
            return dyn.with_position(x, _project_safe(q, center, rb))
        return dyn.with_position(x, dyn.position(x) + (_project_safe(q, center, rb) - q))

    def slopes(x1, x2):
        x1, x2 = project(x1), project(x2)
        (h1, f1, g1), (h2, f2, g2) = (lie_derivatives(h_fn, x, dyn) for x in (x1, x2))
        dist = _state_distance(x1, x2)
        gx, gy = g1[0] - g2[0], g1[1] - g2[1]
        diff = jnp.stack([jnp.abs(f1 - f2), norm2(gx, gy), jnp.abs(h1 - h2)])
        return jnp.where(dist > 1e-9, diff / jnp.maximum(dist, 1e-9), 0.0)

    return jnp.concatenate([slopes(x1, x2) for x1, x2 in pairs])


def analytic_sup(dist_to_point, radius_b, dyn: Dynamics, speed):
    """Sup of ||Dm|| over states of speed at most ``speed`` whose position is at least
    ``dist_to_point`` from the centre (their barrier point: that less the offset, and never
    inside radius_b + offset); -> (3 J,)."""
    if dyn.barrier_offset:
        return dyn.lipschitz_sup(jnp.maximum(dist_to_point - dyn.barrier_offset,
                                             radius_b + dyn.barrier_offset), speed)
    return dyn.lipschitz_sup(jnp.maximum(dist_to_point, radius_b), speed)


def speed_bin(dyn: Dynamics, speed):
    """The first speed bin whose disc holds ``speed`` () (:attr:`Dynamics.speed_bins`),
    clipped to the last, and whether ``speed`` lies beyond the last; -> (() int32, () bool)."""
    bins = jnp.asarray(dyn.speed_bins, speed.dtype)
    i = jnp.sum(speed > bins).astype(jnp.int32)
    return jnp.minimum(i, len(dyn.speed_bins) - 1), i >= len(dyn.speed_bins)


def _extra_uniforms(key, shape, dyn: Dynamics):
    """Uniforms for the pairs' non-position coordinates, (*shape, 2, n - 2)."""
    return jax.random.uniform(key, shape + (2, dyn.state_dim - 2))


RANK_SORT_MAX = 32
"""Slope sets up to this size are sorted by ranking (O(N^2) compares, vectorised), which beats
``jnp.sort``'s O(N log N) on CPU while N is small (docs/design.md, "Performance choices");
larger ones use ``jnp.sort``."""


def _sort_rows(s):
    """Sort along the last axis, ascending: ``(..., N)`` -> ``(..., N)``. Jit its callers with
    :func:`table_compiler_options`: XLA:CPU otherwise writes the (..., N, N) select out."""
    n = s.shape[-1]
    if n > RANK_SORT_MAX:
        return jnp.sort(s, axis=-1)
    lead = (1,) * (s.ndim - 1)  # explicit ranks for the (n, n) constants
    i = np.arange(n)
    earlier = (i[None, :] < i[:, None]).reshape(lead + (n, n))
    # element a's position = #{b: s_b < s_a} + #{b < a: s_b == s_a} (a permutation, ties kept)
    before = (s[..., None, :] < s[..., :, None]) | ((s[..., None, :] == s[..., :, None]) & earlier)
    rank = jnp.sum(before, axis=-1)
    at = rank[..., :, None] == i.reshape(lead + (1, n))  # (..., element, position)
    return jnp.sum(jnp.where(at, s[..., :, None], 0.0), axis=-2)


def global_constants(key, world: World, n_pairs: int = 20000, *, certified: bool = True,
                     dyn: Dynamics = SINGLE_INTEGRATOR):
    """Global constants over the safe workspace (R0, R1); -> (K, 3J).

    Pairs: z1 uniform in the workspace, z2 = z1 + a short random step (<= 0.25 m), both
    projected onto each obstacle's safe set; the constant is the largest slope (vmap over pairs),
    per speed bin (the same draws, scaled to each bin); -> (S, K, 3J).
    """
    k1, k2 = jax.random.split(key)
    z1 = jax.random.uniform(k1, (n_pairs, 2), minval=world.lo, maxval=world.hi)
    z2 = z1 + jax.random.uniform(k2, (n_pairs, 2), minval=-0.25, maxval=0.25)
    w = _extra_uniforms(jax.random.fold_in(key, 1), (n_pairs,), dyn).astype(z1.dtype)
    radius_b = world.barrier_radii

    def per_bin(speed):
        pairs = jax.vmap(lambda a, b, wi: dyn.table_states(a, b, wi, 0.25, speed))(z1, z2, w)

        def per_obstacle(c, r, rb):
            s = jax.vmap(lambda pr: pair_slopes(pr, c, r, rb, dyn))(pairs)
            return jnp.max(s, axis=0)

        L = jax.vmap(per_obstacle)(world.centers, world.radii, radius_b)
        if certified:
            L = jnp.maximum(L, analytic_sup(radius_b, radius_b, dyn, speed).T)
        return jnp.where(world.obstacle_mask[:, None], L, 0.0)

    return jax.vmap(per_bin)(jnp.asarray(dyn.speed_bins, z1.dtype))


def grid_shape(world: World, cell: float) -> tuple[int, int]:
    """Number of cells (nx, ny) covering the workspace (host-side, static)."""
    span = jax.device_get(world.hi - world.lo)
    return tuple(int(max(1, -(-float(s) // cell))) for s in span)


def build_tables(key, world: World, cell: float = 0.5, n_pairs: int = 64, *,
                 n_global_pairs: int = 20000, certified: bool = True,
                 dyn: Dynamics = SINGLE_INTEGRATOR) -> LipschitzTables:
    """Per-cell sorted slope sets (eq. 10-11) and global constants for one world.

    Each cell draws n_pairs pairs uniformly inside the cell (deterministic for a given key);
    slopes are computed with vmap over cells, pairs and obstacles. Shapes: see LipschitzTables.
    The grid size comes from the workspace (host-side); the build itself is one compiled call
    per (grid, K, n_pairs) shape, reused across worlds.
    """
    nx, ny = grid_shape(world, cell)
    return _jitted_tables_on_grid()(key, world, jnp.asarray(cell, world.lo.dtype), nx=nx, ny=ny,
                                    n_pairs=n_pairs, n_global_pairs=n_global_pairs,
                                    certified=certified, dyn=dyn)


@functools.cache
def table_compiler_options() -> dict:
    """XLA options for a program that builds tables: no YNNPACK library fusions (XLA:CPU).
    With them the rank sort's one-hot sum (:func:`_sort_rows`) is a YNNPACK reduction of its
    (..., N, N) select, written out in full first; without, XLA fuses the select into the
    sum. The single integrator's tables are the same bits either way (each sum has one
    nonzero term); the unicycle's and the double integrator's differ in the last bit in about
    2 % of entries (XLA's own fusions round a few of their steps differently). {} for an XLA
    that has no such option."""
    options = {"xla_cpu_experimental_ynn_fusion_type": ""}
    try:
        jax.jit(lambda x: x + 1, compiler_options=options).lower(jnp.zeros(())).compile()
    except jax.errors.JaxRuntimeError:
        return {}
    return options


@functools.cache
def _jitted_tables_on_grid():
    """:func:`build_tables_on_grid` jitted once, with the table build's compiler options."""
    return jax.jit(build_tables_on_grid, compiler_options=table_compiler_options(),
                   static_argnames=("nx", "ny", "n_pairs", "n_global_pairs", "certified",
                                    "dyn"))


def build_tables_on_grid(key, world: World, cell, *, nx: int, ny: int, n_pairs: int,
                         n_global_pairs: int, certified: bool,
                         dyn: Dynamics = SINGLE_INTEGRATOR) -> LipschitzTables:
    """:func:`build_tables` on a given (nx, ny) grid from world.lo, unjitted: it vmaps over
    stacked worlds that share the grid shape (jit the caller with
    :func:`table_compiler_options`)."""
    kg, kp = jax.random.split(key)
    ix, iy = jnp.meshgrid(jnp.arange(nx), jnp.arange(ny), indexing="ij")
    cell_index = jnp.stack([ix, iy], -1).astype(world.lo.dtype)
    corners = world.lo[None, None] + cell * cell_index  # (nx, ny, 2)
    u = jax.random.uniform(kp, (nx, ny, n_pairs, 2, 2), dtype=world.lo.dtype)
    pts = corners[:, :, None, None, :] + cell * u  # (nx, ny, N, 2 points, 2)
    w = _extra_uniforms(jax.random.fold_in(kp, 1), (nx, ny, n_pairs), dyn).astype(u.dtype)
    radius_b = world.barrier_radii

    def per_bin(speed):
        pairs = jax.vmap(jax.vmap(jax.vmap(
            lambda q, wi: dyn.table_states(q[0], q[1], wi, cell, speed))))(pts, w)

        def cell_obstacle(p, corner, c, r, rb):
            s = _sort_rows(jax.vmap(lambda pr: pair_slopes(pr, c, r, rb, dyn), out_axes=1)(p))
            if certified:
                nearest = jnp.clip(c, corner, corner + cell)
                sup = analytic_sup(safe_norm(c - nearest), rb, dyn, speed)
                s = s.at[:, -1].set(jnp.maximum(s[:, -1], sup))
            return s

        per_cell = jax.vmap(jax.vmap(cell_obstacle, (None, None, 0, 0, 0)),
                            (0, 0, None, None, None))
        per_grid = jax.vmap(per_cell, (0, 0, None, None, None))
        sl = per_grid(pairs, corners, world.centers, world.radii, radius_b)
        sl = jnp.where(world.obstacle_mask[None, None, :, None, None], sl, 0.0)
        return jnp.moveaxis(sl, -1, 2)  # (nx, ny, K, 3J, N) -> (nx, ny, N, K, 3J)

    slopes = jax.vmap(per_bin, out_axes=2)(jnp.asarray(dyn.speed_bins, u.dtype))
    return LipschitzTables(
        global_L=global_constants(kg, world, n_global_pairs, certified=certified, dyn=dyn),
        slopes=slopes, origin=world.lo, cell=cell,
    )


def window_size(cell: float, max_half_width: float) -> int:
    """Static window (cells per axis) that always covers a box of the given half-width."""
    return int(-(-2 * max_half_width // cell)) + 1


def active_window(origin, cell, n_cells, x_hat, half_width, window: int):
    """Window start (2,) int and mask (W, W) of the cells meeting the box x_hat +/- half_width
    (eq. 12), plus a flag that the window covers the whole box (Prop. 2 coverage)."""
    n = jnp.asarray(n_cells)
    lo_box, hi_box = x_hat - half_width, x_hat + half_width
    first = jnp.floor((lo_box - origin) / cell).astype(jnp.int32)
    last = jnp.floor((hi_box - origin) / cell).astype(jnp.int32)
    start = jnp.clip(first, 0, n - window).astype(jnp.int32)
    idx = start[:, None] + jnp.arange(window)[None, :]  # (2, W)
    meets = (idx >= first[:, None]) & (idx <= last[:, None])
    covered = jnp.all((first >= 0) & (last <= n - 1) & (last - start < window))
    return start, meets[0][:, None] & meets[1][None, :], covered


def envelope(tables: LipschitzTables, world_index, x_hat, half_width, beta, window: int,
             bin_index=0):
    """Runtime envelope L~_m(beta, t) (eq. 13) per obstacle; -> ((K, 3J), covered ()).

    ``tables`` are stacked over worlds (leading axis); ``world_index`` () and the speed bin
    ``bin_index`` () pick one world's bin by a dynamic slice, so a batch over worlds never
    copies a table. The beta-percentile of each
    active cell's slope set is read by linear interpolation between order statistics (numpy's
    'linear' method), so it is exact for any beta in (0, 100] and
    monotone in beta (eq. 15); the envelope is its max over active cells.
    """
    n_pairs = tables.slopes.shape[4]
    start, mask, covered = active_window(
        tables.origin[world_index], tables.cell[world_index], tables.slopes.shape[1:3],
        x_hat, half_width, window)
    pos = jnp.clip(beta, 0.0, 100.0) / 100.0 * (n_pairs - 1)
    i0 = jnp.clip(jnp.floor(pos).astype(jnp.int32), 0, max(n_pairs - 2, 0))
    frac = pos - i0
    zero = jnp.zeros((), jnp.int32)
    sl = jax.lax.dynamic_slice(
        tables.slopes, (jnp.asarray(world_index, jnp.int32), start[0], start[1],
                        jnp.asarray(bin_index, jnp.int32), i0, zero, zero),
        (1, window, window, 1, min(2, n_pairs)) + tables.slopes.shape[5:])[0, :, :, 0]
    pct = sl[:, :, 0] + frac * (sl[:, :, -1] - sl[:, :, 0])  # (W, W, K, 3J)
    env = jnp.max(jnp.where(mask[:, :, None, None], pct, 0.0), axis=(0, 1))
    return env, covered
