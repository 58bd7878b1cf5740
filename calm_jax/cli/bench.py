"""The ``calm-jax-bench`` command: parse the flags, run the rows of
:mod:`calm_jax.run.bench` (rollouts through one :class:`calm_jax.run.engine.Engine`; the
filter alone; optionally table builds, profiles, obstacle instances and cbfpy), print each as
it is timed and write them all to ``--json``.
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import sys
from pathlib import Path

import jax

from calm_jax.cli import extras
from calm_jax.core import lanes
from calm_jax.io.files import check_output_dir, write_json
from calm_jax.run import bench, runtime
from calm_jax.run.engine import Engine

DEFAULT_K = "2,8,30"
"""K values of the filter rows (``--filter-k``; also ``--compare`` and ``--obstacles``' when
``--filter-k`` is empty)."""


def parser() -> argparse.ArgumentParser:
    """The command's flags (``--help``: :mod:`calm_jax.run.bench`'s description)."""
    ap = argparse.ArgumentParser(prog="calm-jax-bench", description=bench.__doc__)
    ap.add_argument("--batches", default="1,64,1024,8192")
    ap.add_argument("--robots", default="r0,r1,r2")
    ap.add_argument("--worlds", default="gap")
    ap.add_argument("--dynamics", default="single_integrator",
                    help="comma-separated dynamics names (conf/dynamics/)")
    ap.add_argument("--steps", type=int, default=250, help="horizon in steps per run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--filter-k", default=DEFAULT_K, help="K values for the filter-alone mode")
    ap.add_argument("--filter-batch", type=int, default=1024)
    ap.add_argument("--tables", action="store_true", help="also time the Lipschitz table build")
    ap.add_argument("--compare", action="store_true",
                    help="also time cbfpy (qpax and elastiqp backends, if installed) on the "
                         "same half-plane filters, K as --filter-k (needs the compare extra: "
                         "pip install 'calm-jax[compare]')")
    ap.add_argument("--obstacles", action="store_true",
                    help="also time the filter alone on obstacle instances (a robot among K "
                         f"circles, at most {bench.OBSTACLES_NEAR} of them near, the rest "
                         "inert; b > 0, a box per instance), K as --filter-k, batch "
                         "--filter-batch")
    ap.add_argument("--lanes", default="",
                    help="also time the filter alone on this many obstacle instances (comma-"
                         "separated, e.g. 100000,1000000; K as --filter-k, 12 is the Gap "
                         "world's) with each path of its batched loops, lanes compacted (the "
                         "CPU's) and masked (an accelerator's), and compare their results")
    ap.add_argument("--profile", action="store_true",
                    help="also profile one call of each rollout of at most 2^19 robot-steps "
                         "(jax.profiler): each part of the step's share of the kernel time, and "
                         "the costliest kernels")
    ap.add_argument("--json", default=None, help="write all figures to this JSON file")
    return ap


def _ks(text: str) -> list[int]:
    return [int(x) for x in text.split(",")]


def table_rows() -> list[dict]:
    """Time the Lipschitz table build of each of :func:`calm_jax.run.bench.table_worlds`,
    printing a table."""
    print(f"{'tables':<10}{'cells':>9}{'K':>4}{'first s':>9}{'warm s':>8}{'MiB':>8}"
          f"{'peak MiB':>10}")
    rows = []
    for name, w in bench.table_worlds():
        t = bench.bench_tables(name, w)
        rows.append(t)
        print(f"{name:<10}{t['cells']:>9}{t['obstacles']:>4}{t['first_s']:>9.2f}"
              f"{t['warm_s']:>8.2f}{t['table_mib']:>8.1f}{t['peak_rss_mib']:>10.0f}", flush=True)
    return rows


def rollout_rows(a: argparse.Namespace, eng: Engine) -> list[dict]:
    """Time every (dynamics, world, robot, batch) rollout of the flags, each compiled cold
    (JAX's caches cleared first), its group built by ``eng``; printing a table."""
    print(f"{'dynamics':<19}{'world':<10}{'robot':<6}{'batch':>7}{'compile s':>11}{'run s':>9}"
          f"{'M steps/s':>11}{'peak MiB':>10}")
    rows = []
    for dyn, world, robot in itertools.product(a.dynamics.split(","), a.worlds.split(","),
                                               a.robots.split(",")):
        for batch in _ks(a.batches):
            jax.clear_caches()  # each row's compile cold (rows may share a program)
            r = bench.bench_rollout(world, robot, batch, a.steps, a.repeats, dyn, eng)
            rows.append(r)
            print(f"{dyn:<19}{world:<10}{robot:<6}{batch:>7}{r['compile_s']:>11.2f}"
                  f"{r['run_s']:>9.3f}{r['robot_steps_per_s'] / 1e6:>11.3f}"
                  f"{r['peak_rss_mib']:>10.0f}", flush=True)
    return rows


def filter_rows(a: argparse.Namespace, programs: dict) -> list[dict]:
    """Time the filter alone at each K of ``--filter-k`` (:func:`calm_jax.run.bench.bench_filter`;
    each shape compiled once into ``programs``), printing a table."""
    print(f"\nfilter alone, batch {a.filter_batch}, working set 4, split over "
          f"{jax.device_count()} device(s) as the rollout's batch:")
    print(f"{'K':>4}{'b=0 M solves/s':>16}{'b>0 M solves/s':>16}"
          f"   K = {bench.PAD_BASE} padded to K, cost / K = {bench.PAD_BASE}'s: b=0, b>0")
    rows = []
    for k in _ks(a.filter_k):
        f = bench.bench_filter(k, a.filter_batch, a.repeats, programs)
        rows.append(f)
        padded = "".join(f"{f[f'padded_{n}_cost_ratio']:>9.2f}"
                         for n in ("b0", "b_pos") if f"padded_{n}_cost_ratio" in f)
        print(f"{k:>4}{f['b0_solves_per_s'] / 1e6:>16.3f}"
              f"{f['b_pos_solves_per_s'] / 1e6:>16.3f}{padded}", flush=True)
    return rows


def obstacle_rows(a: argparse.Namespace, programs: dict) -> list[dict]:
    """Time the filter alone on obstacle instances at each K
    (:func:`calm_jax.run.bench.bench_obstacles`), printing a table."""
    print(f"\nfilter alone on obstacle instances (at most {bench.OBSTACLES_NEAR} near, b > 0, "
          f"a box per instance), batch {a.filter_batch}, working set 4, split over "
          f"{jax.device_count()} device(s):")
    print(f"{'K':>4}{'call ms':>10}{'M solves/s':>12}{'rounds':>8}{'feasible':>10}{'dtype':>9}")
    rows = []
    for k in _ks(a.filter_k or DEFAULT_K):
        o = bench.bench_obstacles(k, a.filter_batch, a.repeats, programs)
        rows.append(o)
        print(f"{k:>4}{o['call_ms']:>10.2f}{o['solves_per_s'] / 1e6:>12.3f}"
              f"{o['mean_rounds']:>8.2f}{o['feasible_share']:>10.3f}{o['dtype']:>9}",
              flush=True)
    return rows


def lanes_rows(a: argparse.Namespace, programs: dict) -> list[dict]:
    """Time the filter alone at each K and ``--lanes`` count with both loop paths
    (:func:`calm_jax.run.bench.bench_lanes`), printing a table."""
    print(f"\nfilter alone on obstacle instances, both paths of the batched loops "
          f"({jax.default_backend()}: {lanes.batched_path()} by default):")
    print(f"{'K':>4}{'lanes':>9}{'compacted M/s':>15}{'masked M/s':>12}{'rounds':>8}"
          f"{'flags equal':>13}{'max |du|':>10}")
    rows = []
    for k, n in itertools.product(_ks(a.filter_k or DEFAULT_K), _ks(a.lanes)):
        r = bench.bench_lanes(k, n, a.repeats, programs)
        rows.append(r)
        print(f"{k:>4}{n:>9}{r['compacted_solves_per_s'] / 1e6:>15.3f}"
              f"{r['masked_solves_per_s'] / 1e6:>12.3f}{r['mean_rounds']:>8.2f}"
              f"{str(r['flags_identical']):>13}{r['max_abs_du']:>10.1e}", flush=True)
    return rows


def _compare_line(k: int, batch: int, crow: dict) -> str:
    """One K's comparison with cbfpy: our rate, and each backend's with its speedup and its
    largest input difference from ours (or why it failed)."""
    line = [f"K = {k}, b = 0, batch {batch}: calm_jax "
            f"{crow['calm_jax_solves_per_s'] / 1e6:.3f} M solves/s (cone path "
            f"{crow['calm_jax_cone_solves_per_s'] / 1e6:.3f} M)"]
    for backend in bench.CBFPY_BACKENDS:
        if f"speedup_vs_{backend}" in crow:
            line.append(f"cbfpy+{backend} {crow[f'cbfpy_{backend}_solves_per_s'] / 1e6:.4f}"
                        f" M ({crow[f'speedup_vs_{backend}']:.1f}x; max |du| "
                        f"{crow[f'cbfpy_{backend}_max_abs_diff']:.1e} over "
                        f"{crow[f'cbfpy_{backend}_compared']})")
        else:
            line.append(f"cbfpy+{backend} failed: {crow[f'cbfpy_{backend}_error']}")
    return "; ".join(line)


def compare_rows(a: argparse.Namespace) -> list[dict]:
    """Time cbfpy against our filter at each K (:func:`calm_jax.run.bench.bench_cbfpy`),
    printing a line each; [] (with a note) if cbfpy is not installed."""
    rows = []
    for k in _ks(a.filter_k or DEFAULT_K):
        crow = bench.bench_cbfpy(a.filter_batch, a.repeats, k)
        if crow is None:
            print("\ncompare: cbfpy is not installed (pip install cbfpy 'elastiqp[jax]'); "
                  "skipped")
            break
        rows.append(crow)
        print(("\n" if k == 2 else "") + _compare_line(k, a.filter_batch, crow), flush=True)
    return rows


def machine() -> dict:
    """Where the figures were taken: platform, processor, cores and Python."""
    return {"platform": platform.platform(), "processor": platform.processor(),
            "cpu_count": os.cpu_count(), "python": sys.version}


def write_report(path: str, sections: dict) -> None:
    """Write the machine, JAX's version, backend and devices, and every section's rows
    (``rollout``, ``filter``, ``tables``, ``compare``, ``obstacles``, ``lanes``) to ``path``
    (JSON)."""
    write_json(path, {"machine": machine(), "jax": jax.__version__,
                      "backend": jax.default_backend(),
                      "devices": [str(d) for d in jax.devices()], **sections})


def run(a: argparse.Namespace) -> dict:
    """Every row the flags ask for, printed as each is timed; -> {section: rows}."""
    out = {"tables": table_rows() if a.tables else []}
    eng = Engine()  # (one runner for every rollout row and its profile)
    out["rollout"] = rollout_rows(a, eng)
    if a.profile:
        print("\nprofiles (one call each; shares of the kernel time summed over the devices):")
        bench.profile_rows(out["rollout"], eng)
    programs: dict = {}  # (each filter and shape compiled once)
    out["filter"] = filter_rows(a, programs) if a.filter_k else []
    out["obstacles"] = obstacle_rows(a, programs) if a.obstacles else []
    out["lanes"] = lanes_rows(a, programs) if a.lanes else []
    out["compare"] = compare_rows(a) if a.compare else []
    return out


def main(argv: list[str] | None = None) -> None:
    """``calm-jax-bench [flags]`` (``--help``)."""
    a = parser().parse_args(argv)
    if a.compare:  # (cbfpy missing: one line naming the extra, exit 2)
        extras.require("calm-jax-bench", "--compare", "compare")
    if a.json:
        check_output_dir(Path(a.json).parent, "calm-jax-bench")
    runtime.enable_host_devices()  # (no compilation cache: compile times are measured)
    sections = run(a)
    if a.json:
        write_report(a.json, {k: sections[k] for k in
                              ("rollout", "filter", "tables", "compare", "obstacles",
                               "lanes")})


if __name__ == "__main__":
    main()
