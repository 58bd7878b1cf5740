"""calm_jax.core.math: fused_min equals jnp.min and first_argmin jnp.argmin (NaN, infinities and
signed zeros included), and ordered_bits orders as the floats do. The examples draw values into a
few fixed shapes, each function jitted once per shape, axis and dtype: about 5 s in all."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from calm_jax.core.math import first_argmin, fused_min, ordered_bits

# (no subnormals: XLA's CPU float min/max flushes them to zero, the integer reduction keeps them;
# the extremes are float32's own, exact in both dtypes, as hypothesis requires of its elements)
_TINY, _MAX = float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max)
SPECIAL = st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -0.0, _TINY, -_TINY, _MAX, -_MAX])


MIN_SHAPES = ((1,), (5,), (3, 4), (2, 3, 5))
"""Shapes the reductions are checked at: one to three axes, a singleton, odd sizes."""


@functools.cache
def _reduction(name: str, axis):
    """jit of fused_min / jnp.min / first_argmin / jnp.argmin over ``axis`` (static)."""
    fn = {"fused_min": fused_min, "jnp.min": jnp.min}.get(name)
    if fn is not None:
        return jax.jit(lambda x: fn(x, axis=axis))
    return jax.jit({"first_argmin": first_argmin, "jnp.argmin": jnp.argmin}[name])


@settings(max_examples=200, deadline=None)
@given(dtype=st.sampled_from([np.float32, np.float64]), shape=st.sampled_from(MIN_SHAPES),
       data=st.data())
def test_fused_min_equals_jnp_min(dtype, shape, data):
    floats = st.floats(width=32, allow_subnormal=False)
    x = data.draw(hnp.arrays(dtype, shape, elements=st.one_of(floats, SPECIAL)))
    axis = data.draw(st.one_of(st.none(), st.integers(0, x.ndim - 1)))
    got = np.asarray(_reduction("fused_min", axis)(jnp.asarray(x)))
    want = np.asarray(_reduction("jnp.min", axis)(jnp.asarray(x)))
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got, want)  # (NaN == NaN here; -0.0 == 0.0)


@settings(max_examples=200, deadline=None)
@given(dtype=st.sampled_from([np.float32, np.float64]), data=st.data())
def test_first_argmin_equals_jnp_argmin(dtype, data):
    """Ties (a few repeated values), NaN and signed zeros: the first minimum, as argmin's."""
    values = st.one_of(st.sampled_from([1.0, -2.5, 3.0]), SPECIAL,
                       st.floats(width=32, allow_subnormal=False))
    x = data.draw(hnp.arrays(dtype, st.sampled_from([1, 2, 5, 12]), elements=values))
    got = _reduction("first_argmin", None)(jnp.asarray(x))
    want = _reduction("jnp.argmin", None)(jnp.asarray(x))
    assert int(got) == int(want) and got.dtype == want.dtype, x


def test_first_argmin_under_jit_and_vmap():
    """As clearance.closest_pair runs it: batched rows in a jitted program."""
    x = jnp.asarray([[3.0, 1.0, 1.0, 2.0], [np.nan, 0.0, np.nan, -1.0], [-0.0, 0.0, 5.0, np.inf],
                     [np.inf, np.inf, np.inf, np.inf]])
    got = jax.jit(jax.vmap(first_argmin))(x)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(jnp.argmin(x, axis=1)))


@settings(max_examples=100, deadline=None)
@given(x=hnp.arrays(np.float32, 16, elements=st.floats(width=32, allow_nan=False)))
def test_ordered_bits_order_as_floats(x):
    bits = np.asarray(jax.jit(ordered_bits)(jnp.asarray(x)))
    i, j = np.meshgrid(np.arange(16), np.arange(16))
    strictly = x[i] < x[j]
    assert np.all(bits[i][strictly] < bits[j][strictly])


def test_fused_min_has_jnp_min_gradient():
    """The sigma* ring is differentiated through (tests/test_diff.py): the derivative is
    jnp.min's, ties included."""
    x = jnp.asarray([[3.0, 1.0, 2.0, 1.0], [0.5, 4.0, -1.0, 7.0]])
    for axis in (None, 0, 1):
        def f(x, red, axis=axis):
            return jnp.sum(jnp.sin(red(x * x, axis=axis)))
        np.testing.assert_array_equal(np.asarray(jax.grad(f)(x, fused_min)),
                                      np.asarray(jax.grad(f)(x, jnp.min)))
