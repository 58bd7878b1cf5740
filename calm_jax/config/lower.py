"""A validated config lowered to the sim layer: its :class:`~calm_jax.sim.params.Static`
signature, its :class:`~calm_jax.sim.params.RunParams` and its group key.

The group key of a config (:func:`group_key`) is its :class:`Static` with the window left
open plus the shapes of its parameters and tables: configs with equal keys share one
compiled rollout, whose window is the largest any of them needs (:func:`window_for`).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from calm_jax.config import schema
from calm_jax.core.constants import ROBOT_NAMES
from calm_jax.dynamics import make_dynamics
from calm_jax.model.lipschitz import window_size
from calm_jax.model.perception import Perception
from calm_jax.model.supervisor import READINGS, SOURCES, SupervisorParams
from calm_jax.sim.params import RunParams, Static


def horizon_steps(cfg: schema.Config) -> int:
    """The config's horizon in steps, round(horizon / dt)."""
    return int(round(cfg.sim.horizon / cfg.sim.dt))


def static_for(cfg: schema.Config, window: int = 0, *, scan: bool = False) -> Static:
    """The compile-time signature of a validated config's runs for an envelope window size
    (0: not chosen yet, as in :func:`group_key`): the early-exit loop, whatever the horizon,
    or the scan of the horizon's steps where per-step records need it, or ``scan`` asks for
    it (reverse-mode differentiation)."""
    sim = cfg.sim
    record = bool(sim.record or sim.animate)
    return Static(
        n_steps=horizon_steps(cfg) if record or scan else None, dt=float(sim.dt),
        working_set=int(sim.working_set),
        window=window, deadlock_steps=int(round(sim.deadlock_time / sim.dt)),
        deadlock_progress=float(sim.deadlock_progress),
        goal_tolerance=float(sim.goal_tolerance), record=record,
        dynamics=make_dynamics(cfg.dynamics))


def group_key(cfg: schema.Config) -> tuple:
    """Configs with equal keys run in one compiled call: the static signature (window open)
    and the shapes it does not hold (table cell and pairs, supervisor levels)."""
    return (static_for(cfg), float(cfg.world.cell), int(cfg.world.n_pairs),
            len(cfg.supervisor.betas))


def half_width(cfg: schema.Config) -> float:
    """Largest half-width of the active-cell box (eq. 12): eps_max * eps_scale plus the
    position's two-step reach (:meth:`Dynamics.reach`; 2 dt v_max for the single integrator)
    at the fastest level, from a speed up to the last speed bin's."""
    pe, dyn = cfg.perception, make_dynamics(cfg.dynamics)
    v = max(schema.level_speeds(cfg.supervisor))
    speed = dyn.speed_bins[-1] if math.isfinite(dyn.speed_bins[-1]) else v
    return (pe.confidence * pe.sigma_max * cfg.robot.eps_scale
            + dyn.reach(v, speed, cfg.sim.dt))


def window_for(cfgs: list[schema.Config], cell: float) -> int:
    """The static window (cells per axis) covering the active box of every config."""
    return window_size(cell, max(half_width(c) for c in cfgs))


def run_params(cfg: schema.Config, seed: int, world_index: int) -> RunParams:
    """The array parameters of one run of a validated config (host-side numpy leaves)."""
    fdt = jnp.zeros(()).dtype  # float32, or float64 under jax_enable_x64

    def f32(v):
        return np.asarray(v, dtype=fdt)

    def i32(v):
        return np.asarray(v, dtype=np.int32)

    pe, s, r = cfg.perception, cfg.supervisor, cfg.robot
    return RunParams(
        variant=i32(ROBOT_NAMES.index(r.name)), seed=i32(seed), world_index=i32(world_index),
        n_steps=i32(horizon_steps(cfg)),
        gamma=f32(r.gamma), eps_scale=f32(r.eps_scale), gain=f32(r.gain),
        perception=Perception(f32(pe.sigma_min), f32(pe.sigma_max), f32(pe.s_max),
                              f32(pe.confidence), f32(pe.noise_trunc)),
        supervisor=SupervisorParams(
            betas=f32(s.betas), v_maxs=f32(schema.level_speeds(s)), window=i32(s.T),
            hold=i32(s.T_hold),
            eta_rel=f32(s.eta_rel), eta_up=f32(s.eta_up), h_rel=f32(s.h_rel), h_up=f32(s.h_up),
            source=i32(SOURCES.index(s.progress_source)), reading=i32(READINGS.index(s.progress)),
            smoothing=f32(s.progress_smoothing)),
        tables_certified=np.asarray(bool(cfg.world.certified)))
