"""Many configs -> one batched parameter pytree -> one rollout per static group -> per-job
results.

Jobs are validated first (a bad job gets its error; the others still run), expanded along their
seed axis, grouped by :func:`calm_jax.config.lower.group_key`, and each group runs as ONE
jit-compiled vmapped rollout (in fixed-size chunks when large). Each job's world is built once,
by validation, and carried forward; the Lipschitz tables are built once per distinct world and
padded to the group's common shape.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from calm_jax.config import schema
from calm_jax.config.lower import group_key, run_params, static_for, window_for
from calm_jax.config.validate import validate_job
from calm_jax.core import tree
from calm_jax.core.sharding import stack_params
from calm_jax.dynamics import Dynamics
from calm_jax.model.lipschitz import LipschitzTables, build_tables
from calm_jax.run.report import job_metrics, run_metrics
from calm_jax.sim.params import RunParams, Static
from calm_jax.sim.rollout import TRACES, batch_rollout
from calm_jax.worlds.builders import pad_world
from calm_jax.worlds.world import World

MAX_CHUNK = 4096
"""Runs per compiled call; larger groups run in chunks of this size (padded, no recompile)."""
MIN_CHUNK = 8
"""Fewest runs per compiled call: a one-job run and every sweep of up to this many runs share
one program (and its persistent-cache entry); a run alone costs about as much as 8 side by
side next to the compile (docs/design.md, "Performance choices")."""
REUSE_FACTOR = 8
"""A batch is padded up to a size already compiled for its signature when that is at most this
many times its own padded size (a sweeper's last, smaller batch of trials: no recompile)."""
TABLE_CACHE_SIZE = 64
"""Padded worlds and tables an engine keeps between calls (tuning loops rerun the same worlds)."""


@dataclasses.dataclass
class JobResult:
    """One job's outcome: ``metrics`` (dict; per-seed rows under "seeds" when seeds > 1),
    ``records`` (per-step arrays when sim.record or sim.animate, else None; a list per seed
    when seeds > 1), ``world`` (the job's unpadded world) or ``error`` (a ConfigError)."""

    metrics: dict | None = None
    records: dict | list | None = None
    error: Exception | None = None
    world: World | None = None


@dataclasses.dataclass(frozen=True)
class Job:
    """A validated job: its config and the (unpadded) world validation built for it."""

    index: int
    cfg: schema.Config
    world: World


@dataclasses.dataclass
class Group:
    """Everything one compiled call needs: stacked worlds and tables, per-run parameters,
    the static signature, and which (job index, seed) each run belongs to."""

    worlds: World
    tables: Any
    params: list[RunParams]
    static: Static
    runs: list[tuple[int, int]]


def compile_count() -> int:
    """How many times the batched rollout has been traced (= compiled) in this process."""
    return TRACES["batch_rollout"]


def job_key(cfg) -> str:
    """A job's identity: its resolved config (not its position in a sweep)."""
    return json.dumps(dataclasses.asdict(schema.to_config(cfg)), sort_keys=True, default=str)


def _world_key(wc: schema.WorldConf) -> tuple:
    """Hashable identity of a world config (lists become tuples)."""
    return tuple(sorted((k, tuple(v) if isinstance(v, list) else v)
                        for k, v in dataclasses.asdict(wc).items()))


def _pad_grid(tables: LipschitzTables, nx: int, ny: int) -> LipschitzTables:
    s = tables.slopes
    pad = [(0, nx - s.shape[0]), (0, ny - s.shape[1])] + [(0, 0)] * (s.ndim - 2)
    return tables.replace(slopes=np.pad(np.asarray(s), pad))


def validated_jobs(cfgs: list[Any]) -> list[Job]:
    """Validate configs (Config or DictConfig) into jobs; raises the first ConfigError."""
    return [Job(j, *validate_job(schema.to_config(c))) for j, c in enumerate(cfgs)]


def group_jobs(cfgs: list[Any]) -> tuple[dict[tuple, list[Job]], dict[int, JobResult]]:
    """Validate jobs (Config or DictConfig) and group the valid ones by
    :func:`calm_jax.config.lower.group_key`; -> (groups, {index: JobResult(error=...)} of the
    others)."""
    groups: dict[tuple, list[Job]] = {}
    invalid: dict[int, JobResult] = {}
    for j, raw in enumerate(cfgs):
        try:
            cfg, world = validate_job(schema.to_config(raw))
        except (schema.ConfigError, ValueError, TypeError) as e:
            invalid[j] = JobResult(error=e if isinstance(e, schema.ConfigError)
                                   else schema.ConfigError([str(e)]))
            continue
        groups.setdefault(group_key(cfg), []).append(Job(j, cfg, world))
    return groups, invalid


class Engine:
    """The one runner of batched rollouts: sweeps (:meth:`run_configs`) and seed studies run
    their runs through :meth:`run_batch`; the bench builds its groups here (:meth:`seed_group`)
    and compiles their rollout itself, to time the compile apart from the run.

    An engine owns what a sequence of calls shares: the batch sizes it compiled per static
    signature (a later, smaller batch pads up to one of them: no recompile) and an LRU cache of
    padded worlds and their Lipschitz tables. A fresh engine starts from nothing, so what one
    call compiles never depends on what the process ran before; keep one engine where calls
    should share (a sweeper's successive batches, a tuning loop).
    """

    def __init__(self, *, max_chunk: int = MAX_CHUNK, table_cache_size: int = TABLE_CACHE_SIZE):
        self.max_chunk = max_chunk
        self.table_cache_size = table_cache_size
        self.compiled: dict[Static, set[int]] = {}
        """Static signature -> the batch sizes this engine ran it at."""
        self._tables: OrderedDict[tuple, tuple[World, LipschitzTables]] = OrderedDict()

    def compiled_static(self, static: Static, max_window: int) -> Static:
        """``static``, or one this engine already ran that differs only by a larger window
        (at most ``max_window``, the grid): a wider window holds more cells, masked out, so
        results are the same and a sweeper's next batch needs no new compilation; -> the
        smallest such."""
        same = [s for s in self.compiled if static.window <= s.window <= max_window
                and dataclasses.replace(s, window=static.window) == static]
        return min(same, key=lambda s: s.window) if same else static

    def chunk_size(self, static: Static, n: int) -> int:
        """Runs per compiled call for n runs: n padded to a power of two, at least MIN_CHUNK (so
        sweeps of similar size share a compilation), or to a size this engine already ran
        ``static`` at (at most REUSE_FACTOR times larger), at most ``max_chunk``."""
        own = min(max(1 << (n - 1).bit_length(), MIN_CHUNK), self.max_chunk)
        done = [c for c in self.compiled.get(static, ()) if own <= c <= REUSE_FACTOR * own]
        chunk = min(done) if done else own
        self.compiled.setdefault(static, set()).add(chunk)
        return chunk

    def padded_with_tables(self, key: tuple, world: World, shape: tuple[int, int, int],
                           dyn: Dynamics) -> tuple[World, LipschitzTables]:
        """The world (built from the world config with identity ``key``) padded to ``shape``
        = (obstacles, beacons, route points), and its Lipschitz tables (host arrays);
        cached."""
        k = (key, shape, dyn)
        if k in self._tables:
            self._tables.move_to_end(k)
            return self._tables[k]
        wc = schema.WorldConf(**dict(key))
        world = pad_world(world, *shape)
        tables = build_tables(jax.random.key(wc.table_seed), world, wc.cell, wc.n_pairs,
                              certified=wc.certified, dyn=dyn)
        self._tables[k] = world, jax.device_get(tables)
        if len(self._tables) > self.table_cache_size:
            self._tables.popitem(last=False)
        return self._tables[k]

    def build_group(self, jobs: list[Job], *, scan: bool = False) -> Group:
        """Worlds (padded to a common shape), their tables (built once per distinct world)
        and the runs of validated jobs that share a group key (host-side); ``scan``: the
        fixed-length scan of the first job's horizon, not the early-exit loop
        (:func:`calm_jax.config.lower.static_for`)."""
        cfg0 = jobs[0].cfg
        worlds = {}
        for job in jobs:
            worlds.setdefault(_world_key(job.cfg.world), job.world)
        shape = tuple(max(getattr(w, f) for w in worlds.values())
                      for f in ("n_obstacles", "n_beacons", "n_route"))
        static = static_for(cfg0, scan=scan)
        built = [self.padded_with_tables(k, w, shape, static.dynamics) for k, w in worlds.items()]
        nx = max(t.slopes.shape[0] for _, t in built)
        ny = max(t.slopes.shape[1] for _, t in built)
        keys = list(worlds)
        runs, params = [], []
        for job in jobs:
            wi = keys.index(_world_key(job.cfg.world))
            for s in range(job.cfg.seed, job.cfg.seed + job.cfg.seeds):
                runs.append((job.index, s))
                params.append(run_params(job.cfg, s, wi))
        # the window never exceeds the grid (validate() rejects configs whose box would not fit)
        window = min(window_for([j.cfg for j in jobs], cfg0.world.cell), nx, ny)
        return Group(worlds=tree.stack([w for w, _ in built]),
                     tables=tree.stack([_pad_grid(t, nx, ny) for _, t in built]),
                     params=params, static=dataclasses.replace(static, window=window),
                     runs=runs)

    def seed_group(self, cfg: schema.Config, n: int, *, scan: bool = False) -> Group:
        """The group of n jobs of one config with seeds 0 .. n - 1 (validated once):
        benchmarks and gradient experiments (``scan=True``) batch seeds this way."""
        cfg, world = validate_job(schema.to_config(cfg))
        return self.build_group([Job(i, schema.replace(cfg, seed=i), world) for i in range(n)],
                                scan=scan)

    def run_batch(self, worlds: World, tables, params: list[RunParams], static: Static, *,
                  chunk: int | None = None, say: Callable[[str], None] | None = None,
                  name: str = "batch") -> tuple[list[dict], list[dict] | None]:
        """Run ``params`` (one RunParams per run, indexing the stacked ``worlds`` / ``tables``)
        through the compiled rollout of ``static``, in chunks of ``chunk`` runs (None:
        :meth:`chunk_size`); the last chunk is padded (same shape, no recompile).

        -> (per-run metric dicts (:func:`calm_jax.run.report.run_metrics`), per-run record
        dicts or None when ``static.record`` is off)."""
        say = say or (lambda msg: None)
        fn = batch_rollout(static)
        n = len(params)
        if chunk is None:
            chunk = self.chunk_size(static, n)
        self.compiled.setdefault(static, set()).add(chunk)
        rows, recs = [], [] if static.record else None
        for lo in range(0, n, chunk):
            part = params[lo:lo + chunk]
            k = len(part)
            part += [part[-1]] * (chunk - k)
            t0 = time.perf_counter()
            m, rec = jax.device_get(fn(worlds, tables, stack_params(part)))
            dt = time.perf_counter() - t0
            rows += [run_metrics(m, i) for i in range(k)]
            if recs is not None:
                recs += [{key: v[i] for key, v in rec.items()} for i in range(k)]
            steps = chunk * max(int(q.n_steps) for q in part)  # (the loop's bound)
            say(f"{name}: runs {lo + 1}-{lo + k} of {n} "
                f"({steps / dt:,.0f} robot-steps/s incl. compile) in {dt:.1f} s")
        return rows, recs

    def run_group(self, jobs: list[Job], say: Callable[[str], None] | None = None,
                  name: str = "group") -> list[JobResult]:
        """Run the jobs of one group key as one compiled call; -> a JobResult per job."""
        say = say or (lambda msg: None)
        t0 = time.perf_counter()
        g = self.build_group(jobs)
        g.static = self.compiled_static(g.static, min(g.tables.slopes.shape[1:3]))
        say(f"{name}: {g.tables.slopes.shape[0]} world(s) and Lipschitz tables ready in "
            f"{time.perf_counter() - t0:.1f} s")
        rows, recs = self.run_batch(g.worlds, g.tables, g.params, g.static, say=say, name=name)
        per_job: dict[int, list[int]] = {}
        for r, (j, _) in enumerate(g.runs):
            per_job.setdefault(j, []).append(r)
        out = []
        for job in jobs:
            idx = per_job[job.index]
            res = JobResult(world=job.world, metrics=job_metrics(
                job.cfg, [rows[r] | {"seed": g.runs[r][1]} for r in idx]))
            if recs is not None:
                res.records = recs[idx[0]] if job.cfg.seeds == 1 else [recs[r] for r in idx]
            out.append(res)
        return out

    def run_configs(self, cfgs: list[Any], *, progress: Callable[[str], None] | None = None
                    ) -> list[JobResult]:
        """Run every job (Config or DictConfig); one compiled call per group.

        Invalid jobs get ``JobResult(error=...)`` and do not stop the others.
        """
        groups, invalid = group_jobs(cfgs)
        results = [invalid.get(j) or JobResult() for j in range(len(cfgs))]
        for gi, jobs in enumerate(groups.values()):
            name = f"group {gi + 1}/{len(groups)}"
            for job, res in zip(jobs, self.run_group(jobs, progress, name), strict=True):
                results[job.index] = res
        return results


def run_configs(cfgs: list[Any], *, progress: Callable[[str], None] | None = None,
                engine: Engine | None = None) -> list[JobResult]:
    """:meth:`Engine.run_configs` on ``engine`` (a fresh one when None)."""
    return (engine or Engine()).run_configs(cfgs, progress=progress)


def seed_group(cfg: schema.Config, n: int, engine: Engine | None = None, *,
               scan: bool = False) -> Group:
    """:meth:`Engine.seed_group` on ``engine`` (a fresh one when None)."""
    return (engine or Engine()).seed_group(cfg, n, scan=scan)
