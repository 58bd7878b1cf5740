"""Placing a batch of runs on the local devices (its leading axis split across them)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from calm_jax.core import tree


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
    mesh = run_mesh(jax.tree.leaves(batch)[0].shape[0])
    if mesh is None:
        return jax.tree.map(jnp.asarray, batch)
    return jax.device_put(batch, NamedSharding(mesh, PartitionSpec(RUNS)))


RUNS = "runs"
"""The mesh axis a batch of runs is split along."""


def run_mesh(n: int) -> Mesh | None:
    """The 1-D ``Mesh`` of the local devices a batch of ``n`` runs is split over (axis
    :data:`RUNS`), or None where it stays on one device (one device; ``n`` not a multiple of
    the device count; fewer than MIN_RUNS_PER_DEVICE runs per device)."""
    devices = jax.local_devices()
    if len(devices) == 1 or n % len(devices) or n < MIN_RUNS_PER_DEVICE * len(devices):
        return None
    return Mesh(np.asarray(devices), (RUNS,))


def per_device(fn, n: int, split: tuple[bool, ...]):
    """``fn`` as one program per device, each on its own block of a batch of ``n`` runs
    (``shard_map`` over :func:`run_mesh`), or ``fn`` itself where the batch stays on one device
    (or several processes share it). ``split[i]``: positional argument i has the runs as its
    leading axis (else it is replicated); every output has. The devices then never wait for
    each other inside ``fn``: each one's loops end when its own runs are done.

    (check_vma is off: the filter's ``custom_vmap`` loops start from per-run constants, which the
    varying-axes check would have to be told about at every loop.)"""
    mesh = run_mesh(n) if jax.process_count() == 1 else None
    if mesh is None:
        return fn
    specs = tuple(PartitionSpec(RUNS) if s else PartitionSpec() for s in split)
    return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(RUNS),
                         check_vma=False)
