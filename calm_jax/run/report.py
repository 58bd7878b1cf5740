"""A job's metrics as written to ``metrics.json`` (docs/design.md, 'Metrics'): the per-run
metric keys, the conversion of a batch's arrays to Python values, the summary over a job's seeds
and the fields that identify a job (host-side, plain Python and numpy)."""

from __future__ import annotations

import math

import numpy as np

from calm_jax.config import schema
from calm_jax.model.certificate import failed_names
from calm_jax.model.status import status_names
from calm_jax.run import stats

METRIC_KEYS = ("reached_goal", "collided", "min_true_h", "c_eff", "cbf_active_frac",
               "mean_intervention", "t_goal", "n_switches", "mean_beta", "infeasible_steps",
               "p1_violation_frac", "certified")
"""The per-run metrics (docs/design.md, 'Metrics') and ``certified`` (plus identifying fields
added per job, and ``certificate``: the names of the guarantee's preconditions that failed)."""
PROPORTIONS = ("reached_goal", "collided", "certified")
"""Boolean metrics: their summary is a rate with an exact (Clopper-Pearson) interval."""
EXTRA_KEYS = ("final_progress", "mean_margin")
"""Per-run diagnostics written beside the metric keys (and summarised over seeds)."""
OBJECTIVE_KEYS = METRIC_KEYS + EXTRA_KEYS
"""The metrics an objective (``objective.metrics``) may name."""
STATISTICS = {"mean": np.mean, "median": np.median, "min": np.min, "max": np.max}
"""Statistics of an objective over a job's seeds (``objective.statistic``)."""


def to_python(v):
    """A 0-d array as a Python bool, int or float (NaN -> None, JSON's null)."""
    v = np.asarray(v)
    if v.dtype == bool:
        return bool(v)
    if np.issubdtype(v.dtype, np.integer):
        return int(v)
    f = float(v)
    return None if math.isnan(f) else f


def identifying_fields(cfg: schema.Config) -> dict:
    """The config fields that identify a job in metrics.json and summary.csv."""
    return {"world": cfg.world.name, "robot": cfg.robot.name, "seed": cfg.seed,
            "sigma_max": cfg.perception.sigma_max, "gamma": cfg.robot.gamma,
            "T": cfg.supervisor.T, "T_hold": cfg.supervisor.T_hold,
            "eta_rel": cfg.supervisor.eta_rel, "eta_up": cfg.supervisor.eta_up,
            "h_rel": cfg.supervisor.h_rel, "h_up": cfg.supervisor.h_up,
            "experiment": cfg.experiment}


def run_metrics(m: dict, i: int) -> dict:
    """Python metrics of run i of a batch (the keys of docs/design.md, 'Metrics', the
    certificate, status names)."""
    out = {k: to_python(m[k][i]) for k in METRIC_KEYS}
    out["certificate"] = failed_names(m["certificate"][i])
    out["status"] = status_names(int(m["status"][i]))
    for k in EXTRA_KEYS:
        out[k] = to_python(m[k][i])
    return out


def seed_summary(rows: list[dict], clusters: list | None = None) -> dict:
    """Mean and 95 % interval of every metric over runs (a job's seeds; a study's runs of one
    robot), each with its ``method`` (:mod:`calm_jax.run.stats`): exact Clopper-Pearson for
    the proportions (:data:`PROPORTIONS`), and for the other means Student's t, or, given
    ``clusters`` (each run's world), a bootstrap over the clusters. ``ci95`` is None where
    no interval exists (fewer than 2 runs or clusters; a non-finite value among them);
    non-finite values (c_eff with no opening passed) count in ``n`` and ``mean`` only."""
    out = {}
    for k in METRIC_KEYS + EXTRA_KEYS:
        vals = np.array([np.nan if r[k] is None else float(r[k]) for r in rows])
        keep = ~np.isnan(vals)
        ok = vals[keep]
        if len(ok) == 0:
            out[k] = {"mean": None, "ci95": None, "n": 0, "method": None}
            continue
        entry = {"mean": float(ok.mean()), "n": len(ok)}
        if k in PROPORTIONS:
            entry |= {"ci95": stats.rate_interval(int(ok.sum()), len(ok)),
                      "method": stats.METHODS["rate"]}
        elif not np.all(np.isfinite(ok)):
            entry |= {"ci95": None, "method": None}
        elif clusters is None:
            entry |= {"ci95": stats.mean_interval(ok), "method": stats.METHODS["mean"]}
        else:
            entry |= {"ci95": stats.clustered_mean_interval(ok, np.asarray(clusters)[keep]),
                      "method": stats.METHODS["clustered"]}
        out[k] = entry
    return out


def objective_value(obj: schema.ObjectiveConf, rows: list[dict]) -> float | list[float]:
    """The value a job returns to a sweeper (:class:`calm_jax.config.schema.ObjectiveConf`): per
    metric, ``obj.statistic`` over the seeds of the metric, where a run that failed (a status
    in ``obj.failed``; a null or non-finite value) counts as ``obj.penalty``. -> a float for one
    metric, a list for several."""
    values = []
    for name in obj.metrics:
        per_seed = []
        for r in rows:
            v = r[name]
            failed = (v is None or not math.isfinite(float(v))
                      or any(s in obj.failed for s in r["status"]))
            per_seed.append(float(obj.penalty) if failed else float(v))
        values.append(float(STATISTICS[obj.statistic](per_seed)))
    return values[0] if len(values) == 1 else values


def job_metrics(cfg: schema.Config, rows: list[dict]) -> dict:
    """A job's metrics.json content from its per-seed rows: the identifying fields and the one
    row (seeds = 1), or every row and their summary (seeds > 1); with an objective set, also
    its value under ``objective``."""
    ident = identifying_fields(cfg)
    if cfg.seeds == 1:
        out = {**ident, **rows[0]}
    else:
        out = {**ident, "seeds": rows, "n_seeds": len(rows), "summary": seed_summary(rows)}
    if cfg.objective.metrics:
        out["objective"] = objective_value(cfg.objective, rows)
    return out


def returned_value(metrics: dict):
    """What a job returns to Hydra: its objective when one is set, else its metrics."""
    return metrics["objective"] if "objective" in metrics else metrics
