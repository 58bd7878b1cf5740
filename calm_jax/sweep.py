"""Many configs -> one batched parameter pytree -> one rollout per static group -> per-job
results.

Jobs are validated first (a bad job gets its error; the others still run), expanded along their
seed axis, grouped by static signature (shapes and compile-time switches only), and each group
runs as ONE jit-compiled vmapped rollout (in fixed-size chunks when large). Worlds and their
Lipschitz tables are built once per distinct world and padded to the group's common shape.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax import config as C
from calm_jax.certificate import failed_names
from calm_jax.lipschitz import build_tables, stack_tables, window_size
from calm_jax.perception import Perception
from calm_jax.rollout import (
    ROBOTS,
    STATUS_COLLIDED,
    STATUS_DEADLOCK,
    STATUS_INFEASIBLE,
    STATUS_NONFINITE,
    STATUS_PERCENTILE,
    STATUS_REACHED,
    STATUS_UNCOVERED,
    TRACES,
    RunParams,
    Static,
    batch_rollout,
)
from calm_jax.stats import wilson_interval
from calm_jax.supervisor import READINGS, SOURCES, SupervisorParams
from calm_jax.world import World, build_world, pad_world, stack_worlds

METRIC_KEYS = ("reached_goal", "collided", "min_true_h", "c_eff", "cbf_active_frac",
               "mean_intervention", "t_goal", "n_switches", "mean_beta", "infeasible_steps",
               "p1_violation_frac", "certified")
"""The per-run metrics of DESIGN §5 and ``certified`` (plus identifying fields added per job, and
``certificate``: the names of the guarantee's preconditions that failed)."""
PROPORTIONS = ("reached_goal", "collided", "certified")
"""Boolean metrics: their seed summary is a rate with a Wilson interval."""

STATUS_NAMES = {STATUS_REACHED: "reached", STATUS_DEADLOCK: "deadlocked",
                STATUS_COLLIDED: "collided", STATUS_INFEASIBLE: "infeasible_steps",
                STATUS_NONFINITE: "nonfinite", STATUS_UNCOVERED: "window_uncovered",
                STATUS_PERCENTILE: "below_beta_100"}

MAX_CHUNK = 4096
"""Runs per compiled call; larger groups run in chunks of this size (padded, no recompile)."""

@dataclasses.dataclass
class JobResult:
    """One job's outcome: ``metrics`` (dict; per-seed rows under "seeds" when seeds > 1),
    ``records`` (per-step arrays when sim.record, else None) or ``error`` (a ConfigError)."""

    metrics: dict | None = None
    records: dict | None = None
    error: Exception | None = None


def compile_count() -> int:
    """How many times the batched rollout has been traced (= compiled) in this process."""
    return TRACES["batch_rollout"]


def static_for(cfg: C.Config, window: int) -> Static:
    """The compile-time signature of a config's runs, given the envelope window size."""
    sim = cfg.sim
    return Static(
        n_steps=int(round(sim.horizon / sim.dt)), dt=float(sim.dt),
        working_set=int(sim.working_set),
        window=window, deadlock_steps=int(round(sim.deadlock_time / sim.dt)),
        deadlock_progress=float(sim.deadlock_progress),
        goal_tolerance=float(sim.goal_tolerance), record=bool(sim.record))


def _world_key(wc: C.WorldConf) -> tuple:
    """Hashable identity of a world config (lists become tuples)."""
    return tuple(sorted((k, tuple(v) if isinstance(v, list) else v)
                        for k, v in dataclasses.asdict(wc).items()))


@functools.lru_cache(maxsize=64)
def _world_and_tables(key: tuple, n_obs: int, n_beacons: int, n_route: int):
    wc = C.WorldConf(**dict(key))
    world = pad_world(build_world(wc), n_obs, n_beacons, n_route)
    tables = build_tables(jax.random.key(wc.table_seed), world, wc.cell, wc.n_pairs,
                          certified=wc.certified)
    return world, jax.device_get(tables)


def _pad_grid(tables, nx: int, ny: int):
    s = tables.slopes
    pad = [(0, nx - s.shape[0]), (0, ny - s.shape[1])] + [(0, 0)] * (s.ndim - 2)
    return dataclasses.replace(tables, slopes=np.pad(np.asarray(s), pad))


def run_params(cfg: C.Config, seed: int, world_index: int) -> RunParams:
    """The array parameters of one run of a validated config (host-side numpy leaves)."""
    fdt = jnp.zeros(()).dtype  # float32, or float64 under jax_enable_x64

    def f32(v):
        return np.asarray(v, dtype=fdt)

    def i32(v):
        return np.asarray(v, dtype=np.int32)

    pe, s, r = cfg.perception, cfg.supervisor, cfg.robot
    return RunParams(
        variant=i32(ROBOTS[r.name]), seed=i32(seed), world_index=i32(world_index),
        gamma=f32(r.gamma), eps_scale=f32(r.eps_scale), gain=f32(r.gain),
        perception=Perception(f32(pe.sigma_min), f32(pe.sigma_max), f32(pe.s_max),
                              f32(pe.confidence), f32(pe.noise_trunc)),
        supervisor=SupervisorParams(
            betas=f32(s.betas), v_maxs=f32(s.v_maxs), window=i32(s.T), hold=i32(s.T_hold),
            eta_rel=f32(s.eta_rel), eta_up=f32(s.eta_up), h_rel=f32(s.h_rel), h_up=f32(s.h_up),
            source=i32(SOURCES.index(s.progress_source)), reading=i32(READINGS.index(s.progress)),
            smoothing=f32(s.progress_smoothing)),
        tables_certified=np.asarray(bool(cfg.world.certified)))


def half_width(cfg: C.Config) -> float:
    """Largest half-width of the active-cell box: eps_max * eps_scale + 2 dt v_max."""
    pe = cfg.perception
    return (pe.confidence * pe.sigma_max * cfg.robot.eps_scale
            + 2 * cfg.sim.dt * max(cfg.supervisor.v_maxs))


def _group_key(cfg: C.Config) -> tuple:
    return (cfg.world.cell, cfg.world.n_pairs, len(cfg.supervisor.betas),
            tuple(sorted(dataclasses.asdict(cfg.sim).items())))


def _to_python(v):
    v = np.asarray(v)
    if v.dtype == bool:
        return bool(v)
    if np.issubdtype(v.dtype, np.integer):
        return int(v)
    f = float(v)
    return None if math.isnan(f) else f


def identifying_fields(cfg: C.Config) -> dict:
    """The config fields that identify a job in metrics.json and summary.csv."""
    return {"world": cfg.world.name, "robot": cfg.robot.name, "seed": cfg.seed,
            "sigma_max": cfg.perception.sigma_max, "gamma": cfg.robot.gamma,
            "T": cfg.supervisor.T, "T_hold": cfg.supervisor.T_hold,
            "eta_rel": cfg.supervisor.eta_rel, "eta_up": cfg.supervisor.eta_up,
            "h_rel": cfg.supervisor.h_rel, "h_up": cfg.supervisor.h_up,
            "experiment": cfg.experiment}


def run_metrics(m: dict, i: int) -> dict:
    """Python metrics of run i of a batch (DESIGN §5 keys, the certificate, status names)."""
    out = {k: _to_python(m[k][i]) for k in METRIC_KEYS}
    out["certificate"] = failed_names(m["certificate"][i])
    status = int(m["status"][i])
    out["status"] = [n for bit, n in STATUS_NAMES.items() if status & bit] or ["timeout"]
    out["final_progress"] = _to_python(m["final_progress"][i])
    out["mean_margin"] = _to_python(m["mean_margin"][i])
    return out


def seed_summary(rows: list[dict]) -> dict:
    """Mean and 95% interval of every metric over a job's seeds: Wilson for the proportions
    (:data:`PROPORTIONS`), the normal approximation for the rest."""
    out = {}
    for k in METRIC_KEYS + ("final_progress", "mean_margin"):
        vals = np.array([np.nan if r[k] is None else float(r[k]) for r in rows])
        ok = vals[~np.isnan(vals)]
        if len(ok) == 0:
            out[k] = {"mean": None, "ci95": None, "n": 0}
            continue
        if k in PROPORTIONS:
            out[k] = {"mean": float(ok.mean()), "ci95": wilson_interval(int(ok.sum()), len(ok)),
                      "n": len(ok)}
            continue
        half = 1.96 * ok.std(ddof=1) / math.sqrt(len(ok)) if len(ok) > 1 else 0.0
        out[k] = {"mean": float(ok.mean()), "ci95": [float(ok.mean() - half),
                                                     float(ok.mean() + half)], "n": len(ok)}
    return out


def run_configs(cfgs: list[Any], *, progress: Callable[[str], None] | None = None
                ) -> list[JobResult]:
    """Run every job (Config or DictConfig); one compiled call per static group.

    Invalid jobs get ``JobResult(error=...)`` and do not stop the others.
    """
    say = progress or (lambda msg: None)
    results = [JobResult() for _ in cfgs]
    valid: list[tuple[int, C.Config]] = []
    for j, raw in enumerate(cfgs):
        try:
            valid.append((j, C.validate(C.to_config(raw))))
        except (C.ConfigError, ValueError, TypeError) as e:
            results[j].error = e if isinstance(e, C.ConfigError) else C.ConfigError([str(e)])
    groups: dict[tuple, list[tuple[int, C.Config]]] = {}
    for j, cfg in valid:
        groups.setdefault(_group_key(cfg), []).append((j, cfg))
    for gi, members in enumerate(groups.values()):
        _run_group(members, results, say, gi, len(groups))
    return results


@dataclasses.dataclass
class Group:
    """Everything one compiled call needs: stacked worlds and tables, per-run parameters,
    the static signature, and which (job index, seed) each run belongs to."""

    worlds: World
    tables: Any
    params: list[RunParams]
    static: Static
    runs: list[tuple[int, int]]


def build_group(members: list[tuple[int, C.Config]]) -> Group:
    """Worlds (padded to a common shape), their tables (built once per distinct world) and the
    runs of validated jobs that share a static signature (host-side)."""
    cfg0 = members[0][1]
    wkeys = list(dict.fromkeys(_world_key(c.world) for _, c in members))
    raw = [build_world(C.WorldConf(**dict(k))) for k in wkeys]
    n_obs = max(w.n_obstacles for w in raw)
    n_b = max(w.beacons.shape[0] for w in raw)
    n_r = max(w.route.shape[0] for w in raw)
    built = [_world_and_tables(k, n_obs, n_b, n_r) for k in wkeys]
    nx = max(t.slopes.shape[0] for _, t in built)
    ny = max(t.slopes.shape[1] for _, t in built)
    runs, params = [], []
    for j, cfg in members:
        wi = wkeys.index(_world_key(cfg.world))
        for s in range(cfg.seed, cfg.seed + cfg.seeds):
            runs.append((j, s))
            params.append(run_params(cfg, s, wi))
    # the window never exceeds the grid (validate() rejects configs whose box would not fit)
    window = min(window_size(cfg0.world.cell, max(half_width(c) for _, c in members)), nx, ny)
    return Group(worlds=stack_worlds([w for w, _ in built]),
                 tables=stack_tables([_pad_grid(t, nx, ny) for _, t in built]),
                 params=params, static=static_for(cfg0, window), runs=runs)


def stack_params(params: list[RunParams]) -> RunParams:
    """Stack per-run parameters along a leading batch axis; with several local devices the
    batch axis is sharded across them (see :func:`shard_runs`)."""
    return shard_runs(jax.tree.map(lambda *xs: np.stack(xs), *params))


MIN_RUNS_PER_DEVICE = 64
"""Smaller batches stay on one device: splitting them gains little, and in float32 XLA's
rounding can depend on the per-device batch shape (last-bit differences in a few metrics),
so small sweeps stay bit-identical to one-run-at-a-time execution."""


def shard_runs(tree):
    """Place a batched pytree on the local devices: its leading (run) axis split across a 1-D
    ``Mesh`` when there are several devices, it divides evenly and each device gets at least
    MIN_RUNS_PER_DEVICE runs, else on the default device. Worlds and tables stay replicated;
    jit then runs each device's runs where they live."""
    devices = jax.local_devices()
    n = jax.tree.leaves(tree)[0].shape[0]
    if len(devices) == 1 or n % len(devices) or n < MIN_RUNS_PER_DEVICE * len(devices):
        return jax.tree.map(jnp.asarray, tree)
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sharding = NamedSharding(Mesh(np.asarray(devices), ("runs",)), PartitionSpec("runs"))
    return jax.device_put(tree, sharding)


def _run_group(members, results, say, gi, n_groups):
    t0 = time.perf_counter()
    g = build_group(members)
    say(f"group {gi + 1}/{n_groups}: {g.tables.slopes.shape[0]} world(s) and Lipschitz tables "
        f"ready in {time.perf_counter() - t0:.1f} s")
    worlds, tables, params, st, runs = g.worlds, g.tables, g.params, g.static, g.runs
    fn = batch_rollout(st)
    n = len(params)
    # batch sizes are padded to a power of two, so sweeps of similar size share a compilation
    chunk = min(1 << (n - 1).bit_length(), MAX_CHUNK)
    metrics, records = [], []
    for lo in range(0, n, chunk):
        part = params[lo:lo + chunk]
        part += [part[-1]] * (chunk - len(part))  # pad the last chunk: same shape, no recompile
        batch = stack_params(part)
        t0 = time.perf_counter()
        m, rec = fn(worlds, tables, batch)
        m = jax.device_get(m)
        metrics.append(m)
        records.append(jax.device_get(rec) if rec is not None else None)
        dt = time.perf_counter() - t0
        say(f"group {gi + 1}/{n_groups}: runs {lo + 1}-{min(lo + chunk, n)} of {n} "
            f"({chunk * st.n_steps / dt:,.0f} robot-steps/s incl. compile) "
            f"in {dt:.1f} s")
    per_job: dict[int, list[dict]] = {}
    per_job_rec: dict[int, list[dict]] = {}
    for r, (j, s) in enumerate(runs):
        c, i = divmod(r, chunk)
        row = run_metrics(metrics[c], i)
        row["seed"] = s
        per_job.setdefault(j, []).append(row)
        if records[c] is not None:
            per_job_rec.setdefault(j, []).append({k: v[i] for k, v in records[c].items()})
    for j, cfg in members:
        rows = per_job[j]
        ident = identifying_fields(cfg)
        if cfg.seeds == 1:
            metrics_j = {**ident, **rows[0]}
        else:
            metrics_j = {**ident, "seeds": rows, "n_seeds": len(rows),
                         "summary": seed_summary(rows)}
        recs = per_job_rec.get(j)
        results[j].metrics = metrics_j
        results[j].records = recs[0] if recs and cfg.seeds == 1 else recs


_PRECOMPUTED: dict[str, JobResult] = {}


def job_key(cfg) -> str:
    """A job's identity: its resolved config (not its position in a sweep)."""
    import json

    return json.dumps(dataclasses.asdict(C.to_config(cfg)), sort_keys=True, default=str)


def offer(key: str, result: JobResult) -> None:
    """Hand a job's precomputed result (from a batched :func:`run_configs`) to the task
    function that will run next for the job with this :func:`job_key` (the batched launcher
    offers each job's result just before Hydra runs that job)."""
    _PRECOMPUTED[key] = result


def withdraw(key: str) -> JobResult | None:
    """Remove an offered result that no task function took; -> it, or None."""
    return _PRECOMPUTED.pop(key, None)


def take_precomputed(cfg) -> JobResult | None:
    """Pop the precomputed result of this job, if the batched launcher ran it."""
    try:
        return _PRECOMPUTED.pop(job_key(cfg), None)
    except Exception:
        return None


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Turn on JAX's persistent compilation cache (``$CALM_JAX_CACHE`` or
    ``~/.cache/calm_jax/xla``; ``CALM_JAX_CACHE=off`` disables it), so a second process with
    the same shapes loads compiled rollouts instead of recompiling; -> the folder or None."""
    path = path or os.environ.get("CALM_JAX_CACHE") or os.path.expanduser("~/.cache/calm_jax/xla")
    if path == "off":
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"


def enable_host_devices(n: int | None = None) -> int:
    """Split the CPU into ``n`` host devices (``$CALM_JAX_HOST_DEVICES``, default one per core;
    ``off`` or 1 keeps one; rounded down to a power of two, which divides the sweeps' padded
    batch sizes), so :func:`shard_runs` spreads every batch over the cores: XLA's
    CPU backend runs most of a batch-1024 rollout on one thread otherwise (Gap, R2, 2 cores:
    0.38 -> 0.64 M robot-steps/s). Results agree with one device up to last-bit rounding
    (``tests/test_sharding.py``).

    It sets ``XLA_FLAGS``, so it must run before JAX's backend starts (the command-line tools
    call it first) and it leaves an ``XLA_FLAGS`` that already sets the count alone. Only the
    CPU platform is split; GPU runs are unaffected. -> the device count requested."""
    want = os.environ.get("CALM_JAX_HOST_DEVICES", "")
    if want == "off":
        return 1
    if want and not want.isdigit():
        raise ValueError(f"CALM_JAX_HOST_DEVICES = {want!r}: must be a positive integer or 'off'")
    n = n or (int(want) if want else (os.cpu_count() or 1))
    n = 1 << (max(n, 1).bit_length() - 1)
    flags = os.environ.get("XLA_FLAGS", "")
    if n > 1 and HOST_DEVICES_FLAG not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {HOST_DEVICES_FLAG}={n}".strip()
    return n


def setup_process() -> None:
    """What every command-line tool does first: :func:`enable_host_devices` and
    :func:`enable_compilation_cache`."""
    enable_host_devices()
    enable_compilation_cache()


def default_progress(msg: str) -> None:
    """Progress printer for long runs (stderr)."""
    print(f"[calm-jax] {msg}", file=sys.stderr, flush=True)
