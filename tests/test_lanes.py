"""lanes.while_live: per instance it is a while loop; batched, it compacts the live lanes. Costs
about 3 s."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calm_jax.core import lanes


def _collatz(args, s):
    """Body with a data-dependent trip count per lane; ``args`` scales the step counter."""
    x, steps = s
    return jnp.where(x % 2 == 0, x // 2, 3 * x + 1), steps + args


def _live(s):
    return (s[0] != 1) & (s[1] < 500)


def _reference(x0, inc):
    x, steps = int(x0), 0
    while x != 1 and steps < 500:
        x, steps = (x // 2 if x % 2 == 0 else 3 * x + 1), steps + inc
    return x, steps


@pytest.mark.parametrize("n", [1, 7, lanes.CHUNK, 3 * lanes.CHUNK + 5])
def test_batched_loop_equals_each_instance_alone(n):
    """Lanes with different trip counts (0 included: x0 = 1), across chunk boundaries."""
    x0 = np.random.default_rng(n).integers(1, 60, n)
    x0[0] = 1
    inc = np.arange(n) % 3 + 1
    fn = jax.jit(jax.vmap(lambda a, x: lanes.while_live(_live, _collatz, a, (x, 0 * x))))
    x, steps = fn(jnp.asarray(inc), jnp.asarray(x0))
    ref = np.array([_reference(a, b) for a, b in zip(x0, inc, strict=True)])
    np.testing.assert_array_equal(np.asarray(x), ref[:, 0])
    np.testing.assert_array_equal(np.asarray(steps), ref[:, 1])


def test_unbatched_args_nested_vmap_and_device_groups(monkeypatch):
    """An unbatched argument is broadcast; an outer vmap batches the rule; with several devices
    the lanes are compacted per device block."""
    x0 = jnp.asarray(np.random.default_rng(0).integers(1, 60, (3, 8)))
    ref = np.array([[_reference(int(x), 2)[1] for x in row] for row in np.asarray(x0)])

    def steps(x):
        return lanes.while_live(_live, _collatz, 2, (x, 0 * x))[1]

    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(jax.vmap(steps)))(x0)), ref)
    monkeypatch.setattr(jax, "device_count", lambda: 4)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(steps))(x0.reshape(-1))),
                                  ref.reshape(-1))
    assert int(steps(jnp.asarray(27))) == _reference(27, 2)[1]  # unbatched: the plain loop


def test_masked_path_equals_the_compacted_one():
    """The accelerator's path (one masked loop over every lane) gives every lane the iterations
    of the CPU's compacted path, across chunk boundaries; a bad path name is refused."""
    n = 3 * lanes.CHUNK + 5
    x0 = np.random.default_rng(1).integers(1, 60, n)
    inc = np.arange(n) % 3 + 1
    out = {}
    for path in lanes.PATHS:
        with lanes.use_path(path):  # (a fresh function per path: jit caches by function)
            assert lanes.batched_path() == path
            out[path] = jax.jit(jax.vmap(
                lambda a, x: lanes.while_live(_live, _collatz, a, (x, 0 * x))))(inc, x0)
    assert lanes.batched_path() == "compacted"  # (this suite's backend is the CPU)
    for x, y in zip(*out.values(), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="path must be one of"), lanes.use_path("gpu"):
        pass
