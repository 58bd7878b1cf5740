"""Constants every module may import (this module imports nothing of calm_jax)."""

D_ROBOT = 1.414
"""Effective diagonal size of the 1 m x 1 m square robot (paper Sec. VI-B) [m]."""

ROBOT_NAMES = ("r0", "r1", "r2")
"""The robots of Sec. VII: R0 (MR-CBF, global error and constants), R1 (local error),
R2 (CALM-CBF: local error, percentile envelopes, supervisor). Index = ``RunParams.variant``."""
R0, R1, R2 = range(len(ROBOT_NAMES))
