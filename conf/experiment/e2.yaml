# @package _global_
# E2 (paper Tables V-VII): supervisor hyperparameters of R2 in the Gap world, seed 0, one at a
# time (every other parameter at its default), 6 + 6 + 5 + 5 + 5 + 5 = 32 jobs.
# Run: calm-jax -m +experiment=e2   (the calm sweeper: Hydra's basic one plus
# hydra.sweeper.one_at_a_time, selected here)
# Note: supervisor.eta_rel=0.05 equals the default eta_up = 0.05, so that job fails validation
# (eta_rel must be < eta_up) and the other 31 complete.
defaults:
  - override /hydra/sweeper: calm
  - override /robot: r2
  - override /world: gap

experiment: e2
seed: 0
hydra:
  sweeper:
    one_at_a_time:
      supervisor.T: [1, 5, 25, 50, 75, 100]
      supervisor.T_hold: [1, 5, 25, 50, 75, 100]
      supervisor.h_rel: [0.01, 0.02, 0.03, 0.04, 0.05]
      supervisor.h_up: [0.04, 0.06, 0.08, 0.10, 0.12]
      supervisor.eta_rel: [0.01, 0.02, 0.03, 0.04, 0.05]
      supervisor.eta_up: [0.03, 0.05, 0.07, 0.09, 0.11]
