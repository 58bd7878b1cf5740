"""Differentiable margin experiments: gradients through the rollout w.r.t. the continuous
parameters, in a constrained parametrisation, for tuning with optax.

Parameters theta (unconstrained reals) map to the filter's parameters so that the guarantee's
preconditions hold by construction:
    gamma     = GAMMA_DT_MAX / dt * sigmoid(theta.gamma)      in (0, 1 / dt)   (gamma dt < 1)
    eps_scale = 1 + softplus(theta.eps_scale)                 >= 1   (P1 is kept)
    v_maxs    = cumsum(softplus(theta.v_steps))               > 0, non-decreasing (Def. 3)
    gain      = softplus(theta.gain)                          > 0

What carries gradient: the closed-form filter (through its winning candidate: clip, vertex or
projection), the margin, perception (sigma* through the ring max), the nominal controller and
the integration. What does not: supervisor switching (integer level, so each level's v_max gets
the gradient of the steps spent at that level), deadlock / goal detection (they freeze the
state), the filter's choice among candidates (piecewise), and the exact metrics. The loss uses
smooth surrogates kept by the rollout: ``soft_time`` = integral of the remaining route fraction
(1 - s(x)/L) dt — lower is faster, and it keeps a gradient for runs that stall — and
``soft_violation`` = integral of relu(-softmin_k h_k(x))^2 dt of the TRUE state.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from calm_jax.sim.params import RunParams, Static
from calm_jax.sim.rollout import rollout

GAMMA_DT_MAX = 0.999
"""Upper bound of gamma dt in the parametrisation (the discrete-time condition gamma dt < 1
of the guarantee, with room for float32 rounding of the sigmoid at 1)."""


def _softplus_inv(y):
    return y + jnp.log(-jnp.expm1(-y))


def init_theta(p: RunParams, dt: float) -> dict:
    """theta reproducing the (unbatched) parameters p at time step dt; v_maxs must be
    non-decreasing and gamma dt < GAMMA_DT_MAX."""
    v = p.supervisor.v_maxs
    steps = jnp.concatenate([v[:1], jnp.diff(v)])
    q = p.gamma * dt / GAMMA_DT_MAX
    return {"gamma": jnp.log(q) - jnp.log1p(-q), "eps_scale": _softplus_inv(
        jnp.maximum(p.eps_scale - 1.0, 1e-6)), "v_steps": _softplus_inv(
        jnp.maximum(steps, 1e-6)), "gain": _softplus_inv(p.gain)}


def apply_theta(p: RunParams, theta: dict, dt: float) -> RunParams:
    """Parameters p with gamma, eps_scale, v_maxs and gain taken from theta (see module doc)
    for time step dt."""
    sp = jax.nn.softplus
    sup = dataclasses.replace(p.supervisor, v_maxs=jnp.cumsum(sp(theta["v_steps"])))
    gamma = GAMMA_DT_MAX / dt * jax.nn.sigmoid(theta["gamma"])
    return dataclasses.replace(p, gamma=gamma, eps_scale=1.0 + sp(
        theta["eps_scale"]), gain=sp(theta["gain"]), supervisor=sup)


def batch_metrics(theta, worlds, tables, params: RunParams, st: Static) -> dict:
    """Per-run metrics (batched params) under theta; differentiable w.r.t. theta."""
    if st.n_steps is None:
        raise ValueError("the differentiable rollout needs the fixed-length scan (reverse mode "
                         "cannot run the early-exit loop): a Static with n_steps set, e.g. "
                         "seed_group(cfg, n, scan=True)")
    batch = jax.vmap(lambda p: apply_theta(p, theta, st.dt))(params)
    return rollout(worlds, tables, batch, st)[0]


def surrogate_loss(theta, worlds, tables, params: RunParams, st: Static,
                   violation_weight=100.0):
    """mean soft_time + violation_weight * mean soft_violation over the batch; -> ()."""
    m = batch_metrics(theta, worlds, tables, params, st)
    return jnp.mean(m["soft_time"]) + violation_weight * jnp.mean(m["soft_violation"])


@functools.cache
def value_and_grad(st: Static):
    """jit(value_and_grad(surrogate_loss)) for one static signature (cached)."""
    return jax.jit(jax.value_and_grad(
        lambda th, w, t, p, vw: surrogate_loss(th, w, t, p, st, vw)))
