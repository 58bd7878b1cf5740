"""Placing a batch of runs on the local devices (its leading axis split across them)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from calm_jax import tree


def stack_params(params):
    """Stack per-run parameters along a leading batch axis, placed by :func:`shard_runs`."""
    return shard_runs(tree.stack(params, host=True))


MIN_RUNS_PER_DEVICE = 64
"""Smaller batches stay on one device: splitting them gains little, and in float32 XLA's
rounding can depend on the per-device batch shape (last-bit differences in a few metrics),
so small sweeps stay bit-identical to one-run-at-a-time execution."""


def shard_runs(batch):
    """Place a batched pytree on the local devices: its leading (run) axis split across a 1-D
    ``Mesh`` when there are several devices, it divides evenly and each device gets at least
    MIN_RUNS_PER_DEVICE runs, else on the default device. Worlds and tables stay replicated;
    jit then runs each device's runs where they live."""
    devices = jax.local_devices()
    n = jax.tree.leaves(batch)[0].shape[0]
    if len(devices) == 1 or n % len(devices) or n < MIN_RUNS_PER_DEVICE * len(devices):
        return jax.tree.map(jnp.asarray, batch)
    sharding = NamedSharding(Mesh(np.asarray(devices), ("runs",)), PartitionSpec("runs"))
    return jax.device_put(batch, sharding)
