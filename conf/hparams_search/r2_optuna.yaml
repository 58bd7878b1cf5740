# @package _global_
# Tune R2's gamma, gain and level speeds (supervisor.speed_scale scales every level's v_max) for
# the mean time to goal over 8 seeds, a run that collides, deadlocks or times out counting as
# 120 s, with Optuna (pip install hydra-optuna-sweeper):
#   calm-jax -m hparams_search=r2_optuna
# Each batch of n_jobs trials (x seeds runs) is ONE batched rollout; the sweep compiles once.
# Best trial: <sweep dir>/optimization_results.yaml.
defaults:
  - override /hydra/sweeper: optuna
  - override /robot: r2
  - override /objective: time_to_goal

seeds: 8
hydra:
  sweeper:
    direction: minimize
    study_name: r2_time_to_goal
    storage: null
    n_trials: 32
    n_jobs: 8
    sampler:
      seed: 0
    params:
      robot.gamma: interval(0.5, 10.0)
      robot.gain: interval(1.0, 4.0)
      supervisor.speed_scale: interval(0.6, 1.5)
