"""Interval estimates for per-run metrics (host-side, plain Python)."""

from __future__ import annotations

import math


def wilson_interval(k: int, n: int, z: float = 1.96) -> list[float] | None:
    """Wilson score interval of a binomial proportion k / n (95% for z = 1.96); None if n = 0.
    Unlike the normal approximation it stays informative at 0 / n and n / n."""
    if n == 0:
        return None
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return [max(0.0, mid - half), min(1.0, mid + half)]
