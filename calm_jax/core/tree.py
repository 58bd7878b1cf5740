"""Pytree helpers shared by every data type: :func:`pytree_dataclass` (frozen dataclass,
registered with JAX, with ``.replace``), :func:`stack` and :func:`take`."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TypeVar

import jax
import jax.numpy as jnp
import numpy as np

T = TypeVar("T")


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass whose fields are all pytree leaves, and give it
    ``replace(**changes)``."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    jax.tree_util.register_dataclass(
        cls, data_fields=[f.name for f in dataclasses.fields(cls)], meta_fields=[])
    cls.replace = lambda self, **changes: dataclasses.replace(self, **changes)
    return cls


def stack(trees: Sequence[T], *, host: bool = False) -> T:
    """Stack equally shaped pytrees along a new leading axis (numpy on the host if ``host``)."""
    xp = np if host else jnp
    return jax.tree.map(lambda *xs: xp.stack(xs), *trees)


def take(tree: T, i) -> T:
    """Entry ``i`` of every leaf's leading axis (``i`` may be traced)."""
    return jax.tree.map(lambda a: a[i], tree)


def where(cond, new: T, old: T) -> T:
    """Leafwise ``jnp.where(cond, new, old)`` of two pytrees of one structure; ``cond`` is a
    scalar or has the leaves' leading axes (one condition per run of a batch ``(B,)``)."""

    def pick(n, o):
        c = cond if jnp.ndim(cond) == 0 else jnp.reshape(
            cond, jnp.shape(cond) + (1,) * (jnp.ndim(n) - jnp.ndim(cond)))
        return jnp.where(c, n, o)

    return jax.tree.map(pick, new, old)
