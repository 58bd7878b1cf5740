"""``calm-jax-reproduce --out DIR``: the paper's experiments E1-E3 and E4 (the robots: each
dynamics under R0/R1/R2) in one batched call, with Tables I-VIII and E4 (Markdown and CSV),
Figures 9-13 (PNG) and ``report.md`` beside the paper's numbers. Jobs are composed from
``conf/experiment/e*.yaml`` exactly as ``calm-jax -m +experiment=eN`` would compose them.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from calm_jax.io import plots
from calm_jax.io.files import check_output_dir, write_atomic, write_json
from calm_jax.run import reproduction as rp
from calm_jax.run import runtime


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="calm-jax-reproduce", description=__doc__)
    ap.add_argument("--out", default="calm_jax_results", help="output folder")
    return ap.parse_args(argv)


def write_table(out: Path, table: rp.Table) -> str:
    """Write <stem>.csv and <stem>.md atomically; -> the Markdown text."""
    write_atomic(out / f"{table.stem}.csv", table.csv_bytes())
    text = table.markdown()
    write_atomic(out / f"{table.stem}.md", text.encode())
    return text


def write_figures(out: Path, rep: rp.Reproduction) -> list[Path]:
    """Figures 9-13 as PNG; -> their paths, in the report's order."""
    worlds, perc = rp.paper_worlds()
    margin = r"margin $M(\hat x)$ [m]"
    return [
        plots.fig_worlds(worlds, perc, out / "fig9_worlds.png",
                         rp.e1_trajectories(rep.recs, worlds)),
        plots.fig_traces(rp.e1_margin_panels(rep.recs, worlds), margin,
                         out / "fig10_margins.png",
                         "Fig. 10 - E1: safety margin of the most binding obstacle"),
        plots.fig_traces(rp.e3_noise_panels(rep.e3_recs), "noise [m]", out / "fig11_noise.png",
                         "Fig. 11 - E3: estimated vs true noise (R2, Gap)"),
        plots.fig_traces(rp.e3_margin_panels(rep.e3_recs), margin,
                         out / "fig12_margins_sigma.png",
                         "Fig. 12 - E3: safety margin for each sigma_max"),
        plots.fig_worlds(worlds, perc, out / "fig13_robots.png", rep.e4_paths,
                         rp.DYNAMICS_COLORS, " - E4: R2's true path per dynamics (seed 0)"),
    ]


def write_outputs(out: Path, rep: rp.Reproduction, t0: float, run_s: float) -> float:
    """metrics.json, the tables, the figures and report.md; -> seconds since ``t0``."""
    write_json(out / "metrics.json", rep.metrics)
    texts = [write_table(out, t) for t in rp.tables(rep)]
    figs = write_figures(out, rep)
    total = time.perf_counter() - t0
    report = rp.report_text(rep, texts, [(p.stem, p.name) for p in figs], run_s, total)
    write_atomic(out / "report.md", report.encode())
    return total


def main(argv: list[str] | None = None) -> None:
    a = parse_args(argv)
    runtime.setup_process()
    out = check_output_dir(a.out, "calm-jax-reproduce")
    t0 = time.perf_counter()
    say = runtime.default_progress
    jobs, rjobs = rp.compose_jobs(say)
    rep = rp.run_reproduction(jobs, rjobs, progress=say)
    run_s = time.perf_counter() - t0
    say(f"ran {len(jobs)} jobs in {run_s:.1f} s with {rep.compiles} compilation(s); "
        "writing outputs")
    total = write_outputs(out, rep, t0, run_s)
    say(f"done in {total:.1f} s: {out / 'report.md'}")


if __name__ == "__main__":
    main()
