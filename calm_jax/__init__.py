"""calm_jax: a JAX-vectorised batch simulator for CALM-CBF safety filters.

Public API (see README; imported lazily, so ``import calm_jax`` does not start JAX):
    safety_filter, FilterResult          the exact measurement-robust CBF-QP in closed form
    make_layer, SafetyLayer, LayerParams, LayerInfo   CALM-CBF under your own nominal input
    make_env, CalmEnv, Observation, run_key     a gymnax-style environment with the layer built in
    World, make_world, gap_world, cluttered_world, min_opening
    Config, validate, ConfigError         configuration schema and eager validation
    run_configs                            many configs -> batched rollouts -> per-job results
    RunParams, Static, rollout, batch_rollout   the jitted rollout itself
    Dynamics, SingleIntegrator, Unicycle, DoubleIntegrator   the robot's dynamics
"""

import importlib

_EXPORTS = {
    "Config": "calm_jax.config.schema", "ConfigError": "calm_jax.config.schema",
    "validate": "calm_jax.config.validate",
    "FilterResult": "calm_jax.model.filter.qp", "safety_filter": "calm_jax.model.filter.qp",
    "RunParams": "calm_jax.sim.params", "Static": "calm_jax.sim.params",
    "batch_rollout": "calm_jax.sim.rollout", "rollout": "calm_jax.sim.rollout",
    "run_configs": "calm_jax.run.engine",
    "World": "calm_jax.worlds.world", "cluttered_world": "calm_jax.worlds.builders",
    "gap_world": "calm_jax.worlds.builders", "make_world": "calm_jax.worlds.builders",
    "make_layer": "calm_jax.run.make", "make_env": "calm_jax.run.make",
    "SafetyLayer": "calm_jax.sim.layer", "LayerParams": "calm_jax.sim.layer",
    "LayerInfo": "calm_jax.sim.layer",
    "CalmEnv": "calm_jax.sim.env", "Observation": "calm_jax.sim.env", "run_key": "calm_jax.sim.env",
    "min_opening": "calm_jax.model.clearance",
    "Dynamics": "calm_jax.dynamics", "SingleIntegrator": "calm_jax.dynamics",
    "Unicycle": "calm_jax.dynamics", "DoubleIntegrator": "calm_jax.dynamics",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'calm_jax' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
