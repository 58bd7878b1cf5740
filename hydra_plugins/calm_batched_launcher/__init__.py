"""Hydra launcher ``hydra/launcher=batched``: a whole sweep as one batched calm_jax rollout.

Light on purpose (Hydra's plugin scan imports it): the launcher lives in
:mod:`.batched_launcher`, its resume markers in :mod:`.markers` and its summary.csv in
:mod:`.summary`; the scan imports only the jax-free
``calm_jax.run.handoff`` and ``calm_jax.io.files``,
and jax and the rest of calm_jax are imported only when a sweep is launched.
"""
