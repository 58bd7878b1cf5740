# @package _global_
# E1 (paper Tables I-IV): 3 seeds x 3 robots x 2 worlds = 18 jobs, one batched rollout per world
# group. Run: calm-jax -m +experiment=e1
experiment: e1
hydra:
  sweeper:
    params:
      world: gap,cluttered
      robot: r0,r1,r2
      seed: 0,1,2
