# calm-jax: one run of the CALM-CBF simulator (DESIGN §5). Groups: world, robot, perception,
# supervisor, sim, experiment. Schema: calm_jax.config.Config (typos and wrong types fail here).
defaults:
  - calm_schema
  - world: gap
  - robot: r0
  - perception: default
  - supervisor: default
  - sim: default
  - _self_

seed: 0
seeds: 1
