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
from calm_jax.run import runtime, stats
from calm_jax.run.study import run_study, write_study


def study_app(cfg) -> None:
    """The Hydra task of a study (``calm-jax +study=seeds`` or ``calm-jax-study``): run it,
    write its files, print its summary; config errors exit 2, a study with no run exits 1."""
    c = schema.to_config(cfg)
    out = check_output_dir(c.study.out if c.study is not None and c.study.out else
                           HydraConfig.get().runtime.output_dir, "calm-jax-study")
    try:
        result = run_study(c, out=out)
    except schema.ConfigError as e:
        for p in e.problems:
            print(f"calm-jax-study: config error: {p}", file=sys.stderr)
        sys.exit(2)
    paths = write_study(result, out, figure=c.study.figure)
    _print_summary(result["summary"], paths)
    if all(e["runs"] == 0 for e in result["summary"]["robots"].values()):
        print("calm-jax-study: error: no run could run (every world failed)", file=sys.stderr)
        sys.exit(1)


def _pct(x: float | None) -> str:
    """A proportion in percent as a reader quotes it: 0.2154 -> '21.5', 0 -> '0.0', below
    0.1 % two significant figures (0.0003 -> '0.03'); None -> 'n/a'."""
    if x is None:
        return "n/a"
    return f"{100 * x:.1f}" if x == 0 or x >= 0.001 else f"{100 * x:.2g}"


def _rate_text(e: dict) -> str:
    """'716 of 3333 = 21.5 % [20.1, 22.9]' (the exact 95 % interval), plus '(<= 0.09 %)', the
    one-sided upper bound, where the rate has one."""
    lo, hi = e["ci95"] or (None, None)
    text = f"{e['count']} = {_pct(e['rate'])} % [{_pct(lo)}, {_pct(hi)}]"
    if "upper95" in e:
        text += f" (<= {_pct(e['upper95'])} %)"
    return text


def _value_text(mean: float | None, ci: list | None, unit: str) -> str:
    """'0.412 m [0.398, 0.427]' (3 significant figures; no interval: the mean alone)."""
    if mean is None:
        return "n/a"
    return f"{mean:.3g}{unit}" + (f" [{ci[0]:.3g}, {ci[1]:.3g}]" if ci else "")


def _print_summary(s: dict, paths: dict) -> None:
    """The console summary of a study (stderr): per robot its rates and c_eff, the paired
    comparisons, the methods, then timing and failed worlds."""
    for robot, e in s["robots"].items():
        ce = e["metrics"].get("c_eff", {})
        print(f"{robot}: {e['runs']} runs; goal {_rate_text(e['reached_goal'])}; collisions "
              f"{_rate_text(e['collided'])}; certified {_rate_text(e['certified'])}, collided "
              f"while certified {_rate_text(e['certified_and_collided'])}; c_eff "
              f"{_value_text(ce.get('mean'), ce.get('ci95'), ' m')}", file=sys.stderr)
    for pair, cmp in s["paired"].items():
        parts = []
        for metric, unit, scale in (("c_eff", " m", 1), ("t_goal", " s", 1),
                                    ("reached_goal", " pp", 100)):
            d = cmp[metric]
            if d["mean_difference"] is None:
                continue
            ci = [scale * x for x in d["ci95"]] if d["ci95"] else None
            p = "" if d["p_signed_rank"] is None else f", p {d['p_signed_rank']:.2g}"
            parts.append(f"{metric} {_value_text(scale * d['mean_difference'], ci, unit)} "
                         f"({d['n']} pairs{p})")
        print(f"{pair.replace('-', ' - ')} on the same worlds and seeds: " + "; ".join(parts),
              file=sys.stderr)
    print(f"(95 % intervals: rates exact Clopper-Pearson, '<=' the one-sided upper bound; means "
          f"and differences a bootstrap over worlds ({stats.BOOTSTRAP_RESAMPLES} resamples); p the "
          "Wilcoxon signed-rank test of the paired differences; summary.json names each "
          "figure's method)",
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
