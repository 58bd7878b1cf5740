"""Seed studies: robots x random cluttered worlds x noise seeds, thousands of runs in chunks.

Its command line is ``calm-jax-study`` (:mod:`calm_jax.cli.study`).

Runs are enumerated world-major (world i = seed ``study.world_seed + i`` of
:func:`calm_jax.worlds.builders.random_cluttered_world`), then noise seed (``study.seed + i *
seeds_per_world + s``, shared by the robots: common random numbers), then robot; the first
``study.n`` of them run. Worlds are processed in chunks of ``study.chunk_worlds``: build the
chunk's worlds (host, planner included) and their Lipschitz tables (one jitted ``lax.map`` of
:func:`calm_jax.model.lipschitz.build_tables_on_grid` over the stacked worlds, compiled with
:func:`~calm_jax.model.lipschitz.table_compiler_options`, ``study.table_batch`` worlds per vmap),
run all the chunk's runs as ONE call through :meth:`calm_jax.run.engine.Engine.run_batch` (every
chunk has the same shapes, so it compiles once), keep the per-run metrics
(:func:`calm_jax.run.report.run_metrics`) and drop the tables. Memory is therefore bounded by one
chunk: ``chunk_worlds * nx * ny * S * n_pairs * K * 3J`` floats of tables plus the rollout of
``chunk_worlds * seeds_per_world * len(robots)`` runs.

Each chunk is a shard (:mod:`calm_jax.run.shards`): with an output folder its rows are kept on
disk as soon as it is done, so a rerun of the same study resumes where it stopped, and
``study.launcher=submitit_local|submitit_slurm`` runs the missing shards as a submitit job
array. The rows are merged in shard order, so ``runs.csv`` is the same however the study ran.

Outputs (atomic): ``runs.csv`` (one row per run), ``summary.json`` (per robot: goal and
collision rates with exact 95% intervals, means with 95% intervals of every metric; paired
comparisons of the robots; timing and peak memory) and ``study.png`` (distributions of c_eff,
time to goal and min true h per robot, and the goal rate against the world's narrowest
opening). Progress (runs done, runs/s, ETA)
goes to stderr.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import importlib.util
import io
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax.config import schema
from calm_jax.config.lower import run_params, static_for, window_for
from calm_jax.config.validate import validate
from calm_jax.core import tree
from calm_jax.core.constants import ROBOT_NAMES
from calm_jax.dynamics import SINGLE_INTEGRATOR, Dynamics
from calm_jax.io import plots
from calm_jax.io.files import RUNS_FILE, SUMMARY_FILE, write_atomic, write_json
from calm_jax.model.lipschitz import (
    LipschitzTables,
    build_tables_on_grid,
    grid_shape,
    table_compiler_options,
)
from calm_jax.run import report, runtime, stats
from calm_jax.run.engine import Engine, compile_count
from calm_jax.run.runtime import peak_rss_mib
from calm_jax.run.shards import LAUNCHERS, ShardStore, study_key, submit
from calm_jax.worlds.builders import random_cluttered_world, random_world_problems
from calm_jax.worlds.world import World, narrowest_opening

CSV_FILE, FIGURE_FILE = RUNS_FILE, "study.png"
ID_COLUMNS = ("world_seed", "robot", "noise_seed", "narrowest_opening")
EXTRA_COLUMNS = ("status", "certificate", "final_progress", "mean_margin")
COLUMNS = ID_COLUMNS + report.METRIC_KEYS + EXTRA_COLUMNS
"""Columns of runs.csv (status: '|'-joined status names of calm_jax.model.status.NAMES, or timeout;
certificate: '|'-joined names of the failed preconditions, empty when certified)."""


@dataclasses.dataclass(frozen=True)
class Run:
    """One run of a study: its world (index in the study, seed), noise seed and robot."""

    world: int
    world_seed: int
    noise_seed: int
    robot: str


def study_runs(sc: schema.StudyConf) -> list[Run]:
    """The first ``sc.n`` runs, world-major, then noise seed, then robot."""
    per_world = sc.seeds_per_world * len(sc.robots)
    out = []
    for i in range(-(-sc.n // per_world)):
        for s in range(sc.seeds_per_world):
            for r in sc.robots:
                out.append(Run(i, sc.world_seed + i, sc.seed + i * sc.seeds_per_world + s, r))
    return out[:sc.n]


@functools.cache
def _table_builder(lo: tuple, hi: tuple, dtype: str, cell: float, n_pairs: int,
                   certified: bool, n_global_pairs: int, batch: int, dyn: Dynamics):
    """jit(lax.map(build_tables_on_grid)) over stacked worlds sharing the workspace lo..hi (static:
    the grid is sized from them on the host), compiled with the table build's options."""
    lo_a, hi_a = np.asarray(lo, dtype), np.asarray(hi, dtype)

    def one(args):
        key, world = args
        world = dataclasses.replace(world, lo=lo_a, hi=hi_a)
        nx, ny = grid_shape(world, cell)
        return build_tables_on_grid(key, world, np.asarray(cell, dtype), nx=nx, ny=ny,
                                    n_pairs=n_pairs, n_global_pairs=n_global_pairs,
                                    certified=certified, dyn=dyn)

    return jax.jit(lambda keys, worlds: jax.lax.map(one, (keys, worlds), batch_size=batch),
                   compiler_options=table_compiler_options())


def build_tables_batched(table_seeds, worlds: World, cell: float, n_pairs: int, *,
                         certified: bool = True, n_global_pairs: int = 20000,
                         batch: int = 2, dyn: Dynamics = SINGLE_INTEGRATOR) -> LipschitzTables:
    """Lipschitz tables of W stacked worlds (one workspace) in one jitted call; table_seeds
    (W,) keys each world's sampling as ``build_tables(jax.random.key(seed), ...)`` does.
    ``batch`` worlds are vmapped at once (the rest of the stack is a lax.map, bounding the
    build's memory). -> LipschitzTables stacked (W, ...)."""
    lo, hi = np.asarray(worlds.lo), np.asarray(worlds.hi)
    if not (np.all(lo == lo[0]) and np.all(hi == hi[0])):
        raise ValueError("build_tables_batched: the worlds must share one workspace lo..hi")
    fn = _table_builder(tuple(lo[0].tolist()), tuple(hi[0].tolist()), str(lo.dtype),
                        float(cell), int(n_pairs), bool(certified), int(n_global_pairs),
                        int(batch), dyn)
    keys = jax.vmap(jax.random.key)(jnp.asarray(np.asarray(table_seeds), jnp.uint32))
    return fn(keys, worlds)


def _check_study(sc: schema.StudyConf, out: str | Path | None) -> None:
    p = []
    for name, lo in (("n", 1), ("seeds_per_world", 1), ("chunk_worlds", 1), ("table_batch", 1),
                     ("n_global_pairs", 1), ("n_obstacles", 2), ("workers", 1)):
        v = getattr(sc, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            p.append(f"study.{name} = {v!r}: must be an integer >= {lo}")
    bad = [r for r in sc.robots if r not in ROBOT_NAMES]
    if not sc.robots or bad:
        p.append(f"study.robots = {list(sc.robots)!r}: a non-empty list of {list(ROBOT_NAMES)}")
    if not (isinstance(sc.min_opening, (int, float)) and math.isfinite(sc.min_opening)):
        p.append(f"study.min_opening = {sc.min_opening!r}: must be a finite number")
    elif not p:  # settings for which no random world exists, whatever its seed
        p += [f"study.{q}" for q in random_world_problems(sc.min_opening, sc.n_obstacles)]
    if sc.launcher not in LAUNCHERS:
        p.append(f"study.launcher = {sc.launcher!r}: must be one of {list(LAUNCHERS)}")
    elif sc.launcher != "local" and importlib.util.find_spec("submitit") is None:
        p.append(f"study.launcher = {sc.launcher!r}: needs the slurm extra: "
                 "pip install 'calm-jax[slurm]'")
    elif sc.launcher != "local" and out is None:
        p.append(f"study.launcher = {sc.launcher!r}: needs an output folder the shards' jobs "
                 "can write to (study.out, or calm-jax-study's run folder)")
    if not isinstance(sc.submitit, Mapping):
        p.append(f"study.submitit = {sc.submitit!r}: must be a mapping of submitit parameters")
    if p:
        raise schema.ConfigError(p)


def _fmt_s(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else \
        f"{s // 60}m{s % 60:02d}s"


def _progress_line(done: int, total: int, el: float, t: dict) -> str:
    rate = done / el
    return (f"study: runs {done}/{total} ({100 * done / total:.1f}%), {rate:.1f} runs/s, "
            f"ETA {_fmt_s((total - done) / rate)} [worlds {t['worlds_s']:.0f} s, tables "
            f"{t['tables_s']:.0f} s, rollouts {t['rollouts_s']:.0f} s; "
            f"peak RSS {peak_rss_mib():.0f} MiB]")


@dataclasses.dataclass
class _Plan:
    """What every chunk of a study shares: the robots' validated configs, the runs, the static
    signature and the chunk sizes."""

    sc: schema.StudyConf
    base: schema.Config
    robot_cfgs: dict[str, schema.Config]
    runs: list[Run]
    static: object
    chunk_worlds: int

    @property
    def n_worlds(self) -> int:
        return self.runs[-1].world + 1

    @property
    def chunk_runs(self) -> int:
        return self.chunk_worlds * self.sc.seeds_per_world * len(self.sc.robots)

    @property
    def n_shards(self) -> int:
        return -(-self.n_worlds // self.chunk_worlds)


def _plan(cfg: schema.Config, sc: schema.StudyConf) -> _Plan:
    base = schema.replace(cfg, **{"world.name": "random", "world.table_seed": sc.world_seed,
                                  "study": None})
    robot_cfgs = {r: validate(schema.replace(base, **{"robot.name": r})) for r in sc.robots}
    runs = study_runs(sc)
    static = static_for(base, window_for(list(robot_cfgs.values()), base.world.cell))
    return _Plan(sc, base, robot_cfgs, runs, static, min(sc.chunk_worlds, runs[-1].world + 1))


def _chunk_worlds(plan: _Plan, ids: list[int]) -> tuple[dict, dict, dict]:
    """The random worlds of a chunk: -> ({world index: World}, {index: narrowest opening},
    {world seed: why no world was built})."""
    sc = plan.sc
    worlds, narrow, failed = {}, {}, {}
    for i in ids:
        try:
            w = random_cluttered_world(sc.world_seed + i, min_opening=sc.min_opening,
                                       n_obstacles=sc.n_obstacles)
            worlds[i], narrow[i] = w, narrowest_opening(w)
        except ValueError as e:  # no valid world for this seed: its runs are reported
            failed[sc.world_seed + i] = str(e)
    return worlds, narrow, failed


def _chunk_metrics(engine: Engine, plan: _Plan, worlds: dict, live: list[Run],
                   timing: dict) -> dict[Run, dict]:
    """Tables of the chunk's worlds (one batched build; the stack padded to the chunk size:
    same shapes, no recompile) and its live runs through the engine; -> metrics per run."""
    sc, wc = plan.sc, plan.base.world
    t0 = time.perf_counter()
    order = list(worlds)
    slot = {i: k for k, i in enumerate(order)}
    pad = plan.chunk_worlds - len(order)
    stacked = tree.stack([worlds[i] for i in order] + [worlds[order[-1]]] * pad)
    seeds = [sc.world_seed + i for i in order] + [sc.world_seed + order[-1]] * pad
    tables = jax.block_until_ready(build_tables_batched(
        seeds, stacked, wc.cell, wc.n_pairs, certified=wc.certified,
        n_global_pairs=sc.n_global_pairs, batch=sc.table_batch, dyn=plan.static.dynamics))
    t1 = time.perf_counter()
    timing["tables_s"] += t1 - t0
    params = [run_params(plan.robot_cfgs[r.robot], r.noise_seed, slot[r.world]) for r in live]
    rows, _ = engine.run_batch(stacked, tables, params, plan.static, chunk=plan.chunk_runs)
    timing["rollouts_s"] += time.perf_counter() - t1
    return dict(zip(live, rows, strict=True))


def _row(r: Run, narrow: dict, metrics: dict | None) -> dict:
    """runs.csv's row of one run (its metrics None when its world failed)."""
    row = {"world_seed": r.world_seed, "robot": r.robot, "noise_seed": r.noise_seed,
           "narrowest_opening": narrow.get(r.world)}
    keys = report.METRIC_KEYS + EXTRA_COLUMNS
    if metrics is None:
        return row | {k: None for k in keys} | {"status": ["world_failed"]}
    return row | {k: metrics[k] for k in keys}


def shard_result(engine: Engine, plan: _Plan, i: int) -> dict:
    """Shard i of a study (its chunk of worlds): -> {"rows": runs.csv's rows, "failed": {world
    seed: why no world was built}, "timing": its worlds / tables / rollouts seconds}."""
    ids = list(range(i * plan.chunk_worlds, min((i + 1) * plan.chunk_worlds, plan.n_worlds)))
    timing = {"worlds_s": 0.0, "tables_s": 0.0, "rollouts_s": 0.0}
    t0 = time.perf_counter()
    worlds, narrow, why = _chunk_worlds(plan, ids)
    timing["worlds_s"] = time.perf_counter() - t0
    chunk = [r for r in plan.runs if r.world in ids]
    live = [r for r in chunk if r.world in worlds]
    metrics = _chunk_metrics(engine, plan, worlds, live, timing) if live else {}
    return {"rows": [_row(r, narrow, metrics.get(r)) for r in chunk],
            "failed": {str(k): v for k, v in why.items()}, "timing": timing}


def run_shard(cfg: schema.Config, sc: schema.StudyConf, out: str, i: int) -> None:
    """Compute and store shard i of a study (a submitit job's task, in a fresh process)."""
    runtime.setup_process()
    plan = _plan(cfg, sc)
    _store(plan, out).save(i, shard_result(Engine(), plan, i))


def _parts(results) -> dict[str, float]:
    """The worlds / tables / rollouts seconds summed over shard results."""
    results = list(results)
    return {k: sum(r["timing"][k] for r in results) for k in ("worlds_s", "tables_s",
                                                                "rollouts_s")}


def _store(plan: _Plan, out) -> ShardStore:
    return ShardStore(Path(out), study_key(plan.base, plan.sc))


def run_study(cfg: schema.Config, sc: schema.StudyConf | None = None, *,
              progress: Callable[[str], None] | None = None,
              engine: Engine | None = None, out: str | Path | None = None) -> dict:
    """Run a seed study; -> {"rows": [per-run dict with COLUMNS], "summary": dict}.

    ``cfg`` is the base config (perception, supervisor, sim, robot gains, world cell / n_pairs /
    certified); ``sc`` defaults to ``cfg.study``. Invalid input raises ConfigError before any
    compilation. With ``out``, every shard's rows are stored under ``out/shards`` as it
    finishes and a shard stored by an earlier run of the same study (and code) is loaded, not
    recomputed (:mod:`calm_jax.run.shards`); ``runs.csv`` and ``summary.json`` are left to
    :func:`write_study`."""
    say = progress or runtime.default_progress
    sc = cfg.study if sc is None else sc
    if sc is None:
        raise schema.ConfigError(["study = None: no study configured (use +study=seeds)"])
    _check_study(sc, out)
    engine = engine or Engine()
    t_start = time.perf_counter()
    plan = _plan(cfg, sc)
    say(f"study: {len(plan.runs)} runs = {plan.n_worlds} random worlds x {sc.seeds_per_world} "
        f"seeds x {len(sc.robots)} robots ({', '.join(sc.robots)}), horizon "
        f"{plan.base.sim.horizon} s, {plan.chunk_worlds} worlds ({plan.chunk_runs} runs) per "
        f"shard, {plan.n_shards} shard(s), n_pairs {plan.base.world.n_pairs}")
    store = _store(plan, out) if out is not None else None
    results = {}
    if store is not None:
        results = {i: r for i in range(plan.n_shards) if (r := store.load(i)) is not None}
        if results:
            say(f"study: {len(results)} of {plan.n_shards} shard(s) done by an earlier run "
                f"({Path(out) / 'shards'}); computing the other {plan.n_shards - len(results)}")
    missing = [i for i in range(plan.n_shards) if i not in results]
    if sc.launcher != "local" and missing:
        submit(missing, functools.partial(run_shard, cfg, sc, str(out)), sc,
               Path(out) / "submitit", say)
        for i in missing:
            results[i] = store.load(i)
            if results[i] is None:
                raise RuntimeError(f"study: shard {i} finished on submitit but left no valid "
                                   f"file at {store.path(i)}")
    else:
        t_loop, before = time.perf_counter(), sum(len(r["rows"]) for r in results.values())
        for n, i in enumerate(missing, 1):
            results[i] = shard_result(engine, plan, i)
            if store is not None:
                store.save(i, results[i])
            done = [results[j] for j in missing[:n]]
            say(_progress_line(before + sum(len(r["rows"]) for r in done), len(plan.runs),
                               time.perf_counter() - t_loop, _parts(done)))
    rows = [row for i in range(plan.n_shards) for row in results[i]["rows"]]
    failed = {k: v for i in range(plan.n_shards) for k, v in results[i]["failed"].items()}
    wall = time.perf_counter() - t_start
    timing = {"wall_s": wall} | _parts(results.values()) | {
        "runs_per_s": len(plan.runs) / wall, "peak_rss_mib": peak_rss_mib(),
        "compiles": compile_count(), "backend": jax.default_backend(),
        "shards": plan.n_shards,
        "shards_computed_here": len(missing) if sc.launcher == "local" else 0}
    summary = summarize(rows, sc, plan.base, timing)
    summary["failed_reasons"] = dict(list(failed.items())[:10])
    return {"rows": rows, "summary": summary}


RATES = {"reached_goal": lambda r: r["reached_goal"], "collided": lambda r: r["collided"],
         "certified": lambda r: r["certified"],
         "certified_and_collided": lambda r: r["certified"] and r["collided"],
         "deadlocked": lambda r: "deadlocked" in r["status"],
         "timeout": lambda r: "timeout" in r["status"]}
"""The per-robot rates of a study's summary."""
SAFETY_RATES = ("collided", "certified_and_collided")
"""Rates a safety claim quotes: they also get the exact one-sided upper bound (``upper95``)."""
PAIRED_METRICS = ("c_eff", "t_goal", "reached_goal")
"""Metrics compared between robots on the same worlds and noise seeds (``paired``)."""


def _rate(k: int, n: int, safety: bool) -> dict:
    out = {"count": k, "rate": k / n if n else None, "ci95": stats.rate_interval(k, n),
           "method": stats.METHODS["rate"]}
    if safety:
        out |= {"upper95": stats.rate_upper_bound(k, n), "upper_method": stats.METHODS["upper"]}
    return out


def paired_comparisons(rows: list[dict], robots: list[str]) -> dict:
    """Every robot against the first (the baseline) on the runs they share, matched by
    (world seed, noise seed), intervals by a bootstrap over worlds:
    ``{"r2-r0": {metric: stats.paired_difference}}`` for
    :data:`PAIRED_METRICS` (``reached_goal`` as 0 / 1; ``t_goal`` over the pairs where both
    reached the goal)."""
    by = {(r["robot"], r["world_seed"], r["noise_seed"]): r for r in rows
          if r["status"] != ["world_failed"]}
    base, out = robots[0], {}

    def values(rb, keys, metric):
        return [np.nan if by[(rb, *k)][metric] is None else float(by[(rb, *k)][metric])
                for k in keys]

    for robot in robots[1:]:
        keys = [(w, s) for (rb, w, s) in by if rb == robot and (base, w, s) in by]
        worlds = [w for w, _ in keys]
        out[f"{robot}-{base}"] = {m: stats.paired_difference(values(robot, keys, m),
                                                             values(base, keys, m), worlds)
                                  for m in PAIRED_METRICS}
    return out


def summarize(rows: list[dict], sc: schema.StudyConf, base: schema.Config, timing: dict) -> dict:
    """Per robot: the :data:`RATES` with exact intervals (and upper bounds for
    :data:`SAFETY_RATES`), the mean of every metric with a bootstrap interval over worlds
    (report.seed_summary); the paired comparisons of the robots (:func:`paired_comparisons`);
    the study's settings. Each figure names its method (:mod:`calm_jax.run.stats`)."""
    per_robot = {}
    for robot in sc.robots:
        rr = [r for r in rows if r["robot"] == robot and r["status"] != ["world_failed"]]
        n = len(rr)
        entry = {"runs": n}
        for name, hit in RATES.items():
            entry[name] = _rate(sum(1 for r in rr if hit(r)), n, name in SAFETY_RATES)
        entry["metrics"] = report.seed_summary(rr, [r["world_seed"] for r in rr]) if n else {}
        per_robot[robot] = entry
    narrow = [r["narrowest_opening"] for r in rows if r["narrowest_opening"] is not None]
    return {
        "robots": per_robot,
        "paired": paired_comparisons(rows, list(sc.robots)),
        "runs": len(rows),
        "worlds": len({r["world_seed"] for r in rows}),
        "failed_worlds": sorted({r["world_seed"] for r in rows
                                 if r["status"] == ["world_failed"]}),
        "narrowest_opening": {"min": min(narrow), "mean": float(np.mean(narrow)),
                              "max": max(narrow)} if narrow else None,
        "study": dataclasses.asdict(sc),
        "base": {"perception": dataclasses.asdict(base.perception),
                 "supervisor": dataclasses.asdict(base.supervisor),
                 "sim": dataclasses.asdict(base.sim), "robot": dataclasses.asdict(base.robot),
                 "world": {k: getattr(base.world, k) for k in ("cell", "n_pairs", "certified")}},
        "timing": timing,
    }


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, list):
        return "|".join(v)
    if isinstance(v, float):
        return repr(v)
    return v


def write_study(result: dict, out: str | Path, *, figure: bool = True) -> dict[str, Path]:
    """Write runs.csv, summary.json and (optionally) study.png atomically under out."""
    out = Path(out)
    buf = io.StringIO()
    wr = csv.writer(buf)
    wr.writerow(COLUMNS)
    for r in result["rows"]:
        wr.writerow([_csv_value(r[k]) for k in COLUMNS])
    paths = {"csv": write_atomic(out / CSV_FILE, buf.getvalue().encode()),
             "summary": write_json(out / SUMMARY_FILE, result["summary"])}
    if figure:
        paths["figure"] = plots.fig_study(result["rows"], out / FIGURE_FILE)
    return paths
