# @package _global_
# E3 (paper Table VIII): R2 in the Gap world, seed 0, over the noise plateau sigma_max (3 jobs).
# Run: calm-jax -m +experiment=e3
defaults:
  - override /robot: r2
  - override /world: gap

experiment: e3
seed: 0
hydra:
  sweeper:
    params:
      perception.sigma_max: 0.1,0.15,0.2
