"""Tune margin parameters by gradient through the rollout (optax Adam).

    python experiments/tune_margins.py                      # defaults in conf/tune.yaml
    python experiments/tune_margins.py tune.steps=60 run.robot.name=r1

Minimises mean soft_time + w * mean soft_violation (calm_jax.sim.diff) over training seeds, then
evaluates the defaults and the tuned parameters on held-out seeds with the exact metrics.
Writes loss.csv, loss.png, before_after.{md,csv,png} and tune.json (atomically) to tune.out or
the Hydra run folder.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import jax
import numpy as np
import optax
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from calm_jax.config import schema
from calm_jax.config.validate import validate
from calm_jax.core.sharding import stack_params
from calm_jax.io import plots
from calm_jax.io.files import write_atomic, write_json
from calm_jax.run import engine, runtime
from calm_jax.sim import diff


@dataclass
class TuneConf:
    steps: int = 30
    lr: float = 0.05
    train_seeds: int = 16
    test_seeds: int = 32
    test_seed0: int = 1000  # held-out seeds test_seed0 .. test_seed0 + test_seeds - 1
    violation_weight: float = 100.0
    out: str | None = None


@dataclass
class TuneApp:
    run: schema.Config = field(default_factory=schema.Config)
    tune: TuneConf = field(default_factory=TuneConf)


ConfigStore.instance().store(name="tune_schema", node=TuneApp)
schema.register_configs()


def tuned_config(cfg: schema.Config, p) -> schema.Config:
    """The run config carrying the (unbatched) parameters p."""
    return schema.replace(cfg, **{"robot.gamma": float(p.gamma),
                                  "robot.eps_scale": float(p.eps_scale),
                             "robot.gain": float(p.gain),
                             "supervisor.v_maxs": [float(v) for v in p.supervisor.v_maxs]})


def evaluate(cfg: schema.Config, seed0: int, n: int) -> dict:
    """Exact metrics on seeds seed0 .. seed0 + n - 1 (one batched job with a seed axis)."""
    res = engine.run_configs([schema.replace(cfg, seed=seed0, seeds=n)])[0]
    if res.error:
        raise res.error
    rows = res.metrics["seeds"]
    return {"t_goal": np.mean([r["t_goal"] for r in rows if r["t_goal"] is not None] or [np.nan]),
            "reached": sum(r["reached_goal"] for r in rows),
            "collisions": sum(r["collided"] for r in rows),
            "c_eff": np.mean([r["c_eff"] for r in rows]),
            "cbf_active_pct": 100 * np.mean([r["cbf_active_frac"] for r in rows]),
            "min_true_h": min(r["min_true_h"] for r in rows), "n": n}


@hydra.main(version_base="1.3", config_path=schema.CONF_DIR, config_name="tune")
def main(app) -> None:
    tc: TuneConf = OmegaConf.to_object(app.tune)
    cfg = validate(schema.to_config(app.run))
    out = Path(tc.out or HydraConfig.get().runtime.output_dir)
    say = runtime.default_progress
    g = engine.seed_group(cfg, tc.train_seeds, scan=True)
    params = stack_params(g.params)
    p0 = jax.tree.map(lambda a: a[0], params)
    theta = diff.init_theta(p0, g.static.dt)
    vg = diff.value_and_grad(g.static)
    opt = optax.adam(tc.lr)
    state = opt.init(theta)
    history, step_s = [], []
    for k in range(tc.steps):
        t0 = time.perf_counter()
        value, grad = vg(theta, g.worlds, g.tables, params, tc.violation_weight)
        value = float(value)
        step_s.append(time.perf_counter() - t0)
        updates, state = opt.update(grad, state)
        theta = optax.apply_updates(theta, updates)
        p = diff.apply_theta(p0, theta, g.static.dt)
        history.append({"step": k, "loss": value, "gamma": float(p.gamma),
                        "eps_scale": float(p.eps_scale), "gain": float(p.gain),
                        "v_maxs": [float(v) for v in p.supervisor.v_maxs], "seconds": step_s[-1]})
        say(f"step {k + 1}/{tc.steps}: loss {value:.4f} ({step_s[-1]:.1f} s)")
    tuned = tuned_config(cfg, diff.apply_theta(p0, theta, g.static.dt))
    before = evaluate(cfg, tc.test_seed0, tc.test_seeds)
    after = evaluate(validate(tuned), tc.test_seed0, tc.test_seeds)
    keys = ["t_goal", "reached", "collisions", "c_eff", "cbf_active_pct", "min_true_h"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["metric", "defaults", "tuned"])
    w.writerows([[k, before[k], after[k]] for k in keys])
    write_atomic(out / "before_after.csv", buf.getvalue().encode())
    md = ["| metric | defaults | tuned |", "|---|---|---|"]
    md += [f"| {k} | {before[k]:.3f} | {after[k]:.3f} |" for k in keys]
    write_atomic(out / "before_after.md", ("\n".join(md) + "\n").encode())
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(history[0]))
    w.writeheader()
    w.writerows(history)
    write_atomic(out / "loss.csv", buf.getvalue().encode())
    steps = np.arange(len(history))
    plots.save(_loss_figure(steps, [h["loss"] for h in history]), out / "loss.png")
    plots.save(_before_after_figure(before, after), out / "before_after.png")
    write_json(out / "tune.json", {
        "defaults": dataclasses.asdict(cfg.robot) | {"v_maxs": cfg.supervisor.v_maxs},
        "tuned": history[-1], "before": before, "after": after,
        "grad_step_seconds_median": float(np.median(step_s[1:] or step_s)),
        "train_seeds": tc.train_seeds, "test_seeds": tc.test_seeds})
    say(f"median gradient step {np.median(step_s[1:] or step_s):.2f} s for "
        f"{tc.train_seeds} rollouts of {g.static.n_steps} steps; outputs in {out}")
    print("\n".join(md))


def _loss_figure(steps, loss):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, loss, "o-")
    ax.set_xlabel("Adam step")
    ax.set_ylabel("surrogate loss")
    ax.grid(alpha=0.3)
    return fig


def _before_after_figure(before, after):
    import matplotlib.pyplot as plt

    keys = ["t_goal", "c_eff", "cbf_active_pct"]
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2))
    for ax, k in zip(axes, keys, strict=True):
        ax.bar(["defaults", "tuned"], [before[k], after[k]], color=["0.6", "tab:green"])
        ax.set_title(k)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    sys.exit(main())
