"""Metrics: w_min of eq. (22) and c_eff of eq. (21) on known answers."""

import jax.numpy as jnp
import numpy as np
import pytest

from calm_jax.core.constants import D_ROBOT
from calm_jax.model.clearance import effective_clearance, min_opening
from calm_jax.worlds.builders import GAP_WIDTHS


@pytest.mark.parametrize("w", GAP_WIDTHS)
def test_min_opening_at_the_gap_centre_is_the_gap_width(w):
    r = 1.0
    c1, c2 = jnp.asarray([0.0, w / 2 + r]), jnp.asarray([0.0, -w / 2 - r])
    got = min_opening(jnp.asarray([0.0, 0.1]), c1, r, c2, r)
    assert float(got) == pytest.approx(w)
    assert float(effective_clearance(got)) == pytest.approx(w - D_ROBOT)


def test_min_opening_off_centre_and_overlapping():
    r = 1.0
    c1, c2 = jnp.asarray([0.0, 2.0]), jnp.asarray([0.0, -2.0])
    # along x = 0.6 each chord has half-length sqrt(1 - 0.36) = 0.8
    got = min_opening(jnp.asarray([0.6, 0.0]), c1, r, c2, r)
    assert float(got) == pytest.approx(4.0 - 2 * 0.8)
    # line misses both circles: the opening is the centre distance
    assert float(min_opening(jnp.asarray([3.0, 0.0]), c1, r, c2, r)) == pytest.approx(4.0)
    # overlapping circles: zero opening
    assert float(min_opening(jnp.asarray([0.0, 0.0]), c1, 2.5, c2, 2.5)) == 0.0
    # symmetric in the order of the circles
    p = jnp.asarray([0.3, 0.7])
    assert np.isclose(float(min_opening(p, c1, r, c2, 0.5)), float(min_opening(p, c2, 0.5, c1, r)))
