"""The exact measurement-robust CBF-QP in closed form (:mod:`.qp`)."""

from calm_jax.model.filter.qp import FilterResult, safety_filter

__all__ = ["FilterResult", "safety_filter"]
