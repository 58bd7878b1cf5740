"""A config to the library's two entry points: the safety layer (:func:`make_layer`) and the
environment (:func:`make_env`), with the world and its Lipschitz tables built the way
``calm-jax`` builds them (validated, through :class:`~calm_jax.run.engine.Engine`)."""

from __future__ import annotations

from typing import Any

import jax

from calm_jax.config import schema
from calm_jax.core import tree
from calm_jax.run.engine import Engine, validated_jobs
from calm_jax.sim.env import CalmEnv
from calm_jax.sim.layer import LayerParams, SafetyLayer
from calm_jax.sim.params import Static


def layer_params(cfg: Any = None, *, engine: Engine | None = None,
                 **overrides) -> tuple[Static, LayerParams]:
    """The static signature and the layer's parameters of a config (a
    :class:`~calm_jax.config.schema.Config`, a Hydra DictConfig or None for the defaults),
    with dotted overrides (``**{"robot.name": "r2"}``); validated first (ConfigError names the
    field and value). The run parameters are those of seed ``cfg.seed``."""
    cfg = schema.replace(schema.to_config(cfg) if cfg is not None else schema.Config(),
                         **overrides)
    group = (engine or Engine()).build_group(validated_jobs([cfg]))
    params = LayerParams(world=tree.take(group.worlds, 0), tables=group.tables,
                         run=group.params[0])
    return group.static, jax.tree.map(jax.numpy.asarray, params)


def make_layer(cfg: Any = None, *, engine: Engine | None = None,
               **overrides) -> tuple[SafetyLayer, LayerParams]:
    """The CALM-CBF safety layer of a config and its parameters: ``u, sup_state, info =
    layer(sup_state, x_hat, u_nom, params)`` (see :mod:`calm_jax.sim.layer`)."""
    static, params = layer_params(cfg, engine=engine, **overrides)
    return SafetyLayer(static), params


def make_env(cfg: Any = None, *, engine: Engine | None = None, **overrides
             ) -> tuple[CalmEnv, LayerParams]:
    """The gymnax-style environment of a config and its parameters (see
    :mod:`calm_jax.sim.env`); the horizon is ``sim.horizon``."""
    static, params = layer_params(cfg, engine=engine, **overrides)
    return CalmEnv(static), params
