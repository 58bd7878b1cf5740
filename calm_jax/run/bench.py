"""``calm-jax-bench``: throughput of the jitted batched rollout and of the filter alone.

Compile seconds are timed separately (``lower().compile()``; for each rollout row after JAX's
caches are cleared: its trace, lowering and XLA compile, cold; the filter alone compiles once
per shape); run seconds are medians over repeats after ``block_until_ready`` (a call shorter
than ``MIN_SAMPLE_S`` is repeated back to back within a sample). Peak memory is the process's
peak resident set size (``--profile`` compiles its rollouts again after every row is timed, so
it enters no row's figure).
"""

from __future__ import annotations

import argparse
import functools
import itertools
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax.config import schema
from calm_jax.core.sharding import per_device, shard_runs, stack_params
from calm_jax.io.files import check_output_dir, write_json
from calm_jax.model.filter.qp import safety_filter
from calm_jax.run import engine, profiling, runtime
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


def _rollout_program(world: str, robot: str, batch: int, steps: int, dynamics: str):
    """The batched rollout of one robot variant and dynamics in one world, compiled with
    whatever JAX has cached; -> ``(compiled, args, n_steps, compile seconds)``."""
    cfg = schema.replace(schema.Config(), **{"world.name": world, "robot.name": robot,
                                   "dynamics.name": dynamics, "sim.horizon": steps * 0.02})
    g = engine.seed_group(cfg, batch)
    args = (g.worlds, g.tables, stack_params(g.params))
    t0 = time.perf_counter()
    compiled = batch_rollout(g.static).lower(*args).compile()
    return compiled, args, g.static.n_steps, time.perf_counter() - t0


def bench_rollout(world: str, robot: str, batch: int, steps: int, repeats: int,
                  dynamics: str = "single_integrator") -> dict:
    """Robot-steps per second of one robot variant and dynamics in one world at one batch
    size. Compile seconds are those of ``lower().compile()`` with whatever JAX has cached
    (:func:`main` clears its caches first)."""
    compiled, args, n_steps, compile_s = _rollout_program(world, robot, batch, steps, dynamics)
    run_s = _timed(compiled, *args, repeats=repeats)
    return {"world": world, "robot": robot, "dynamics": dynamics, "batch": batch,
            "steps": n_steps, "compile_s": compile_s, "run_s": run_s,
            "robot_steps_per_s": batch * n_steps / run_s, "peak_rss_mib": peak_rss_mib()}


def profile_rows(rows: list) -> None:
    """Add each row's ``profile`` (:func:`calm_jax.run.profiling.profile` of one call) to the rows
    (from :func:`bench_rollout`) of at most :data:`PROFILE_MAX_ROBOT_STEPS`, printing each.
    Each rollout is compiled again here, after every row is timed, so that no row's peak
    memory includes the profiler's or a held program's. A profile that fails is reported in
    the row (``profile_error``), not raised."""
    for row in rows:
        name = f"{row['dynamics']} {row['world']} {row['robot']} batch {row['batch']}"
        if row["batch"] * row["steps"] > PROFILE_MAX_ROBOT_STEPS:
            print(f"{name}: not profiled (batch x steps above {PROFILE_MAX_ROBOT_STEPS}: the "
                  "trace would not fit in memory)")
            continue
        try:
            compiled, args, _, _ = _rollout_program(row["world"], row["robot"], row["batch"],
                                                    row["steps"], row["dynamics"])
            row["profile"] = profiling.profile(compiled, args)
        except Exception as e:  # (the timed figures are kept whatever the profiler does)
            row["profile_error"] = f"{type(e).__name__}: {e}"
            print(f"{name}: profile failed: {row['profile_error']}")
            continue
        print(f"{name}:")
        _print_profile(row["profile"])


def _print_profile(prof: dict, top: int = 6) -> None:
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


def _solve(u, g, cc, bb=None):  # b = None: the exact half-plane QP (b known to be zero)
    return safety_filter(u, g, cc, 1.0, bb)  # the rollout's default working set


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
            shape = tuple((x.shape, x.dtype) for x in args)
            if shape not in programs:
                fn = jax.jit(per_device(jax.vmap(_solve), batch, (True,) * n_args))
                t0 = time.perf_counter()
                programs[shape] = fn.lower(*args).compile()
                out[f"{prefix}{name}_compile_s"] = time.perf_counter() - t0
            calls[prefix] = functools.partial(programs[shape], *args)
            out[f"{prefix}{name}_mean_rounds"] = float(jnp.mean(calls[prefix]().rounds))
        seconds = _timed_together(calls, repeats=repeats)
        for prefix, t in seconds.items():
            out[f"{prefix}{name}_solves_per_s"] = batch / t
        if k > PAD_BASE:
            out[f"padded_{name}_cost_ratio"] = seconds["padded_"] / seconds["base_"]
    return out


CBFPY_BACKENDS = ("qpax", "elastiqp")


def bench_cbfpy(batch: int, repeats: int, k: int = 2) -> dict | None:
    """The same half-plane filter (K rows ``G u >= -h(z)``, box ``|u_i| <= 1``, b = 0) solved
    by cbfpy (a registry JAX CBF library) with each of its QP backends (qpax; elastiqp, its
    fastest) and by ours, in one run, on the same ``batch`` states; None if cbfpy is not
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
    res = ours(z, u_nom)
    out = {"K": k, "batch": batch}
    solvers = {"calm_jax": lambda a, b: ours(a, b).u}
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


def _wide_world():
    """The Gap world's obstacles in a 50 m x 50 m workspace: a 100 x 100-cell grid."""
    from calm_jax.worlds.world import gap_world, make_world

    g = jax.device_get(gap_world())
    return make_world(g.centers, g.radii, g.beacons, (-10.0, -25.0), (40.0, 25.0), g.start,
                      g.goal, g.route)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="calm-jax-bench", description=__doc__)
    ap.add_argument("--batches", default="1,64,1024,8192")
    ap.add_argument("--robots", default="r0,r1,r2")
    ap.add_argument("--worlds", default="gap")
    ap.add_argument("--dynamics", default="single_integrator",
                    help="comma-separated dynamics names (conf/dynamics/)")
    ap.add_argument("--steps", type=int, default=250, help="horizon in steps per run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--filter-k", default="2,8,30", help="K values for the filter-alone mode")
    ap.add_argument("--filter-batch", type=int, default=1024)
    ap.add_argument("--tables", action="store_true", help="also time the Lipschitz table build")
    ap.add_argument("--compare", action="store_true",
                    help="also time cbfpy (qpax and elastiqp backends, if installed) on the "
                         "same half-plane filters, K as --filter-k")
    ap.add_argument("--profile", action="store_true",
                    help="also profile one call of each rollout of at most 2^19 robot-steps "
                         "(jax.profiler): each part of the step's share of the kernel time, and "
                         "the costliest kernels")
    ap.add_argument("--json", default=None, help="write all figures to this JSON file")
    a = ap.parse_args(argv)
    if a.json:
        check_output_dir(Path(a.json).parent, "calm-jax-bench")
    runtime.enable_host_devices()  # (no compilation cache: compile times are measured)
    rows, frows, trows = [], [], []
    if a.tables:
        from calm_jax.worlds.world import gap_world

        print(f"{'tables':<10}{'cells':>9}{'K':>4}{'first s':>9}{'warm s':>8}{'MiB':>8}"
              f"{'peak MiB':>10}")
        for name, w in (("gap", gap_world()), ("100x100", _wide_world())):
            t = bench_tables(name, w)
            trows.append(t)
            print(f"{name:<10}{t['cells']:>9}{t['obstacles']:>4}{t['first_s']:>9.2f}"
                  f"{t['warm_s']:>8.2f}{t['table_mib']:>8.1f}{t['peak_rss_mib']:>10.0f}",
                  flush=True)
    print(f"{'dynamics':<19}{'world':<10}{'robot':<6}{'batch':>7}{'compile s':>11}{'run s':>9}"
          f"{'M steps/s':>11}{'peak MiB':>10}")
    for dyn, world, robot in itertools.product(a.dynamics.split(","), a.worlds.split(","),
                                               a.robots.split(",")):
        for batch in (int(b) for b in a.batches.split(",")):
            jax.clear_caches()  # each row's compile cold (rows may share a program)
            r = bench_rollout(world, robot, batch, a.steps, a.repeats, dyn)
            rows.append(r)
            print(f"{dyn:<19}{world:<10}{robot:<6}{batch:>7}{r['compile_s']:>11.2f}"
                  f"{r['run_s']:>9.3f}{r['robot_steps_per_s'] / 1e6:>11.3f}"
                  f"{r['peak_rss_mib']:>10.0f}", flush=True)
    if a.profile:
        print("\nprofiles (one call each; shares of the kernel time summed over the devices):")
        profile_rows(rows)
    if a.filter_k:
        print(f"\nfilter alone, batch {a.filter_batch}, working set 4, split over "
              f"{jax.device_count()} device(s) as the rollout's batch:")
        print(f"{'K':>4}{'b=0 M solves/s':>16}{'b>0 M solves/s':>16}"
              f"   K = {PAD_BASE} padded to K, cost / K = {PAD_BASE}'s: b=0, b>0")
        filters = {}  # (each shape's filter compiled once)
        for k in (int(x) for x in a.filter_k.split(",")):
            f = bench_filter(k, a.filter_batch, a.repeats, filters)
            frows.append(f)
            padded = "".join(f"{f[f'padded_{n}_cost_ratio']:>9.2f}"
                             for n in ("b0", "b_pos") if f"padded_{n}_cost_ratio" in f)
            print(f"{k:>4}{f['b0_solves_per_s'] / 1e6:>16.3f}"
                  f"{f['b_pos_solves_per_s'] / 1e6:>16.3f}{padded}", flush=True)
    crows = []
    if a.compare:
        for k in (int(x) for x in (a.filter_k or "2,8,30").split(",")):
            crow = bench_cbfpy(a.filter_batch, a.repeats, k)
            if crow is None:
                print("\ncompare: cbfpy is not installed (pip install cbfpy 'elastiqp[jax]'); "
                      "skipped")
                break
            crows.append(crow)
            line = [f"K = {k}, b = 0, batch {a.filter_batch}: calm_jax "
                    f"{crow['calm_jax_solves_per_s'] / 1e6:.3f} M solves/s"]
            for backend in CBFPY_BACKENDS:
                if f"speedup_vs_{backend}" in crow:
                    line.append(f"cbfpy+{backend} {crow[f'cbfpy_{backend}_solves_per_s'] / 1e6:.4f}"
                                f" M ({crow[f'speedup_vs_{backend}']:.1f}x; max |du| "
                                f"{crow[f'cbfpy_{backend}_max_abs_diff']:.1e} over "
                                f"{crow[f'cbfpy_{backend}_compared']})")
                else:
                    line.append(f"cbfpy+{backend} failed: {crow[f'cbfpy_{backend}_error']}")
            print(("\n" if k == 2 else "") + "; ".join(line), flush=True)
    if a.json:
        write_json(a.json, {
            "machine": {"platform": platform.platform(), "processor": platform.processor(),
                        "cpu_count": __import__("os").cpu_count(), "python": sys.version},
            "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "rollout": rows, "filter": frows,
            "tables": trows, "compare": crows})


if __name__ == "__main__":
    main()
