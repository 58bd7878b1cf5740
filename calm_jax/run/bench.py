"""``calm-jax-bench``: throughput of the jitted batched rollout and of the filter alone.

Compile seconds are timed separately (``lower().compile()``; for each rollout row after JAX's
caches are cleared: its trace, lowering and XLA compile, cold; the filter alone compiles once
per shape); run seconds are medians over repeats after ``block_until_ready`` (a call shorter
than ``MIN_SAMPLE_S`` is repeated back to back within a sample). Peak memory is the process's
peak resident set size (``--profile`` compiles its rollouts again after every row is timed, so
it enters no row's figure). Each rollout's group is built by the one runner, run.engine.Engine.
This module measures; the command line is calm_jax.cli.bench.
"""

from __future__ import annotations

import functools
import math
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax.config import schema
from calm_jax.core import lanes as lanes_
from calm_jax.core.sharding import per_device, shard_runs, stack_params
from calm_jax.model.filter.qp import safety_filter
from calm_jax.run import profiling
from calm_jax.run.engine import Engine
from calm_jax.run.runtime import peak_rss_mib
from calm_jax.sim.rollout import batch_rollout

MIN_SAMPLE_S = 0.05
"""Shortest timing sample: a call shorter than this (the filter alone: a few ms) is repeated
back to back within each sample, so the machine's jitter of a millisecond or so does not set
the median."""


def _timed_together(fns: dict, *args, repeats: int) -> dict:
    """Median seconds per call of each of ``fns`` on ``args``, timed interleaved (each round
    takes one sample of every function), so that a change in the machine's speed during the
    run shifts them all alike and their ratios stay fair. A sample is as many calls as make up
    MIN_SAMPLE_S (by a first, untimed call)."""
    calls = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        calls[name] = max(1, math.ceil(MIN_SAMPLE_S / max(time.perf_counter() - t0, 1e-6)))
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready([fn(*args) for _ in range(calls[name])])
            times[name].append((time.perf_counter() - t0) / calls[name])
    return {name: statistics.median(t) for name, t in times.items()}


def _timed(fn, *args, repeats: int):
    return _timed_together({None: fn}, *args, repeats=repeats)[None]


PROFILE_MAX_ROBOT_STEPS = 2**19
"""Largest batch x steps that ``--profile`` traces: the profiler holds every kernel event in
memory, about 6 KB per robot-step (1.3-1.6 GiB for Gap / Cluttered R2 at 1024 x 250)."""


def _rollout_program(world: str, robot: str, batch: int, steps: int, dynamics: str,
                     eng: Engine | None = None):
    """The batched rollout of one robot variant and dynamics in one world, its group built by
    ``eng`` (a fresh :class:`Engine` when None; an engine kept across rows reuses its worlds'
    tables, which no timing includes) and compiled with whatever JAX has cached; ->
    ``(compiled, args, n_steps, compile seconds)``."""
    cfg = schema.replace(schema.Config(), **{"world.name": world, "robot.name": robot,
                                   "dynamics.name": dynamics, "sim.horizon": steps * 0.02})
    g = (eng or Engine()).seed_group(cfg, batch)
    args = (g.worlds, g.tables, stack_params(g.params))
    t0 = time.perf_counter()
    compiled = batch_rollout(g.static).lower(*args).compile()
    return compiled, args, int(g.params[0].n_steps), time.perf_counter() - t0


def bench_rollout(world: str, robot: str, batch: int, steps: int, repeats: int,
                  dynamics: str = "single_integrator", eng: Engine | None = None) -> dict:
    """Robot-steps per second of one robot variant and dynamics in one world at one batch
    size, its group built by ``eng`` (a fresh :class:`Engine` when None). Compile seconds are
    those of ``lower().compile()`` with whatever JAX has cached
    (:func:`calm_jax.cli.bench.main` clears its caches before each row)."""
    compiled, args, n_steps, compile_s = _rollout_program(world, robot, batch, steps, dynamics,
                                                          eng)
    run_s = _timed(compiled, *args, repeats=repeats)
    return {"world": world, "robot": robot, "dynamics": dynamics, "batch": batch,
            "steps": n_steps, "compile_s": compile_s, "run_s": run_s,
            "robot_steps_per_s": batch * n_steps / run_s, "peak_rss_mib": peak_rss_mib()}


def profile_rows(rows: list, eng: Engine | None = None) -> None:
    """Add each row's ``profile`` (:func:`calm_jax.run.profiling.profile` of one call) to the rows
    (from :func:`bench_rollout`) of at most :data:`PROFILE_MAX_ROBOT_STEPS`, printing each.
    Each rollout is compiled again here, after every row is timed, so that no row's peak
    memory includes the profiler's or a held program's. A profile that fails is reported in
    the row (``profile_error``), not raised. ``eng`` builds the groups (as for
    :func:`bench_rollout`)."""
    for row in rows:
        name = f"{row['dynamics']} {row['world']} {row['robot']} batch {row['batch']}"
        if row["batch"] * row["steps"] > PROFILE_MAX_ROBOT_STEPS:
            print(f"{name}: not profiled (batch x steps above {PROFILE_MAX_ROBOT_STEPS}: the "
                  "trace would not fit in memory)")
            continue
        try:
            compiled, args, _, _ = _rollout_program(row["world"], row["robot"], row["batch"],
                                                    row["steps"], row["dynamics"], eng)
            row["profile"] = profiling.profile(compiled, args)
        except Exception as e:  # (the timed figures are kept whatever the profiler does)
            row["profile_error"] = f"{type(e).__name__}: {e}"
            print(f"{name}: profile failed: {row['profile_error']}")
            continue
        print(f"{name}:")
        print_profile(row["profile"])


def print_profile(prof: dict, top: int = 6) -> None:
    """A profile's parts and its ``top`` costliest kernels (two indented lines)."""
    print("    parts: " + ", ".join(f"{p} {100 * f:.1f}%" for p, f in prof["parts"].items()))
    print("    costliest kernels: " + ", ".join(
        f"{k['name']} ({k['part']}) {100 * k['share']:.1f}%" for k in prof["kernels"][:top]),
        flush=True)


PAD_BASE = 8
"""Rows of the instances that ``bench_filter`` pads to each larger K (``padded_*`` figures)."""


def _unit_rows(rng, shape):
    """Constraint gradients of unit length in uniformly random directions -> ``shape + (2,)``."""
    th = rng.uniform(0, 2 * np.pi, shape)
    return np.stack([np.cos(th), np.sin(th)], -1)


def filter_instances(k: int, batch: int):
    """The bench's random filter instances with K rows of unit gradient: ``u_nom`` ``(B, 2)``,
    ``G`` ``(B, K, 2)``, ``c`` ``(B, K)`` and the ``b > 0`` set's ``b`` ``(B, K)``. They get
    harder with K (at K = 30 almost none is feasible: the min-max phase runs)."""
    rng = np.random.default_rng(0)
    G = _unit_rows(rng, (batch, k))
    c = rng.uniform(-1.0, 0.3, (batch, k))
    u_nom = rng.uniform(-1, 1, (batch, 2))
    return u_nom, G, c, rng.uniform(0, 0.3, (batch, k))


def padded_instances(k: int, batch: int, base: int = PAD_BASE):
    """:func:`filter_instances` of ``base`` rows with ``k - base`` rows added that no input in
    the box ``|u_i| <= 1`` activates (``c = -5`` < ``G . u - b ||u||`` there): the same
    problems on K rows, with the same solutions and feasibility. The cost per row at a fixed
    difficulty. (Rounds differ in about 1 % of the instances: normalised, an added row's slack
    is near 1, below some of the base rows', so it can enter the first working set.)"""
    u_nom, G, c, b = filter_instances(base, batch)
    rng = np.random.default_rng(1)
    return (u_nom, np.concatenate([G, _unit_rows(rng, (batch, k - base))], 1),
            np.concatenate([c, np.full((batch, k - base), -5.0)], 1),
            np.concatenate([b, rng.uniform(0, 0.3, (batch, k - base))], 1))


def solve(u, g, cc, bb=None):  # b = None: the exact half-plane QP (b known to be zero)
    return safety_filter(u, g, cc, 1.0, bb)  # the rollout's default working set


def filter_program(programs: dict, fn, args: tuple, batch: int):
    """The compiled ``jit(per_device(vmap(fn)))`` of ``args``' shapes, with the batched loops'
    path of now (:func:`calm_jax.core.lanes.batched_path`): from ``programs`` (a dict, shared
    across calls, so that each function, shape and path compiles once) or compiled now;
    -> ``(program, compile seconds, None if it was in programs)``."""
    key = (fn, tuple((x.shape, x.dtype) for x in args), lanes_.batched_path())
    if key in programs:
        return programs[key], None
    jitted = jax.jit(per_device(jax.vmap(fn), batch, (True,) * len(args)))
    t0 = time.perf_counter()
    programs[key] = jitted.lower(*args).compile()
    return programs[key], time.perf_counter() - t0


def bench_filter(k: int, batch: int, repeats: int, programs: dict | None = None) -> dict:
    """Filter solves per second for K constraint rows (b = 0 and b > 0) at one batch size on
    :func:`filter_instances`; for K > PAD_BASE also on :func:`padded_instances` and their
    PAD_BASE-row originals, timed interleaved with them (``padded_*``, ``base_*``), and the
    cost ratio of the two (``padded_*_cost_ratio``: 1 is flat in K). ``*_mean_rounds``: the
    working-set rounds per instance of each set. ``programs`` (a dict, shared across calls)
    keeps each shape's compiled filter, so each is compiled once (``*_compile_s`` of the row
    that compiled it)."""
    out = {"K": k, "batch": batch}
    programs = {} if programs is None else programs
    sets = {"": filter_instances(k, batch)}
    if k > PAD_BASE:
        sets.update(base_=filter_instances(PAD_BASE, batch), padded_=padded_instances(k, batch))
    for name, n_args in (("b0", 3), ("b_pos", 4)):  # b = 0 as None: half-planes
        calls = {}
        for prefix, inst in sets.items():
            args = shard_runs(tuple(jnp.asarray(x) for x in inst[:n_args]))
            program, compile_s = filter_program(programs, solve, args, batch)
            if compile_s is not None:
                out[f"{prefix}{name}_compile_s"] = compile_s
            calls[prefix] = functools.partial(program, *args)
            out[f"{prefix}{name}_mean_rounds"] = float(jnp.mean(calls[prefix]().rounds))
        seconds = _timed_together(calls, repeats=repeats)
        for prefix, t in seconds.items():
            out[f"{prefix}{name}_solves_per_s"] = batch / t
        if k > PAD_BASE:
            out[f"padded_{name}_cost_ratio"] = seconds["padded_"] / seconds["base_"]
    return out


OBSTACLES_NEAR = 4
"""At most this many of an obstacle instance's K obstacles are near (the rest are inert)."""


def obstacle_instances(k: int, batch: int, near_max: int = OBSTACLES_NEAR, seed: int = 7):
    """A robot at the origin among K circular obstacles, as the rollout meets them: up to
    ``near_max`` near (h in [-0.05, 0.4]), the rest far enough to be provably inert (their
    slack's lower bound over the box is positive). Rows are constraint (6),
    ``grad h . u - b ||u|| >= -gamma h + a``, with unit gradients; the box half-width ``v`` is
    per instance. -> ``u_nom`` ``(B, 2)``, ``G`` ``(B, K, 2)``, ``c`` ``(B, K)``, ``b``
    ``(B, K)``, ``v`` ``(B,)``. (tests/test_filter.py's working-set cross-check solves
    these too.)"""
    rng = np.random.default_rng(seed)
    v = rng.uniform(0.3, 1.5, batch)
    gamma = rng.uniform(1.0, 3.0, (batch, 1))
    a = rng.uniform(0.0, 0.3, (batch, k))
    b = rng.uniform(0.0, 0.6, (batch, k))
    inert_h = (math.sqrt(2) * v[:, None] * (1.0 + b) + a) / gamma  # lb_k >= 0 beyond this h
    near = np.argsort(rng.random((batch, k)), 1) < rng.integers(0, near_max + 1, (batch, 1))
    h = np.where(near, rng.uniform(-0.05, 0.4, (batch, k)),
                 inert_h + rng.uniform(0.01, 5.0, (batch, k)))
    towards = rng.uniform(0, 2 * np.pi, (batch, k))
    grad = -np.stack([np.cos(towards), np.sin(towards)], -1)  # points away from the obstacle
    u_nom = rng.normal(size=(batch, 2)) * v[:, None] * 1.5
    return u_nom, grad, -gamma * h + a, b, v


def _solve_box(u, g, cc, v, bb):  # the box a per-instance half-width, as in the rollout
    return safety_filter(u, g, cc, v, bb)


def bench_obstacles(k: int, batch: int, repeats: int, programs: dict | None = None) -> dict:
    """Filter solves per second on :func:`obstacle_instances` (b > 0, few rows active, a box
    per instance) for K rows at one batch size, the rollout's working set: ``call_ms`` the
    median seconds of one batched call in ms, ``solves_per_s``, ``mean_rounds`` (working-set
    rounds per instance), ``feasible_share``, ``dtype`` and ``compile_s`` (where this call
    compiled the shape; ``programs`` as for :func:`bench_filter`)."""
    u_nom, G, c, b, v = obstacle_instances(k, batch)
    args = shard_runs(tuple(jnp.asarray(x) for x in (u_nom, G, c, v, b)))
    program, compile_s = filter_program({} if programs is None else programs, _solve_box,
                                       args, batch)
    call = functools.partial(program, *args)
    res = call()
    out = {"K": k, "batch": batch, "dtype": str(args[0].dtype)}
    if compile_s is not None:
        out["compile_s"] = compile_s
    t = _timed(call, repeats=repeats)
    return out | {"call_ms": 1e3 * t, "solves_per_s": batch / t,
                  "mean_rounds": float(jnp.mean(res.rounds)),
                  "feasible_share": float(jnp.mean(res.feasible))}


def bench_lanes(k: int, n: int, repeats: int, programs: dict | None = None) -> dict:
    """The filter alone on ``n`` :func:`obstacle_instances` of K rows with each path of the
    batched loops (:data:`calm_jax.core.lanes.PATHS`: lanes compacted, the CPU's; masked,
    an accelerator's), timed interleaved: ``{path}_solves_per_s``, ``{path}_compile_s``
    (where this call compiled it), ``mean_rounds``, ``flags_identical`` (``feasible``,
    ``active``, ``converged`` and ``rounds`` of the two results, bit for bit) and
    ``max_abs_du`` between their inputs (rounding: XLA fuses, hence contracts into
    multiply-adds, each program's arithmetic its own way)."""
    programs = {} if programs is None else programs
    u_nom, G, c, b, v = obstacle_instances(k, n)
    args = shard_runs(tuple(jnp.asarray(x) for x in (u_nom, G, c, v, b)))
    out = {"K": k, "lanes": n, "dtype": str(args[0].dtype), "backend": jax.default_backend(),
           "default_path": lanes_.batched_path()}
    calls, results = {}, {}
    for path in lanes_.PATHS:
        with lanes_.use_path(path):
            program, compile_s = filter_program(programs, _solve_box, args, n)
        if compile_s is not None:
            out[f"{path}_compile_s"] = compile_s
        calls[path] = functools.partial(program, *args)
        results[path] = jax.tree.map(np.asarray, calls[path]())
    compacted, masked = (results[p] for p in lanes_.PATHS)
    out["flags_identical"] = all(np.array_equal(getattr(compacted, f), getattr(masked, f))
                                 for f in ("feasible", "active", "converged", "rounds"))
    out["max_abs_du"] = float(np.max(np.abs(compacted.u - masked.u)))
    out["mean_rounds"] = float(np.mean(results[out["default_path"]].rounds))
    for path, t in _timed_together(calls, repeats=repeats).items():
        out[f"{path}_solves_per_s"] = n / t
    return out


CBFPY_BACKENDS = ("qpax", "elastiqp")


def bench_cbfpy(batch: int, repeats: int, k: int = 2) -> dict | None:
    """The same half-plane filter (K rows ``G u >= -h(z)``, box ``|u_i| <= 1``, b = 0) solved
    by cbfpy (a registry JAX CBF library) with each of its QP backends (qpax; elastiqp, its
    fastest) and by ours, in one run, on the same ``batch`` states (ours as half-planes, ``b``
    None, and, as ``calm_jax_cone_*``, with ``b = 0`` given: the cone path); None if cbfpy is not
    installed (``pip install cbfpy 'elastiqp[jax]'``)."""
    try:
        from cbfpy import CBF, CBFConfig
    except ImportError:
        return None
    rng = np.random.default_rng(0)
    G = _unit_rows(rng, (k,))
    offset = rng.uniform(0.0, 1.0, k)
    # (both batches split over the devices as the rollout's, each solver one program per device)
    z, u_nom = shard_runs((rng.uniform(-1.5, 1.5, (batch, 2)), rng.uniform(-1, 1, (batch, 2))))
    Gj, offj = jnp.asarray(G, z.dtype), jnp.asarray(offset, z.dtype)

    class _Config(CBFConfig):  # single integrator, K affine barriers h(z) = G z + offset
        def __init__(self, backend):  # (elastiqp has only the l1-relaxed form)
            super().__init__(n=2, m=2, u_min=-jnp.ones(2), u_max=jnp.ones(2),
                             relax_qp=backend == "elastiqp", backend=backend)

        def f(self, z):
            return jnp.zeros_like(z)

        def g(self, z):
            return jnp.eye(2)

        def h_1(self, z):
            return Gj @ z + offj

    def split(fn):  # per device, as the rollout runs its batch
        return jax.jit(per_device(jax.vmap(fn), batch, (True, True)))

    ours = split(lambda z, u: safety_filter(u, Gj, -(Gj @ z + offj), 1.0))
    # (the same rows with b = 0 given: the cone path, the rollout's, for comparison)
    cone = split(lambda z, u: safety_filter(u, Gj, -(Gj @ z + offj), 1.0, jnp.zeros_like(offj)))
    res = ours(z, u_nom)
    out = {"K": k, "batch": batch,
           "cone_max_abs_diff": float(jnp.max(jnp.abs(cone(z, u_nom).u - res.u)))}
    solvers = {"calm_jax": lambda a, b: ours(a, b).u, "calm_jax_cone": lambda a, b: cone(a, b).u}
    for backend in CBFPY_BACKENDS:
        try:
            theirs = split(CBF.from_config(_Config(backend)).safety_filter)
            u_theirs = np.asarray(theirs(z, u_nom))
        except Exception as e:  # a backend that is not installed
            out[f"cbfpy_{backend}_error"] = f"{type(e).__name__}: {e}"
            continue
        solvers[backend] = theirs
        # (compared where ours is feasible: a relaxed QP answers the infeasible ones too)
        both = np.asarray(res.feasible) & np.all(np.isfinite(u_theirs), -1)
        out[f"cbfpy_{backend}_compared"] = int(both.sum())
        out[f"cbfpy_{backend}_max_abs_diff"] = float(
            np.max(np.abs(u_theirs - np.asarray(res.u))[both], initial=0.0))
    seconds = _timed_together(solvers, z, u_nom, repeats=repeats)
    t_ours = seconds.pop("calm_jax")
    out["calm_jax_solves_per_s"] = batch / t_ours
    out["calm_jax_cone_solves_per_s"] = batch / seconds.pop("calm_jax_cone")
    for backend, t in seconds.items():
        out[f"cbfpy_{backend}_solves_per_s"] = batch / t
        out[f"speedup_vs_{backend}"] = t / t_ours
    return out


def bench_tables(name: str, world, cell: float = 0.5, n_pairs: int = 64) -> dict:
    """Lipschitz table build: first call (compile + run) and a second (run) in seconds, the
    table's size and the process's peak memory."""
    from calm_jax.model.lipschitz import build_tables, grid_shape

    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        tab = jax.block_until_ready(build_tables(jax.random.key(0), world, cell, n_pairs))
        times.append(time.perf_counter() - t0)
    nx, ny = grid_shape(world, cell)
    return {"world": name, "cells": f"{nx}x{ny}", "obstacles": world.n_obstacles,
            "n_pairs": n_pairs, "first_s": times[0], "warm_s": times[1],
            "table_mib": tab.slopes.nbytes / 2**20, "peak_rss_mib": peak_rss_mib()}


def wide_world():
    """The Gap world's obstacles in a 50 m x 50 m workspace: a 100 x 100-cell grid."""
    from calm_jax.worlds.builders import gap_world, make_world

    g = jax.device_get(gap_world())
    return make_world(g.centers, g.radii, g.beacons, (-10.0, -25.0), (40.0, 25.0), g.start,
                      g.goal, g.route)


def table_worlds() -> list[tuple[str, object]]:
    """The worlds whose table build ``--tables`` times, as (name, world)."""
    from calm_jax.worlds.builders import gap_world

    return [("gap", gap_world()), ("100x100", wide_world())]
