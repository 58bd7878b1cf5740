"""A run's status bits (metrics ``status``) and their names, in one place."""

from __future__ import annotations

REACHED, DEADLOCK, COLLIDED = 1, 2, 4
INFEASIBLE, NONFINITE, UNCOVERED = 8, 16, 32
PERCENTILE = 64
"""Some step used Lipschitz constants below beta = 100."""

NAMES = {REACHED: "reached", DEADLOCK: "deadlocked", COLLIDED: "collided",
         INFEASIBLE: "infeasible_steps", NONFINITE: "nonfinite", UNCOVERED: "window_uncovered",
         PERCENTILE: "below_beta_100"}
"""Bit -> name as written in metrics.json and the CSVs."""


def status_names(bits: int) -> list[str]:
    """Names of the set bits, or ``["timeout"]`` when none is set (the horizon ran out)."""
    return [n for bit, n in NAMES.items() if bits & bit] or ["timeout"]
