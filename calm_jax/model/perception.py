"""Beacon perception module (paper Sec. VI-A, eq. 17-20).

Noise field sigma(x) from clipped beacon magnitudes, its worst case sigma* over the confidence
ball by an interior+boundary ring discretisation (eq. 18) made sound by a Lipschitz inflation,
the perception-driven error bound eps_hat = 3 sigma* (eq. 19) and noisy estimates (eq. 20).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax.core.math import fused_min, safe_norm, safe_sqrt
from calm_jax.core.tree import pytree_dataclass

S_THRES = 2.0
"""Aggregate beacon magnitude above which sigma is at its lower plateau (paper: 2)."""


@pytree_dataclass
class Perception:
    """Noise-field parameters (array leaves, swept as data).

    sigma_min, sigma_max: the two plateaus; s_max: beacon range [m]; confidence: the k of the
    k-sigma error bound (3, eq. 19); noise_trunc: estimation errors are clipped to
    noise_trunc * sigma(x) in norm (inf = untruncated Gaussian, eq. 20).
    """

    sigma_min: jax.Array
    sigma_max: jax.Array
    s_max: jax.Array
    confidence: jax.Array
    noise_trunc: jax.Array

    @property
    def eps_max(self) -> jax.Array:
        """Global error bound eps_max = 3 sigma_max (P2)."""
        return self.confidence * self.sigma_max


N_RINGS = 3
"""Interior rings of eq. (18) (radii j / N_RINGS, j = 1..N_RINGS) plus the centre."""
N_ANGLES = 16
"""Angles per ring in eq. (18)."""


def beacon_magnitude(x, beacons, beacon_mask, s_max):
    """Aggregate magnitude S(x) = sum_r clip(1 - ||x - c_r|| / s_max, 0, 1); x (2,) -> ()."""
    d = safe_norm(x[None] - beacons)
    return jnp.sum(jnp.where(beacon_mask, jnp.clip(1.0 - d / s_max, 0.0, 1.0), 0.0))


def _sigma_of_magnitude(s, perc: Perception):
    frac = jnp.minimum(s, S_THRES) / S_THRES
    return perc.sigma_max + (perc.sigma_min - perc.sigma_max) * frac


def noise_sigma(x, world, perc: Perception):
    """Two-plateau noise level sigma(x) of Sec. VI-A; x (2,) -> ()."""
    return _sigma_of_magnitude(beacon_magnitude(x, world.beacons, world.beacon_mask, perc.s_max),
                               perc)


def ring_offsets(n_rings: int = N_RINGS, n_angles: int = N_ANGLES) -> np.ndarray:
    """Unit-disc sample pattern of eq. (18): centre plus n_rings rings, shape (1 + R*N, 2)
    (host constants)."""
    r = np.arange(1, n_rings + 1) / n_rings
    th = 2 * np.pi * np.arange(n_angles) / n_angles
    ring = r[:, None, None] * np.stack([np.cos(th), np.sin(th)], -1)[None]
    return np.concatenate([np.zeros((1, 2)), ring.reshape(-1, 2)])


def ring_covering_radius(n_rings: int = N_RINGS, n_angles: int = N_ANGLES) -> float:
    """Bound on the distance from any point of the unit disc to the nearest ring sample.

    A point moves radially to the nearest ring (<= 1 / (2 n_rings)), then along that ring to
    the nearest sample (arc <= pi / n_angles on the unit ring).
    """
    return 1.0 / (2 * n_rings) + jnp.pi / n_angles


def sigma_star(x_hat, world, perc: Perception, radius=None):
    """Sound worst-case noise over the ball B(x_hat, radius) (eq. 17-18), x_hat (2,) -> ().

    The ring maximum (eq. 18) is inflated by Lip(sigma) * covering radius, with the Lipschitz
    constant of sigma counted from the beacons whose range meets the ball, and capped at
    sigma_max (P2). Hence sigma* >= sigma(z) for every z in the ball.
    """
    radius = perc.eps_max if radius is None else radius
    off = ring_offsets()  # (N, 2)
    rel = x_hat[None] - world.beacons  # (B, 2)
    # S at every sample, accumulated beacon by beacon (B is static): elementwise over the
    # samples, with ||x_hat + radius o - c_r||^2 expanded (no dot, no reduction over beacons)
    mags = jnp.zeros(off.shape[:1], x_hat.dtype)
    for r in range(rel.shape[0]):
        d2 = (rel[r, 0] ** 2 + rel[r, 1] ** 2 + radius**2 * np.sum(off**2, -1)
              + 2 * radius * (off[:, 0] * rel[r, 0] + off[:, 1] * rel[r, 1]))
        mag = jnp.clip(1.0 - safe_sqrt(d2) / perc.s_max, 0.0, 1.0)
        mags = mags + jnp.where(world.beacon_mask[r], mag, 0.0)
    s_min = fused_min(mags)
    ring_max = _sigma_of_magnitude(s_min, perc)  # sigma decreases with S: max sigma = min S
    d = safe_norm(rel)
    n_near = jnp.sum(world.beacon_mask & (d < perc.s_max + radius))
    lip = (perc.sigma_max - perc.sigma_min) / S_THRES * n_near / perc.s_max
    return jnp.minimum(ring_max + lip * radius * ring_covering_radius(), perc.sigma_max)


def eps_hat(x_hat, world, perc: Perception):
    """Perception-driven error bound eps_hat = 3 sigma*(x_hat, eps_max) (eq. 19); -> ()."""
    return perc.confidence * sigma_star(x_hat, world, perc)


def estimate(key, x, world, perc: Perception):
    """Noisy estimate x_hat = x + e, e ~ N(0, sigma(x)^2 I) (eq. 20), truncated in norm.

    Returns (x_hat (2,), sigma(x) ()).
    """
    sig = noise_sigma(x, world, perc)
    e = sig * jax.random.normal(key, (2,), dtype=x.dtype)
    truncated = jnp.isfinite(perc.noise_trunc)  # double where: no inf/NaN in the gradient
    cap = jnp.where(truncated, perc.noise_trunc, 1.0) * sig
    e = e * jnp.where(truncated, jnp.minimum(1.0, cap / jnp.maximum(safe_norm(e), 1e-30)), 1.0)
    return x + e, sig
