# calm-jax: one run of the CALM-CBF simulator (DESIGN §5). Groups: world, robot, dynamics,
# perception, supervisor, sim, experiment. Schema: calm_jax.config.Config (typos and wrong types fail here).
defaults:
  - calm_schema
  - world: gap
  - robot: r0
  - dynamics: single_integrator
  - perception: default
  - supervisor: default
  - sim: default
  - _self_
  - override hydra/launcher: batched  # a sweep (-m) = one batched rollout (hydra_plugins/)
  - override hydra/sweeper: calm  # basic sweeper + hydra.sweeper.one_at_a_time (E2)

seed: 0
seeds: 1
