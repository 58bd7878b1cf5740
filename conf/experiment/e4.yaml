# @package _global_
# E4 (robots; not in the paper): 3 dynamics x 3 robots x 2 worlds x 3 seeds = 54 jobs, one
# batched rollout per dynamics. Run: calm-jax -m +experiment=e4
experiment: e4
hydra:
  sweeper:
    params:
      dynamics: single_integrator,unicycle,double_integrator
      world: gap,cluttered
      robot: r0,r1,r2
      seed: 0,1,2
