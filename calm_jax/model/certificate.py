"""The per-run safety certificate: which preconditions of the MR-CBF guarantee held.

The guarantee (docs/model.md, "The guarantee"): a run never leaves the safe set if every one of
these holds. Each is one bit of a run's ``certificate`` bitmask, set when the precondition
FAILED; a run is ``certified`` when the mask is 0. Legitimate risk-taking settings (percentile
envelopes, untruncated noise, eps_scale < 1) are allowed and simply uncertified; settings that
can only be mistakes (gamma dt >= 1) are rejected by :func:`calm_jax.config.validate.validate`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

PRECONDITIONS: dict[str, str] = {
    "noise_truncated": "P1 by construction: estimation errors are truncated at "
                       "perception.noise_trunc <= perception.confidence times sigma(x), which "
                       "the k-sigma bound eps_hat = k sigma* covers (sigma* >= sigma on the ball)",
    "eps_scale": "robot.eps_scale >= 1 (the margins use at least the error bound)",
    "p1": "||x - x_hat|| <= eps at every step (measured against the true state)",
    "lipschitz_certified": "world.certified: the global constants and the tables' beta = 100 "
                           "entries are raised to the exact supremum of the slopes",
    "beta_100": "every step used Lipschitz constants at beta = 100 (R2's lower supervisor "
                "levels read percentile envelopes, which do not bound every slope)",
    "window_covered": "the active-cell window covered the error ball plus the two-step "
                      "reachable set at every step (Prop. 2)",
    "feasible": "the filter found an input satisfying every margin at every step",
    "discrete_time": "gamma dt < 1: with a convex barrier, h(x + dt u) >= (1 - gamma dt) h(x) "
                     ">= 0 (also enforced by the config)",
    "finite": "no non-finite state, input, margin or parameter",
}
"""Every precondition by name, with what it requires (the order is the bit order)."""

BIT = {name: 1 << i for i, name in enumerate(PRECONDITIONS)}


def failed_bits(**held) -> jax.Array:
    """The certificate bitmask from one boolean per precondition (keyword = its name, all of
    :data:`PRECONDITIONS`, any broadcastable shape); -> int32, 0 iff all held."""
    if set(held) != set(PRECONDITIONS):
        raise ValueError(f"failed_bits needs exactly {sorted(PRECONDITIONS)}, got {sorted(held)}")
    bits = jnp.zeros((), jnp.int32)
    for name, ok in held.items():
        bits = bits | jnp.where(ok, 0, BIT[name]).astype(jnp.int32)
    return bits


def failed_names(bits: int) -> list[str]:
    """The names of the preconditions that failed in a certificate bitmask (host-side)."""
    return [name for name, bit in BIT.items() if int(bits) & bit]
