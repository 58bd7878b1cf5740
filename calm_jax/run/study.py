"""Seed studies: robots x random cluttered worlds x noise seeds, thousands of runs in chunks.

Run (a Hydra app over ``conf/``; ``+study=seeds`` is added when no study is named)::

    python -m calm_jax.run.study study.n=10000 study.robots=[r0,r1,r2] study.out=results/seeds

Runs are enumerated world-major (world i = seed ``study.world_seed + i`` of
:func:`calm_jax.worlds.world.random_cluttered_world`), then noise seed (``study.seed + i *
seeds_per_world + s``, shared by the robots: common random numbers), then robot; the first
``study.n`` of them run. Worlds are processed in chunks of ``study.chunk_worlds``: build the
chunk's worlds (host, planner included) and their Lipschitz tables (one jitted ``lax.map`` of
:func:`calm_jax.model.lipschitz.build_tables` over the stacked worlds, ``study.table_batch`` worlds
per vmap), run all the chunk's runs as ONE call of :func:`calm_jax.sim.rollout.batch_rollout`
(every chunk has the same shapes, so it compiles once), keep the per-run metrics
(:func:`calm_jax.run.report.run_metrics`) and drop the tables. Memory is therefore bounded by one
chunk: ``chunk_worlds * nx * ny * K * 3 * n_pairs`` floats of tables (16 worlds x 11.5 MB at the
default n_pairs = 16 of ``conf/study/seeds.yaml``) plus the rollout of ``chunk_worlds *
seeds_per_world * len(robots)`` runs.

Outputs (atomic): ``runs.csv`` (one row per run), ``summary.json`` (per robot: goal and
collision rates with Wilson 95% intervals, means with 95% intervals of every metric, timing and
peak memory) and ``study.png`` (distributions of c_eff, time to goal and min true h per robot,
and the goal rate against the world's narrowest opening). Progress (runs done, runs/s, ETA)
goes to stderr.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import itertools
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import hydra
import jax
import jax.numpy as jnp
import numpy as np
from hydra.core.hydra_config import HydraConfig

from calm_jax.config import schema
from calm_jax.config.lower import run_params, static_for, window_for
from calm_jax.config.validate import validate
from calm_jax.core import tree
from calm_jax.core.constants import ROBOT_NAMES
from calm_jax.core.sharding import stack_params
from calm_jax.dynamics import SINGLE_INTEGRATOR, Dynamics
from calm_jax.io.files import check_output_dir, write_atomic, write_json
from calm_jax.model.lipschitz import LipschitzTables, build_tables
from calm_jax.run import report, runtime
from calm_jax.run.intervals import wilson_interval
from calm_jax.run.runtime import peak_rss_mib
from calm_jax.sim.rollout import TRACES, batch_rollout
from calm_jax.worlds.world import (
    World,
    narrowest_opening,
    random_cluttered_world,
    random_world_problems,
)

CSV_FILE, SUMMARY_FILE, FIGURE_FILE = "runs.csv", "summary.json", "study.png"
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
    """jit(lax.map(build_tables)) over stacked worlds sharing the workspace lo..hi (static:
    build_tables sizes its grid from them on the host)."""
    lo_a, hi_a = np.asarray(lo, dtype), np.asarray(hi, dtype)

    def one(args):
        key, world = args
        world = dataclasses.replace(world, lo=lo_a, hi=hi_a)
        return build_tables(key, world, cell, n_pairs, n_global_pairs=n_global_pairs,
                            certified=certified, dyn=dyn)

    return jax.jit(lambda keys, worlds: jax.lax.map(one, (keys, worlds), batch_size=batch))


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


def _check_study(sc: schema.StudyConf) -> None:
    p = []
    for name, lo in (("n", 1), ("seeds_per_world", 1), ("chunk_worlds", 1), ("table_batch", 1),
                     ("n_global_pairs", 1), ("n_obstacles", 2)):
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
    if p:
        raise schema.ConfigError(p)


def _fmt_s(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else \
        f"{s // 60}m{s % 60:02d}s"


def run_study(cfg: schema.Config, sc: schema.StudyConf | None = None, *,
              progress: Callable[[str], None] | None = None) -> dict:
    """Run a seed study; -> {"rows": [per-run dict with COLUMNS], "summary": dict}.

    ``cfg`` is the base config (perception, supervisor, sim, robot gains, world cell / n_pairs /
    certified); ``sc`` defaults to ``cfg.study``. Invalid input raises ConfigError before any
    compilation. Writes nothing (see :func:`write_study`)."""
    say = progress or runtime.default_progress
    sc = cfg.study if sc is None else sc
    if sc is None:
        raise schema.ConfigError(["study = None: no study configured (use +study=seeds)"])
    _check_study(sc)
    t_start = time.perf_counter()
    base = schema.replace(cfg, **{"world.name": "random", "world.table_seed": sc.world_seed,
                             "study": None})
    robot_cfgs = {r: validate(schema.replace(base, **{"robot.name": r})) for r in sc.robots}
    runs = study_runs(sc)
    n_worlds = runs[-1].world + 1
    wc = base.world
    static = static_for(base, window_for(list(robot_cfgs.values()), wc.cell))
    fn = batch_rollout(static)
    per_world = sc.seeds_per_world * len(sc.robots)
    chunk_worlds = min(sc.chunk_worlds, n_worlds)
    chunk_runs = chunk_worlds * per_world
    world_kw = dict(min_opening=sc.min_opening, n_obstacles=sc.n_obstacles)
    say(f"study: {len(runs)} runs = {n_worlds} random worlds x {sc.seeds_per_world} seeds x "
        f"{len(sc.robots)} robots ({', '.join(sc.robots)}), horizon {base.sim.horizon} s, "
        f"{chunk_worlds} worlds ({chunk_runs} runs) per chunk, n_pairs {wc.n_pairs}")
    rows: list[dict] = []
    failed_reasons: dict[int, str] = {}  # world seed -> why no world was built
    t_worlds = t_tables = t_roll = 0.0
    done = 0
    t_loop = time.perf_counter()
    for c0 in range(0, n_worlds, chunk_worlds):
        ids = list(range(c0, min(c0 + chunk_worlds, n_worlds)))
        t0 = time.perf_counter()
        worlds, narrow = {}, {}
        for i in ids:
            try:
                w = random_cluttered_world(sc.world_seed + i, **world_kw)
                worlds[i], narrow[i] = w, narrowest_opening(w)
            except ValueError as e:  # no valid world for this seed: its runs are reported
                failed_reasons[sc.world_seed + i] = str(e)
        t1 = time.perf_counter()
        t_worlds += t1 - t0
        chunk = [r for r in runs if r.world in ids]
        live = [r for r in chunk if r.world in worlds]
        if live:
            order = list(worlds)
            slot = {i: k for k, i in enumerate(order)}
            stack = [worlds[i] for i in order]
            seeds = [sc.world_seed + i for i in order]
            stack += [stack[-1]] * (chunk_worlds - len(stack))  # same shapes: no recompile
            seeds += [seeds[-1]] * (chunk_worlds - len(seeds))
            stacked = tree.stack(stack)
            tables = jax.block_until_ready(build_tables_batched(
                seeds, stacked, wc.cell, wc.n_pairs, certified=wc.certified,
                n_global_pairs=sc.n_global_pairs, batch=sc.table_batch, dyn=static.dynamics))
            t2 = time.perf_counter()
            t_tables += t2 - t1
            params = [run_params(robot_cfgs[r.robot], r.noise_seed, slot[r.world])
                      for r in live]
            params += [params[-1]] * (chunk_runs - len(params))
            m, _ = fn(stacked, tables, stack_params(params))
            m = jax.device_get(m)
            del tables, stacked
            t_roll += time.perf_counter() - t2
        metrics = {}
        for k, r in enumerate(live):
            metrics[r] = report.run_metrics(m, k)
        for r in chunk:
            row = {"world_seed": r.world_seed, "robot": r.robot, "noise_seed": r.noise_seed,
                   "narrowest_opening": narrow.get(r.world)}
            if r in metrics:
                row.update({k: metrics[r][k] for k in report.METRIC_KEYS + EXTRA_COLUMNS})
            else:
                row.update({k: None for k in report.METRIC_KEYS + EXTRA_COLUMNS})
                row["status"] = ["world_failed"]
            rows.append(row)
        done += len(chunk)
        el = time.perf_counter() - t_loop
        rate = done / el
        say(f"study: runs {done}/{len(runs)} ({100 * done / len(runs):.1f}%), "
            f"{rate:.1f} runs/s, ETA {_fmt_s((len(runs) - done) / rate)} "
            f"[worlds {t_worlds:.0f} s, tables {t_tables:.0f} s, rollouts {t_roll:.0f} s; "
            f"peak RSS {peak_rss_mib():.0f} MiB]")
    wall = time.perf_counter() - t_start
    timing = {"wall_s": wall, "worlds_s": t_worlds, "tables_s": t_tables, "rollouts_s": t_roll,
              "runs_per_s": len(runs) / wall, "peak_rss_mib": peak_rss_mib(),
              "compiles": TRACES["batch_rollout"], "backend": jax.default_backend()}
    summary = summarize(rows, sc, base, timing)
    summary["failed_reasons"] = {str(k): v for k, v in list(failed_reasons.items())[:10]}
    return {"rows": rows, "summary": summary}


def summarize(rows: list[dict], sc: schema.StudyConf, base: schema.Config, timing: dict) -> dict:
    """Per-robot goal / collision / deadlock counts with Wilson 95% intervals and the means
    with 95% intervals (report.seed_summary) of every metric, plus the study's settings."""
    per_robot = {}
    for robot in sc.robots:
        rr = [r for r in rows if r["robot"] == robot and r["status"] != ["world_failed"]]
        n = len(rr)
        entry = {"runs": n}
        for name, hit in (("reached_goal", lambda r: r["reached_goal"]),
                          ("collided", lambda r: r["collided"]),
                          ("certified", lambda r: r["certified"]),
                          ("certified_and_collided", lambda r: r["certified"] and r["collided"]),
                          ("deadlocked", lambda r: "deadlocked" in r["status"]),
                          ("timeout", lambda r: "timeout" in r["status"])):
            k = sum(1 for r in rr if hit(r))
            entry[name] = {"count": k, "rate": k / n if n else None,
                           "wilson95": wilson_interval(k, n)}
        entry["metrics"] = report.seed_summary(rr) if n else {}
        per_robot[robot] = entry
    narrow = [r["narrowest_opening"] for r in rows if r["narrowest_opening"] is not None]
    return {
        "robots": per_robot,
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
        paths["figure"] = fig_study(result["rows"], out / FIGURE_FILE)
    return paths


def fig_study(rows: list[dict], path) -> Path:
    """Distributions of c_eff, time to goal and min true h per robot, and the goal rate
    against the world's narrowest opening."""
    import matplotlib.pyplot as plt

    from calm_jax.io.plots import ROBOT_COLORS, save

    robots = list(dict.fromkeys(r["robot"] for r in rows))
    fig, axes = plt.subplots(1, 4, figsize=(18, 3.8))
    panels = (("c_eff", "c_eff [m]"), ("t_goal", "time to goal [s] (reached runs)"),
              ("min_true_h", "min true h [m]"))
    for ax, (key, label) in zip(axes[:3], panels, strict=True):
        vals = {rb: np.array([r[key] for r in rows if r["robot"] == rb and r[key] is not None],
                             float) for rb in robots}
        allv = np.concatenate([v for v in vals.values()] + [np.zeros(0)])
        allv = allv[np.isfinite(allv)]
        bins = np.linspace(allv.min(), allv.max() + 1e-9, 31) if len(allv) else 10
        for rb, v in vals.items():
            v = v[np.isfinite(v)]
            ax.hist(v, bins=bins, histtype="step", lw=1.5, color=ROBOT_COLORS.get(rb, "k"),
                    label=f"{rb.upper()} (n={len(v)})")
        if key == "min_true_h":
            ax.axvline(0.0, color="r", lw=0.8, ls="--")
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[3]
    w = np.array([np.nan if r["narrowest_opening"] is None else r["narrowest_opening"]
                  for r in rows], float)
    finite = np.isfinite(w)
    if np.any(finite):
        edges = np.unique(np.quantile(w[finite], np.linspace(0, 1, 7)))
        for rb in robots:
            sel = np.array([r["robot"] == rb and r["reached_goal"] is not None for r in rows])
            reached = np.array([bool(r["reached_goal"]) for r in rows])
            xs, ys = [], []
            for a, b in itertools.pairwise(edges):
                m = sel & finite & (w >= a) & (w <= b)
                if np.any(m):
                    xs.append(0.5 * (a + b))
                    ys.append(reached[m].mean())
            ax.plot(xs, ys, "o-", color=ROBOT_COLORS.get(rb, "k"), label=rb.upper())
    ax.set_xlabel("narrowest opening on the route [m]")
    ax.set_ylabel("goal rate")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(f"seed study: {len(rows)} runs")
    fig.tight_layout()
    return save(fig, path)


def study_app(cfg) -> None:
    """The Hydra task of a study (``calm-jax +study=seeds`` or ``calm-jax-study``): run it,
    write its files, print its summary; config errors exit 2, a study with no run exits 1."""
    c = schema.to_config(cfg)
    out = check_output_dir(c.study.out if c.study is not None and c.study.out else
                           HydraConfig.get().runtime.output_dir, "calm_jax.run.study")
    try:
        result = run_study(c)
    except schema.ConfigError as e:
        for p in e.problems:
            print(f"calm_jax.run.study: config error: {p}", file=sys.stderr)
        sys.exit(2)
    paths = write_study(result, out, figure=c.study.figure)
    s = result["summary"]
    for robot, e in s["robots"].items():
        g, col, cert = e["reached_goal"], e["collided"], e["certified"]
        ce = e["metrics"].get("c_eff", {})
        print(f"{robot}: {e['runs']} runs, goal {g['count']} ({100 * (g['rate'] or 0):.1f}%, "
              f"95% {g['wilson95']}), collisions {col['count']}, certified {cert['count']} "
              f"(95% {cert['wilson95']}; collided while certified: "
              f"{e['certified_and_collided']['count']}), c_eff mean {ce.get('mean')}",
              file=sys.stderr)
    t = s["timing"]
    print(f"wall {t['wall_s']:.1f} s, {t['runs_per_s']:.1f} runs/s, peak RSS "
          f"{t['peak_rss_mib']:.0f} MiB; wrote {', '.join(str(p) for p in paths.values())}",
          file=sys.stderr)
    if s["failed_worlds"]:
        first = "; ".join(f"world {k}: {v}" for k, v in list(s["failed_reasons"].items())[:3])
        print(f"calm_jax.run.study: {len(s['failed_worlds'])} of {s['worlds']} worlds could not be "
              f"built (their runs are 'world_failed' in runs.csv); first reasons: {first}",
              file=sys.stderr)
    if all(e["runs"] == 0 for e in s["robots"].values()):
        print("calm_jax.run.study: error: no run could run (every world failed)", file=sys.stderr)
        sys.exit(1)


def main(argv: list[str] | None = None) -> None:
    """``calm-jax-study [hydra overrides]``: ``+study=seeds`` unless a study is named."""
    argv = sys.argv[1:] if argv is None else argv
    if not any(a.lstrip("+").startswith("study=") for a in argv):
        argv = ["+study=seeds", *argv]
    sys.argv = [sys.argv[0], *argv]
    schema.register_configs()
    runtime.setup_process()
    hydra.main(version_base="1.3", config_path=schema.CONF_DIR, config_name="config")(study_app)()


if __name__ == "__main__":
    main()
