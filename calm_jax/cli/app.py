"""The ``calm-jax`` command: a Hydra app over ``conf/``.

``calm-jax`` runs one job (default: Gap world, R0) and writes ``metrics.json`` to the run
folder; ``calm-jax -m ...`` runs a sweep (with the batched launcher: one compiled rollout for
all jobs, each job folder still gets ``.hydra/`` and ``metrics.json``).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from calm_jax.cli import extras, study
from calm_jax.config import schema
from calm_jax.dynamics import make_dynamics
from calm_jax.io import files
from calm_jax.run import engine, handoff, report, runtime

log = logging.getLogger("calm_jax")


def run_job(cfg: DictConfig) -> dict:
    """Task function: the job's result (precomputed by the batched launcher, or run now),
    written atomically to ``<output_dir>/metrics.json``. Raises ConfigError on bad input."""
    out = Path(HydraConfig.get().runtime.output_dir)
    res = handoff.take(engine.job_key(cfg))
    if res is None:
        res = engine.run_configs([cfg], progress=runtime.default_progress)[0]
    if res.error is not None:
        raise res.error
    files.write_json(out / files.METRICS_FILE, res.metrics)
    c = schema.to_config(cfg)
    if res.records is not None and c.sim.record:
        recs = res.records if isinstance(res.records, dict) else {
            f"seed{i}_{k}": v for i, r in enumerate(res.records) for k, v in r.items()}
        files.write_npz(out / files.RECORDS_FILE, recs)
    if c.sim.animate:
        _animate(c, res, out)
    m = res.metrics
    keys = ("reached_goal", "collided", "c_eff", "t_goal", "certified")
    if "summary" in m:  # seeds > 1: the means over seeds (rates for the booleans)
        brief = {k: m["summary"][k]["mean"] for k in keys}
    else:
        brief = {k: m.get(k) for k in keys} | {"certificate": m.get("certificate")}
    if "objective" in m:
        brief["objective"] = m["objective"]
    log.info("%s/%s seed %s: %s -> %s", m["world"], m["robot"], m["seed"], brief,
             out / files.METRICS_FILE)
    return report.returned_value(m)


def _animate(cfg: schema.Config, res, out: Path) -> None:
    """rollout.gif (seeds = 1) or rollout_seed<s>.gif for the first sim.animate_seeds seeds."""
    from calm_jax.io import animate

    recs = [res.records] if cfg.seeds == 1 else res.records[:cfg.sim.animate_seeds]
    for i, rec in enumerate(recs):
        seed = cfg.seed + i
        name = "rollout.gif" if cfg.seeds == 1 else f"rollout_seed{seed}.gif"
        path = animate.animate_rollout(res.world, rec, cfg.sim.dt, out / name,
                                       title=f"{cfg.world.name} / {cfg.robot.name.upper()} / "
                                             f"{cfg.dynamics.name} / seed {seed}",
                                       dyn=make_dynamics(cfg.dynamics))
        log.info("animation -> %s", path)


@hydra.main(version_base="1.3", config_path=schema.CONF_PATH, config_name="config")
def _app(cfg: DictConfig):
    if cfg.get("study") is not None:  # calm-jax +study=seeds study.n=10000 ...
        return study.study_app(cfg)
    try:
        return run_job(cfg)
    except schema.ConfigError as e:
        if HydraConfig.get().mode.name == "MULTIRUN":
            raise
        for p in e.problems:
            print(f"calm-jax: config error: {p}", file=sys.stderr)
        sys.exit(2)


def main() -> None:
    extras.check_hydra("calm-jax", sys.argv[1:])  # (a missing extra: one line, exit 2)
    schema.register_configs()
    runtime.setup_process()
    _app()


if __name__ == "__main__":
    main()
