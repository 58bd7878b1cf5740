# @package _global_
# Seed study (calm_jax.run.study): robots x random cluttered worlds x noise seeds, in chunks.
# Run: calm-jax-study study.n=10000   (adds +study=seeds; any other override works too)
# The base config still supplies perception, supervisor, sim and robot gains.
world:
  name: random  # the study's worlds are random_cluttered_world(study.world_seed + i)
  n_pairs: 16  # sampled pairs per Lipschitz cell (memory: 16 worlds x 11.5 MB of tables)
study:
  n: 1000
  robots: [r0, r1, r2]
  seeds_per_world: 4
  world_seed: 0
  seed: 0
  min_opening: 1.75
  n_obstacles: 36
  chunk_worlds: 16
  table_batch: 2
  n_global_pairs: 2000
  out: null
  figure: true
  # shards (calm_jax/run/shards.py): each chunk of chunk_worlds worlds is kept in out/shards,
  # so a rerun resumes; submitit_local / submitit_slurm run the missing ones as a job array
  launcher: local
  workers: 4
  submitit: {}   # e.g. {slurm_partition: gpu, timeout_min: 60, gpus_per_node: 1}
