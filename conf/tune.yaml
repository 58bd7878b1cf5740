# Differentiable margin tuning (experiments/tune_margins.py): Adam on gamma, the eps_hat scale,
# the level speed caps and the nominal gain, minimising a time-to-goal surrogate plus a penalty
# on barrier violation of the true state, over training seeds; evaluated on held-out seeds.
defaults:
  - tune_schema
  - /world@run.world: gap
  - /robot@run.robot: r2
  - /perception@run.perception: default
  - /supervisor@run.supervisor: default
  - /sim@run.sim: default
  - _self_

run:
  sim:
    horizon: 40.0
tune:
  steps: 30
  lr: 0.05
  train_seeds: 16
  test_seeds: 32
  test_seed0: 1000
  violation_weight: 100.0
  out: null
