"""Configuration schema (Hydra structured configs), validation and conversion to parameters.

The dataclasses below are registered in Hydra's ConfigStore (see :func:`register_configs`), so a
typo or a wrong type fails at composition. :func:`validate` checks ranges and geometry eagerly,
before anything is compiled, and raises :class:`ConfigError` naming every bad field and value.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calm_jax.supervisor import T_MAX


class ConfigError(ValueError):
    """A configuration problem; ``problems`` lists one "field = value: reason" per issue."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("invalid configuration: " + "; ".join(self.problems))


@dataclass
class WorldConf:
    """Which world and how its Lipschitz tables are built."""

    name: str = "gap"
    obstacle_radius: float = 1.0  # gap world: radius of the circles forming each opening [m]
    spacing: float = 4.0  # gap world: distance between successive openings [m]
    cell: float = 0.5  # Lipschitz grid cell size [m]
    n_pairs: int = 64  # sampled pairs per cell (eq. 10)
    certified: bool = True  # raise beta = 100 to the exact per-cell supremum (DESIGN §6)
    table_seed: int = 0  # key of the table sampling (deterministic per world)
    start: list[float] | None = None  # override the world's start [x, y] (route starts here)
    goal: list[float] | None = None  # override the world's goal [x, y] (route ends here)


@dataclass
class RobotConf:
    """Robot variant and the continuous parameters of its filter."""

    name: str = "r0"  # r0 (MR-CBF), r1 (local error), r2 (CALM-CBF)
    gamma: float = 1.0  # alpha(h) = gamma h
    gain: float = 2.0  # nominal controller gain
    eps_scale: float = 1.0  # multiplies the error radius (>= 1 keeps P1)


@dataclass
class PerceptionConf:
    sigma_min: float = 0.02
    sigma_max: float = 0.1
    s_max: float = 6.0  # beacon range [m]
    confidence: float = 3.0  # eps = confidence * sigma (eq. 19)
    noise_trunc: float = math.inf  # clip estimation errors at noise_trunc * sigma(x)


@dataclass
class SupervisorConf:
    """Definition 3; levels (beta_i, v_max_i) from the most permissive to the most conservative."""

    betas: list[float] = field(default_factory=lambda: [40.0, 60.0, 80.0, 100.0])
    v_maxs: list[float] = field(default_factory=lambda: [0.6, 0.7, 0.85, 1.0])
    T: int = 5  # progress window [steps] (0.1 s)
    T_hold: int = 5  # hold time [steps] (0.1 s)
    eta_rel: float = 0.02  # relax if progress over T < eta_rel [m] ...
    eta_up: float = 0.05  # ... up if progress over T > eta_up [m]
    h_rel: float = 0.02  # relax if robust clearance < h_rel [m] ...
    h_up: float = 0.06  # ... up if robust clearance > h_up [m]


@dataclass
class SimConf:
    horizon: float = 60.0  # [s]
    dt: float = 0.02  # [s] (50 Hz)
    top_k: int = 4  # obstacles entering the filter's candidate enumeration
    deadlock_time: float = 5.0  # no route progress of deadlock_progress for this long [s]
    deadlock_progress: float = 0.25  # [m]
    goal_tolerance: float = 0.25  # [m]
    record: bool = False  # keep per-step records (figures)


@dataclass
class StudyConf:
    """A seed study (``python -m calm_jax.study``): robots x random cluttered worlds x noise seeds,
    run in chunks of worlds; the base config supplies perception, supervisor, sim and the
    world's cell / n_pairs / certified."""

    n: int = 1000  # total runs, enumerated world-major, then noise seed, then robot
    robots: list[str] = field(default_factory=lambda: ["r0", "r1", "r2"])
    seeds_per_world: int = 4  # noise seeds per (world, robot); shared by the robots
    world_seed: int = 0  # worlds world_seed, world_seed + 1, ... (random_cluttered_world)
    seed: int = 0  # noise seed of world i, seed index s: seed + i * seeds_per_world + s
    min_opening: float = 1.75  # random worlds: narrowest opening on the route >= this [m]
    n_obstacles: int = 36  # random worlds: circles per world
    chunk_worlds: int = 16  # worlds (and their Lipschitz tables) in memory at once
    table_batch: int = 2  # worlds whose tables are built in one vmap (memory of the build)
    n_global_pairs: int = 2000  # pairs of the global constants (certified: only rounding)
    out: str | None = None  # output folder (default: the Hydra run folder)
    figure: bool = True  # write study.png


@dataclass
class Config:
    world: WorldConf = field(default_factory=WorldConf)
    robot: RobotConf = field(default_factory=RobotConf)
    perception: PerceptionConf = field(default_factory=PerceptionConf)
    supervisor: SupervisorConf = field(default_factory=SupervisorConf)
    sim: SimConf = field(default_factory=SimConf)
    seed: int = 0
    seeds: int = 1  # a vectorised seed axis inside one job: seeds seed .. seed + seeds - 1
    experiment: Any = None  # set by experiment/ deltas (their name)
    study: StudyConf | None = None  # set by +study=seeds (calm_jax.study)


ROBOT_NAMES = ("r0", "r1", "r2")


def register_configs() -> None:
    """Register the schema in Hydra's ConfigStore (called before composition)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="calm_schema", node=Config)


def to_config(cfg: Any) -> Config:
    """A composed DictConfig (or a Config) -> a plain :class:`Config` object."""
    if isinstance(cfg, Config):
        return cfg
    from omegaconf import OmegaConf

    c = OmegaConf.merge(OmegaConf.structured(Config), cfg)
    return OmegaConf.to_object(c)


def _check(problems, cond, name, value, why):
    if not cond:
        problems.append(f"{name} = {value!r}: {why}")


def validate(cfg: Config) -> Config:
    """Check every field's range and the world geometry; raise ConfigError listing all problems.

    Runs on the host before any compilation.
    """
    from calm_jax.world import WORLD_BUILDERS, build_world, geometry_problems

    p: list[str] = []
    w, r, pe, s, sim = cfg.world, cfg.robot, cfg.perception, cfg.supervisor, cfg.sim
    _check(p, w.name in WORLD_BUILDERS, "world.name", w.name, f"one of {sorted(WORLD_BUILDERS)}")
    _check(p, w.obstacle_radius > 0, "world.obstacle_radius", w.obstacle_radius, "must be > 0")
    _check(p, w.spacing > 0, "world.spacing", w.spacing, "must be > 0")
    _check(p, w.cell > 0, "world.cell", w.cell, "must be > 0")
    _check(p, w.n_pairs >= 2, "world.n_pairs", w.n_pairs, "must be >= 2")
    _check(p, r.name in ROBOT_NAMES, "robot.name", r.name, f"one of {list(ROBOT_NAMES)}")
    for name in ("gamma", "gain", "eps_scale"):
        v = getattr(r, name)
        _check(p, np.isfinite(v) and v > 0, f"robot.{name}", v, "must be finite and > 0")
    _check(p, 0 < pe.sigma_min, "perception.sigma_min", pe.sigma_min, "must be > 0")
    _check(p, pe.sigma_min <= pe.sigma_max, "perception.sigma_min", pe.sigma_min,
           f"must be <= perception.sigma_max = {pe.sigma_max!r}")
    _check(p, np.isfinite(pe.sigma_max), "perception.sigma_max", pe.sigma_max, "must be finite")
    _check(p, pe.s_max > 0, "perception.s_max", pe.s_max, "must be > 0")
    _check(p, pe.confidence > 0, "perception.confidence", pe.confidence, "must be > 0")
    _check(p, pe.noise_trunc > 0, "perception.noise_trunc", pe.noise_trunc, "must be > 0")
    betas, vs = list(s.betas), list(s.v_maxs)
    _check(p, len(betas) >= 1 and len(betas) == len(vs), "supervisor.betas", betas,
           f"needs >= 1 level and as many entries as supervisor.v_maxs ({len(vs)})")
    _check(p, all(0 < b <= 100 for b in betas), "supervisor.betas", betas, "each in (0, 100]")
    _check(p, all(a <= b for a, b in itertools.pairwise(betas)), "supervisor.betas", betas,
           "must be non-decreasing")
    _check(p, all(v > 0 and np.isfinite(v) for v in vs), "supervisor.v_maxs", vs,
           "each finite and > 0")
    _check(p, all(a <= b for a, b in itertools.pairwise(vs)), "supervisor.v_maxs", vs,
           "must be non-decreasing")
    _check(p, 1 <= s.T <= T_MAX, "supervisor.T", s.T, f"must be in [1, {T_MAX}] steps")
    _check(p, 1 <= s.T_hold, "supervisor.T_hold", s.T_hold, "must be >= 1 step")
    _check(p, s.eta_rel < s.eta_up, "supervisor.eta_rel", s.eta_rel,
           f"must be < supervisor.eta_up = {s.eta_up!r}")
    _check(p, s.h_rel < s.h_up, "supervisor.h_rel", s.h_rel,
           f"must be < supervisor.h_up = {s.h_up!r}")
    _check(p, sim.dt > 0, "sim.dt", sim.dt, "must be > 0")
    _check(p, sim.horizon >= sim.dt, "sim.horizon", sim.horizon, "must be >= sim.dt")
    _check(p, sim.top_k >= 1, "sim.top_k", sim.top_k, "must be >= 1")
    _check(p, sim.deadlock_time > 0, "sim.deadlock_time", sim.deadlock_time, "must be > 0")
    _check(p, sim.goal_tolerance > 0, "sim.goal_tolerance", sim.goal_tolerance, "must be > 0")
    _check(p, cfg.seeds >= 1, "seeds", cfg.seeds, "must be >= 1")
    _check(p, 0 <= cfg.seed < 2**31 - cfg.seeds, "seed", cfg.seed, "must be in [0, 2^31)")
    if not p:
        p += geometry_problems(build_world(w))
    if p:
        raise ConfigError(p)
    return cfg


def replace(cfg: Config, **changes) -> Config:
    """A copy of cfg with dotted-path changes, e.g. replace(cfg, **{"robot.name": "r2"})."""
    for path, value in changes.items():
        head, _, rest = path.partition(".")
        if rest:
            cfg = dataclasses.replace(cfg, **{head: replace(getattr(cfg, head), **{rest: value})})
        else:
            cfg = dataclasses.replace(cfg, **{head: value})
    return cfg
