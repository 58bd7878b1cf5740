"""Hydra launcher ``hydra/launcher=batched``: a whole sweep as one batched calm_jax rollout.

Light on purpose (Hydra's plugin scan imports it): the launcher lives in
:mod:`.batched_launcher`, and jax / calm_jax are imported only when a sweep is launched.
"""
