"""Results in a tracker: a Hydra callback that logs every job to MLflow
(``hydra/callbacks=mlflow``; the mlflow extra, ``pip install 'calm-jax[mlflow]'``).

Each Hydra job (a ``calm-jax`` run, every job of a ``-m`` sweep, a ``calm-jax-study``) becomes
one MLflow run, named after the job's overrides, in the experiment ``experiment``:

* params: the job's resolved config, flattened (``robot.gamma``, ``supervisor.betas``, ...;
  Hydra's own section left out);
* metrics: the numeric entries of its ``metrics.json`` (per seed study, ``seeds > 1``: the
  summary's means, ``<key>.mean``), or for a study the per-robot figures of ``summary.json``
  (``r2.reached_goal.rate``, ``r2.collided.upper95``, ``r2.c_eff.mean``, ...);
* artifacts: ``metrics.json`` or ``summary.json`` and ``runs.csv``, as written.

``tracking_uri`` null is MLflow's default (``./mlruns``, its embedded local store: no server).
A job that failed is logged with status FAILED and no metrics. TensorBoard or W&B would be
further callbacks of the same shape.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from calm_jax.io.files import METRICS_FILE, RUNS_FILE, SUMMARY_FILE


def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts as one level of dotted keys: {"a": {"b": 1}} -> {"a.b": 1}."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    out: dict[str, Any] = {}
    for k, v in tree.items():
        out |= flatten(v, f"{prefix}.{k}" if prefix else str(k))
    return out


def _number(v) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, int | float) and math.isfinite(v):
        return float(v)
    return None


def job_metrics(metrics: dict) -> dict[str, float]:
    """The numeric figures of a job's metrics.json (the summary's means when it ran seeds)."""
    if "summary" in metrics:
        flat = {f"{k}.mean": s.get("mean") for k, s in metrics["summary"].items()
                if isinstance(s, dict)}
    else:
        flat = flatten(metrics)
    return {k: x for k, v in flat.items() if (x := _number(v)) is not None}


def study_metrics(summary: dict) -> dict[str, float]:
    """A study's per-robot figures: every rate's count, rate, interval and upper bound, every
    metric's mean and interval (``<robot>.<name>.<figure>``), and the run count."""
    out = {"runs": float(summary["runs"])}
    for robot, e in summary["robots"].items():
        for name, fig in e.items():
            if name == "metrics":
                for m, s in fig.items():
                    out |= {f"{robot}.{m}.{k}": v for k, v in _figures(s).items()}
            elif isinstance(fig, dict):
                out |= {f"{robot}.{name}.{k}": v for k, v in _figures(fig).items()}
            elif (x := _number(fig)) is not None:
                out[f"{robot}.{name}"] = x
    return out


def _figures(fig: dict) -> dict[str, float]:
    out = {k: x for k in ("count", "rate", "mean", "upper95", "n")
           if (x := _number(fig.get(k))) is not None}
    ci = fig.get("ci95")
    if isinstance(ci, list | tuple) and len(ci) == 2 and all(_number(c) is not None for c in ci):
        out |= {"ci95_lo": float(ci[0]), "ci95_hi": float(ci[1])}
    return out


class MLflowCallback(Callback):
    """Log each Hydra job to MLflow (see the module doc)."""

    def __init__(self, tracking_uri: str | None = None, experiment: str = "calm-jax") -> None:
        self.tracking_uri = tracking_uri
        self.experiment = experiment

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        import mlflow

        if self.tracking_uri:
            mlflow.set_tracking_uri(self.tracking_uri)
        mlflow.set_experiment(self.experiment)
        out = Path(config.hydra.runtime.output_dir)
        study = config.get("study")
        if study is not None and study.get("out"):
            out = Path(study.out)  # (calm-jax-study writes there instead)
        task = {k: OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
                for k, v in config.items() if k != "hydra"}  # (hydra.job.num: unset in a run)
        failed = getattr(getattr(job_return, "status", None), "name", "") == "FAILED"
        mlflow.start_run(run_name=config.hydra.job.override_dirname or config.hydra.job.name)
        try:
            mlflow.log_params({k: (json.dumps(v) if isinstance(v, list | dict) else str(v))[:500]
                               for k, v in flatten(task).items()})
            mlflow.set_tag("hydra.output_dir", str(out))
            if not failed:
                for name, figures, files in ((SUMMARY_FILE, study_metrics, (RUNS_FILE,)),
                                             (METRICS_FILE, job_metrics, ())):
                    if (out / name).exists():  # (a study's folder, else a job's)
                        mlflow.log_metrics(figures(json.loads((out / name).read_text())))
                        for f in (name, *files):
                            if (out / f).exists():
                                mlflow.log_artifact(str(out / f))
                        break
        finally:
            mlflow.end_run(status="FAILED" if failed else "FINISHED")
