"""calm_jax: a JAX-vectorised batch simulator for CALM-CBF safety filters.

Public API (see README):
    safety_filter, FilterResult          closed-form MR-CBF safety filter (DESIGN §4)
    World, make_world, gap_world, cluttered_world
    Config, validate, ConfigError         configuration schema and eager validation
    run_configs                            many configs -> batched rollouts -> per-job results
    RunParams, Static, rollout, batch_rollout   the jitted rollout itself
"""

from calm_jax.config import Config, ConfigError, validate
from calm_jax.filter import FilterResult, safety_filter
from calm_jax.rollout import RunParams, Static, batch_rollout, rollout
from calm_jax.sweep import run_configs
from calm_jax.world import World, cluttered_world, gap_world, make_world

__all__ = [
    "Config", "ConfigError", "FilterResult", "RunParams", "Static", "World", "batch_rollout",
    "cluttered_world", "gap_world", "make_world", "rollout", "run_configs", "safety_filter",
    "validate",
]
