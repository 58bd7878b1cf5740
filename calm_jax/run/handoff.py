"""The batched launcher's hand-off of a precomputed job result to the job's task function
(jax-free: the launcher imports it during Hydra's plugin scan).

The launcher runs every job of a sweep in one batched call, then runs each job through Hydra's
``run_job`` inside :func:`offering`, which makes that job's result (and its key) visible to the
task function for the duration of the call only; the task function takes it with :func:`take`
when its own config has the same key. Nothing is global between jobs, and nothing is
swallowed: an error raised while a job runs propagates as it would without the launcher.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from collections.abc import Iterator
from typing import Any


@dataclasses.dataclass
class Offer:
    """A job's precomputed result, offered under its job key; ``taken`` once used."""

    key: str
    result: Any
    taken: bool = False


_OFFER: contextvars.ContextVar[Offer | None] = contextvars.ContextVar("calm_jax_offer",
                                                                      default=None)


@contextlib.contextmanager
def offering(key: str, result: Any) -> Iterator[Offer]:
    """Offer ``result`` to the task function that runs inside this block; -> the offer (its
    ``taken`` says afterwards whether the task function used it)."""
    offer = Offer(key, result)
    token = _OFFER.set(offer)
    try:
        yield offer
    finally:
        _OFFER.reset(token)


def take(key: str) -> Any | None:
    """The result offered for the job with this key, or None (no offer, or another job's)."""
    offer = _OFFER.get()
    if offer is None or offer.key != key:
        return None
    offer.taken = True
    return offer.result
