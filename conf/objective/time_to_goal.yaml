# for a sweeper (Optuna): the mean time to goal over the job's seeds; a run that collides,
# deadlocks, times out or goes non-finite counts as `penalty` seconds (twice the default horizon)
metrics: [t_goal]
statistic: mean
penalty: 120.0
failed: [collided, deadlocked, timeout, nonfinite]
