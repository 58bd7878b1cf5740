"""Pytree helpers shared by every data type: :func:`pytree_dataclass` (frozen dataclass,
registered with JAX, with ``.replace``), :func:`stack` and :func:`take`."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

T = TypeVar("T")


def static_field(**kwargs) -> Any:
    """A dataclass field kept as pytree metadata (hashable, part of the treedef), not a leaf."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass whose fields are pytree leaves (those declared with
    :func:`static_field` are metadata), and give it ``replace(**changes)``."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    jax.tree_util.register_dataclass(
        cls, data_fields=[f.name for f in fields if not f.metadata.get("static")],
        meta_fields=[f.name for f in fields if f.metadata.get("static")])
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
    """Leafwise ``jnp.where(cond, new, old)`` of two pytrees of one structure."""
    return jax.tree.map(lambda n, o: jnp.where(cond, n, o), new, old)
