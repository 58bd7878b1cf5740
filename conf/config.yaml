# calm-jax: one run of the CALM-CBF simulator (docs/design.md, "Contract"). Groups: world, robot, dynamics,
# perception, supervisor, sim, experiment. Schema: calm_jax.config.schema.Config (typos and wrong types fail here).
defaults:
  - calm_schema
  - world: gap
  - robot: r0
  - dynamics: single_integrator
  - objective: none
  - perception: default
  - supervisor: default
  - sim: default
  - _self_
  - hparams_search: null  # a sweeper preset (after _self_: it sets seeds etc.), e.g.
    # hparams_search=r2_optuna (Optuna, conf/hparams_search/)
  - override hydra/launcher: batched  # a sweep (-m) = one batched rollout (hydra_plugins/)
  # (the sweeper is Hydra's default, so a user's file or the command line may pick another,
  #  e.g. hydra/sweeper=optuna; E2 picks the calm sweeper: conf/experiment/e2.yaml)

seed: 0
seeds: 1
