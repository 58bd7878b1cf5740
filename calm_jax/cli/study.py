"""The ``calm-jax-study`` command (also ``calm-jax +study=seeds``): a seed study of
:mod:`calm_jax.run.study` as a Hydra app over ``conf/``; ``+study=seeds`` is added when no
study is named.

    calm-jax-study study.n=10000 study.robots=[r0,r1,r2] study.out=results/seeds
"""

from __future__ import annotations

import sys

import hydra
from hydra.core.hydra_config import HydraConfig

from calm_jax.cli import extras
from calm_jax.config import schema
from calm_jax.io.files import check_output_dir
from calm_jax.run import runtime
from calm_jax.run.study import run_study, write_study


def study_app(cfg) -> None:
    """The Hydra task of a study (``calm-jax +study=seeds`` or ``calm-jax-study``): run it,
    write its files, print its summary; config errors exit 2, a study with no run exits 1."""
    c = schema.to_config(cfg)
    out = check_output_dir(c.study.out if c.study is not None and c.study.out else
                           HydraConfig.get().runtime.output_dir, "calm-jax-study")
    try:
        result = run_study(c)
    except schema.ConfigError as e:
        for p in e.problems:
            print(f"calm-jax-study: config error: {p}", file=sys.stderr)
        sys.exit(2)
    paths = write_study(result, out, figure=c.study.figure)
    _print_summary(result["summary"], paths)
    if all(e["runs"] == 0 for e in result["summary"]["robots"].values()):
        print("calm-jax-study: error: no run could run (every world failed)", file=sys.stderr)
        sys.exit(1)


def _print_summary(s: dict, paths: dict) -> None:
    """The console summary of a study (stderr): per robot, then timing and failed worlds."""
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
        print(f"calm-jax-study: {len(s['failed_worlds'])} of {s['worlds']} worlds could not be "
              f"built (their runs are 'world_failed' in runs.csv); first reasons: {first}",
              file=sys.stderr)


def main(argv: list[str] | None = None) -> None:
    """``calm-jax-study [hydra overrides]``: ``+study=seeds`` unless a study is named."""
    argv = sys.argv[1:] if argv is None else argv
    if not any(a.lstrip("+").startswith("study=") for a in argv):
        argv = ["+study=seeds", *argv]
    extras.check_hydra("calm-jax-study", argv)  # (a missing extra: one line, exit 2)
    sys.argv = [sys.argv[0], *argv]
    schema.register_configs()
    runtime.setup_process()
    hydra.main(version_base="1.3", config_path=schema.CONF_PATH, config_name="config")(study_app)()


if __name__ == "__main__":
    main()
