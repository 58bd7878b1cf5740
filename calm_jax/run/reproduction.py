"""The paper's experiments E1-E3 and E4 (the robots: each dynamics under R0/R1/R2) as one
batched call of :mod:`calm_jax.run.engine`: composing their jobs from ``conf/experiment/e*.yaml``
(exactly as ``calm-jax -m +experiment=eN`` would compose them), running them, and the data of
Tables I-VIII and E4, Figures 9-13 and ``report.md`` beside the paper's numbers. The command
line that writes them is :mod:`calm_jax.cli.reproduce` (``calm-jax-reproduce --out DIR``).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calm_jax.config import schema
from calm_jax.model.perception import Perception
from calm_jax.run import engine
from calm_jax.worlds.builders import build_world
from calm_jax.worlds.world import World

EXPERIMENTS = ("e1", "e2", "e3", "e4")
DYNAMICS_COLORS = {"single_integrator": "tab:green", "unicycle": "tab:purple",
                   "double_integrator": "tab:brown"}
E2_PARAMS = (("T", "II"), ("T_hold", "III"), ("eta_rel", "IV"), ("eta_up", "V"),
             ("h_rel", "VI"), ("h_up", "VII"))

PAPER_TABLE_I = {  # (world, robot) -> (c_eff, % CBF, |du| / N)
    ("gap", "r0"): (0.97, 55.7, 0.56), ("gap", "r1"): (0.45, 30.6, 0.47),
    ("gap", "r2"): (0.34, 36.5, 0.47), ("cluttered", "r0"): (1.08, 83.3, 0.46),
    ("cluttered", "r1"): (0.41, 83.1, 0.34), ("cluttered", "r2"): (0.34, 77.4, 0.30)}
PAPER_E2 = {  # param -> (values, t_goal, switches, mean beta)
    "T": ([1, 5, 25, 50, 75, 100], [35.02, 35.02, 36.72, 39.36, 39.40, 40.48],
          [23, 23, 10, 8, 8, 8], [91.29, 92.88, 94.79, 94.82, 94.69, 93.90]),
    "T_hold": ([1, 5, 25, 50, 75, 100], [35.02, 35.02, 38.52, 42.42, 42.90, 43.68],
               [56, 23, 13, 8, 5, 5], [93.63, 92.88, 89.38, 88.86, 86.78, 85.50]),
    "eta_rel": ([0.01, 0.02, 0.03, 0.04, 0.05], [35.74, 35.02, 35.02, 35.02, 35.02],
                [21, 23, 23, 25, 24], [92.88, 92.88, 92.71, 92.63, 92.54]),
    "eta_up": ([0.03, 0.05, 0.07, 0.09, 0.11], [35.74, 35.02, 35.74, 35.74, 35.74],
               [23, 23, 19, 18, 18], [93.06, 92.88, 92.67, 91.99, 91.72]),
    "h_rel": ([0.01, 0.02, 0.03, 0.04, 0.05], [35.02, 35.02, 35.74, 34.40, 34.40],
              [21, 23, 21, 31, 31], [92.94, 92.88, 92.79, 92.90, 92.69]),
    "h_up": ([0.04, 0.06, 0.08, 0.10, 0.12], [35.74, 35.02, 35.74, 35.02, 35.02],
             [23, 23, 13, 11, 11], [93.01, 92.88, 92.69, 92.47, 92.32])}
PAPER_E3 = {0.1: 0.34, 0.15: 0.51, 0.2: 0.65}


def experiment_jobs(name: str) -> list[tuple[list[str], object]]:
    """(overrides, composed DictConfig) of every job of ``conf/experiment/<name>.yaml``."""
    from hydra import compose, initialize_config_dir
    from hydra.core.plugins import Plugins
    from hydra.plugins.sweeper import Sweeper


    schema.register_configs()
    with initialize_config_dir(config_dir=schema.CONF_DIR, version_base="1.3"):
        base = [f"+experiment={name}"]
        hc = compose(config_name="config", overrides=base, return_hydra_config=True)
        # the class as Hydra's plugin scan loaded it (a plain import would see other bases)
        sweeper_cls = next(c for c in Plugins.instance().discover(Sweeper)
                           if c.__name__ == "CalmSweeper")
        sw = sweeper_cls(params=hc.hydra.sweeper.params,
                         one_at_a_time=hc.hydra.sweeper.get("one_at_a_time"))
        jobs = sw.job_list([])
        return [(job, compose(config_name="config", overrides=base + job + ["sim.record=true"]))
                for job in jobs]


def _fmt(v, nd=2):
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


@dataclass(frozen=True)
class Table:
    """One table of the report: written as ``<stem>.csv`` and ``<stem>.md``."""

    stem: str
    header: list[str]
    rows: list[list]
    caption: str

    def csv_bytes(self) -> bytes:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.header)
        w.writerows([["" if v is None else v for v in r] for r in self.rows])
        return buf.getvalue().encode()

    def markdown(self) -> str:
        md = [f"**{self.caption}**", "", "| " + " | ".join(self.header) + " |",
              "|" + "---|" * len(self.header)]
        md += ["| " + " | ".join(_fmt(v) for v in r) + " |" for r in self.rows]
        return "\n".join(md) + "\n"


def _mean(vals):
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals else None


def table_e1(e1: dict) -> Table:
    header = ["metric"] + [f"{w} {r.upper()}" for w in ("gap", "cluttered")
                           for r in ("r0", "r1", "r2")]
    keys = [("c_eff [m]", "c_eff", 1), ("% CBF", "cbf_active_frac", 100),
            ("mean ‖Δu‖ per intervention", "mean_intervention", 1),
            ("reached goal (of 3)", "reached_goal", None), ("collisions", "collided", None),
            ("t_goal [s]", "t_goal", 1), ("min true h [m]", "min_true_h", 1),
            ("certified (of 3)", "certified", None),
            ("preconditions that failed", "certificate", "names")]
    rows, paper = [], []
    for label, key, scale in keys:
        row = [label]
        for w in ("gap", "cluttered"):
            for r in ("r0", "r1", "r2"):
                ms = [m for (ww, rr, _), m in e1.items() if ww == w and rr == r]
                vals = [m[key] for m in ms]
                if scale is None:
                    row.append(int(sum(bool(v) for v in vals)))
                elif scale == "names":  # every precondition that failed in some seed
                    row.append(", ".join(sorted({n for v in vals for n in v})) or "none")
                elif key == "min_true_h":
                    row.append(min(vals))
                else:
                    v = _mean(vals)
                    row.append(None if v is None else v * scale)
        rows.append(row)
    for i, label in enumerate(("paper c_eff [m]", "paper % CBF", "paper mean ‖Δu‖")):
        paper.append([label] + [PAPER_TABLE_I[(w, r)][i] for w in ("gap", "cluttered")
                                for r in ("r0", "r1", "r2")])
    return Table("table1_e1", header, rows + paper,
                 "Table I - E1: overall performance (mean over 3 seeds; paper rows below)")


def tables_e2(e2: dict) -> list[Table]:
    e2_tables = []
    for param, roman in E2_PARAMS:
        vals, pt, ps, pb = PAPER_E2[param]
        header = [param] + [str(v) for v in vals]
        ours = {v: e2.get((param, v)) for v in vals}

        def row(label, key, ours=ours, vals=vals):
            return [label] + [None if ours[v] is None or ours[v].get("error")
                              else ours[v][key] for v in vals]

        rows = [row("t_goal [s]", "t_goal"), row("N_switches", "n_switches"),
                row("mean beta", "mean_beta"),
                ["status"] + [("invalid: " + ours[v]["error"]) if ours[v] and ours[v].get("error")
                              else ", ".join(ours[v]["status"]) for v in vals],
                ["paper t_goal [s]"] + pt, ["paper N_switches"] + ps, ["paper mean beta"] + pb]
        e2_tables.append(Table(f"table{roman.lower()}_e2_{param}", header, rows,
                               f"Table {roman} - E2: sensitivity to {param} (R2, Gap, seed 0)"))
    return e2_tables


def table_e3(e3: dict) -> Table:
    sig = sorted(e3)
    rows = [["c_eff [m]"] + [e3[s]["c_eff"] for s in sig],
            ["reached goal"] + [e3[s]["reached_goal"] for s in sig],
            ["mean margin M [m]"] + [e3[s]["mean_margin"] for s in sig],
            ["paper c_eff [m]"] + [PAPER_E3.get(s) for s in sig]]
    return Table("table8_e3", ["sigma_max"] + [str(s) for s in sig], rows,
                 "Table VIII - E3: effect of sigma_max (R2, Gap, seed 0)")


def table_e4(e4: dict) -> Table:
    """E4: one row per dynamics and robot; per world the mean c_eff, goals and collisions (of
    3 seeds), mean time to goal and % CBF active."""
    rows = []
    for dyn in DYNAMICS_COLORS:
        for r in ("r0", "r1", "r2"):
            row = [dyn, r.upper()]
            for w in ("gap", "cluttered"):
                ms = [m for (d, ww, rr, _), m in e4.items() if (d, ww, rr) == (dyn, w, r)]
                row += [_mean([m["c_eff"] for m in ms]), sum(bool(m["reached_goal"]) for m in ms),
                        sum(bool(m["collided"]) for m in ms), _mean([m["t_goal"] for m in ms]),
                        _mean([100 * m["cbf_active_frac"] for m in ms])]
            rows.append(row)
    header = ["dynamics", "robot"] + [f"{w} {k}" for w in ("gap", "cluttered") for k in (
        "c_eff [m]", "goal (of 3)", "collisions", "t_goal [s]", "% CBF")]
    return Table("table_e4_robots", header, rows,
                 "Table E4 - robots: each dynamics under R0/R1/R2 (3 seeds, paper "
                 "defaults; t_goal over the runs that reached the goal)")


def _e2_cell(overrides: list[str], cfg: schema.Config) -> tuple[str, float]:
    """(parameter, value) of an E2 job: one-at-a-time, so its single override names the
    supervisor parameter it varies."""
    key = overrides[0].split("=")[0].removeprefix("supervisor.")
    return key, getattr(cfg.supervisor, key)


def _sign(x) -> int:
    return int(x > 0) - int(x < 0)


def e2_agreement(e2: dict) -> dict:
    """Direction agreement of our E2 with the paper's Tables II-VII: for each parameter and
    metric (t_goal, n_switches), the sign of the change from the first to the last swept value
    (our last VALID value: eta_rel = 0.05 is rejected, eta_rel < eta_up), ours vs the paper's;
    -> {"agree": n of 12, "cases": [(param, metric, ours, paper, agree)]}. An unreached goal
    makes t_goal's direction undefined (no agreement)."""
    cases = []
    for param, _ in E2_PARAMS:
        vals, pt, ps, _ = PAPER_E2[param]
        ours = [e2.get((param, v)) for v in vals]
        ours = [m for m in ours if m is not None and not m.get("error")]
        for metric, paper in (("t_goal", pt), ("n_switches", ps)):
            a, b = (ours[0][metric], ours[-1][metric]) if ours else (None, None)
            mine = None if a is None or b is None else _sign(b - a)
            theirs = _sign(paper[-1] - paper[0])
            cases.append((param, metric, mine, theirs, mine == theirs))
    return {"agree": sum(c[-1] for c in cases), "cases": cases}


def readings_jobs() -> list[tuple[tuple[str, str], str, list[str], schema.Config]]:
    """E2 and E1's R2 jobs under every progress reading of the supervisor (source x reading):
    -> [((source, reading), experiment, overrides, config)]."""
    from calm_jax.model.supervisor import READINGS, SOURCES

    base = [(e, ov, schema.to_config(cfg)) for e in ("e1", "e2") for ov, cfg in experiment_jobs(e)]
    base = [(e, ov, cfg) for e, ov, cfg in base if e == "e2" or cfg.robot.name == "r2"]
    return [((src, rd), e, ov, schema.replace(cfg, **{
                "supervisor.progress_source": src, "supervisor.progress": rd}))
            for rd in READINGS for src in SOURCES for e, ov, cfg in base]  # (records kept:
    # the same static signature as E1-E3, so the whole reproduction stays one compilation)


def table_readings(results: dict) -> Table:
    """One row per progress reading: E2's direction agreement with Tables II-VII, switches at
    the paper's defaults, and E1's R2 results."""
    rows = []
    for reading, jobs in results.items():
        e2 = {_e2_cell(ov, cfg): m for e, ov, cfg, m in jobs if e == "e2"}
        e1 = [(cfg.world.name, m) for e, ov, cfg, m in jobs if e == "e1"]
        agree = e2_agreement(e2)
        sw = e2.get(("T", 5), {}).get("n_switches")
        off = [f"{p} {'switches' if m == 'n_switches' else m}" for p, m, _, _, ok
               in agree["cases"] if not ok]
        row = [f"{reading[0]} / {reading[1]}", f"{agree['agree']} of 12", ", ".join(off) or
               "none", sw]
        for w in ("gap", "cluttered"):
            ms = [m for ww, m in e1 if ww == w]
            row += [_mean([m["c_eff"] for m in ms]), sum(bool(m["reached_goal"]) for m in ms)]
        row.append(sum(bool(m["collided"]) for _, m in e1))
        rows.append(row)
    header = ["progress source / reading", "E2 directions as the paper", "disagreeing",
              "switches at defaults "
              "(paper 23)", "gap R2 c_eff [m]", "gap R2 goal (of 3)", "cluttered R2 c_eff [m]",
              "cluttered R2 goal (of 3)", "R2 collisions"]
    return Table("e2_readings", header, rows,
                 "E2 readings - the supervisor's progress metric Pi_T: E2's direction "
                 "agreement with Tables II-VII (t_goal and N_switches, first to last "
                 "value) and E1's R2 results, per reading")


# -- running ----------------------------------------------------------------------------------

Progress = Callable[[str], None]
ExperimentJob = tuple[str, list[str], object]
"""(experiment, overrides, composed DictConfig) of one E1-E4 job."""
ReadingJob = tuple[tuple[str, str], str, list[str], schema.Config]
"""((progress source, reading), experiment, overrides, config) of one E2-readings job."""


@dataclass
class Reproduction:
    """The outcome of every job, keyed as the tables and figures read it."""

    jobs: list[ExperimentJob]
    readings_jobs: list[ReadingJob]
    compiles: int = 0  # compilations of the batched rollout the call made
    metrics: list[dict] = field(default_factory=list)  # metrics.json: one row per E1-E4 job
    e1: dict = field(default_factory=dict)  # (world, robot, seed) -> metrics
    e2: dict = field(default_factory=dict)  # (parameter, value) -> metrics (or its error)
    e3: dict = field(default_factory=dict)  # sigma_max -> metrics
    e4: dict = field(default_factory=dict)  # (dynamics, world, robot, seed) -> metrics
    recs: dict = field(default_factory=dict)  # E1 (world, robot) -> records of seed 0
    e3_recs: dict = field(default_factory=dict)  # E3 sigma_max -> records
    e4_paths: dict = field(default_factory=dict)  # E4 world -> dynamics -> R2's (T, 2) path
    readings: dict = field(default_factory=dict)  # (source, reading) -> [(e, ov, cfg, metrics)]


def compose_jobs(say: Progress) -> tuple[list[ExperimentJob], list[ReadingJob]]:
    """Every E1-E4 job and every E2-readings job, announcing each experiment's count."""
    jobs: list[ExperimentJob] = []
    for e in EXPERIMENTS:
        ej = experiment_jobs(e)
        say(f"{e}: {len(ej)} jobs composed from conf/experiment/{e}.yaml")
        jobs += [(e, ov, cfg) for ov, cfg in ej]
    rjobs = readings_jobs()
    say(f"E2 readings: {len(rjobs)} jobs (E2 and E1's R2 under each progress reading)")
    return jobs, rjobs


def _job_metrics(res: engine.JobResult) -> dict:
    return res.metrics if res.error is None else {"error": "; ".join(res.error.problems)}


def _collect(rep: Reproduction, e: str, ov: list[str], raw, res: engine.JobResult) -> None:
    """File one E1-E4 job's result under its experiment's keys."""
    cfg = schema.to_config(raw)
    m = _job_metrics(res)
    rep.metrics.append({"experiment": e, "overrides": ov, **m})
    if e == "e1" and res.error is None:
        rep.e1[(cfg.world.name, cfg.robot.name, cfg.seed)] = m
        if cfg.seed == 0:
            rep.recs[(cfg.world.name, cfg.robot.name)] = res.records
    elif e == "e2":
        rep.e2[_e2_cell(ov, cfg)] = m
    elif e == "e4" and res.error is None:
        rep.e4[(cfg.dynamics.name, cfg.world.name, cfg.robot.name, cfg.seed)] = m
        if cfg.seed == 0 and cfg.robot.name == "r2":
            rep.e4_paths.setdefault(cfg.world.name, {})[cfg.dynamics.name] = np.asarray(
                res.records["x"])[np.asarray(res.records["alive"])][:, :2]
    elif e == "e3" and res.error is None:
        rep.e3[cfg.perception.sigma_max] = m
        rep.e3_recs[cfg.perception.sigma_max] = res.records


def run_reproduction(jobs: list[ExperimentJob], rjobs: list[ReadingJob], *,
                     progress: Progress | None = None) -> Reproduction:
    """Run every job in ONE batched engine call; -> their results, filed."""
    rep = Reproduction(jobs, rjobs)
    compiles = engine.compile_count()
    results = engine.run_configs([cfg for _, _, cfg in jobs] + [j[3] for j in rjobs],
                                 progress=progress)
    rep.compiles = engine.compile_count() - compiles
    for (reading, e, ov, cfg), res in zip(rjobs, results[len(jobs):], strict=True):
        rep.readings.setdefault(reading, []).append((e, ov, cfg, _job_metrics(res)))
    for (e, ov, raw), res in zip(jobs, results[:len(jobs)], strict=True):
        _collect(rep, e, ov, raw, res)
    return rep


# -- tables, figures, report ------------------------------------------------------------------

def tables(rep: Reproduction) -> list[Table]:
    """Tables I-VIII, E2 readings and E4, in the report's order."""
    return [table_e1(rep.e1), *tables_e2(rep.e2), table_e3(rep.e3),
            table_readings(rep.readings), table_e4(rep.e4)]


def paper_worlds() -> tuple[dict[str, World], Perception]:
    """The Gap and Cluttered worlds and the perception model of the default config."""
    base = schema.Config()
    worlds = {w: build_world(schema.replace(base, **{"world.name": w}).world)
              for w in ("gap", "cluttered")}
    pe = base.perception
    perc = Perception(*(np.float64(v) for v in (pe.sigma_min, pe.sigma_max, pe.s_max,
                                                 pe.confidence, pe.noise_trunc)))
    return worlds, perc


def _trace(rec, key):
    alive = np.asarray(rec["alive"])
    y = np.asarray(rec[key])[alive]
    return np.arange(len(y)) * 0.02, y


def e1_trajectories(recs: dict, worlds) -> dict:
    """Figure 9: world -> robot -> E1's true path (seed 0)."""
    return {w: {r: np.asarray(rec["x"])[np.asarray(rec["alive"])] for (ww, r), rec in
                recs.items() if ww == w} for w in worlds}


def e1_margin_panels(recs: dict, worlds) -> dict:
    """Figure 10: per world, each robot's margin over time (seed 0)."""
    return {f"{w} world (seed 0)": {r.upper(): _trace(recs[(w, r)], "margin")
                                    for r in ("r0", "r1", "r2")} for w in worlds}


def e3_noise_panels(e3_recs: dict) -> dict:
    """Figure 11: per sigma_max, the estimated and the true noise over time."""
    panels = {}
    for s, rec in sorted(e3_recs.items()):
        t, est = _trace(rec, "sigma_star")
        _, true = _trace(rec, "sigma_true")
        panels[f"sigma_max = {s}"] = {r"estimated $\tilde\sigma^*(\hat x)$": (t, est),
                                      r"true $\sigma(x)$": (t, true)}
    return panels


def e3_margin_panels(e3_recs: dict) -> dict:
    """Figure 12: one panel, the margin over time for each sigma_max."""
    lines = {f"sigma_max = {s}": _trace(rec, "margin") for s, rec in sorted(e3_recs.items())}
    return {"Gap world, R2, seed 0": lines}


def report_text(rep: Reproduction, table_texts: list[str], figure_stems: list[tuple[str, str]],
                run_s: float, total: float) -> str:
    """``report.md``: the run's account, the certificates, every table and figure
    (``figure_stems``: (stem, file name) of each)."""
    jobs = rep.jobs
    counts = ", ".join(f"{e}: {sum(j[0] == e for j in jobs)}" for e in EXPERIMENTS)
    counts += f", E2 readings: {len(rep.readings_jobs)}"
    report = ["# calm-jax reproduction of CALM-CBF (E1-E3) and the robots (E4)", "",
              f"{len(jobs)} jobs ({counts}) in one batched call: {rep.compiles} compilation(s), "
              f"{run_s:.1f} s for the runs, "
              f"{total:.1f} s in all. Paper values are shown beside ours; see "
              "docs/reproduction.md for how our model differs.", ""]
    ok = [m for m in rep.metrics if "certified" in m]
    n_cert = sum(m["certified"] for m in ok)
    report += [f"Certificates (docs/model.md, 'Certificates'): {n_cert} of "
               f"{len(ok)} runs certified. The defaults use untruncated Gaussian noise "
               "(`noise_truncated` fails), and R2's lower levels read percentile envelopes "
               "(`beta_100` fails): these runs take the paper's risks, outside the guarantee.",
               ""]
    for t in table_texts:
        report += [t, ""]
    for stem, name in figure_stems:
        report += [f"![{stem}]({name})", ""]
    return "\n".join(report)
