# Risk-aware percentile supervisor (Definition 3), paper defaults for T, T_hold and thresholds.
# Levels from the most permissive to the most conservative (docs/model.md, "What the supervisor reads").
betas: [40.0, 60.0, 80.0, 100.0]
v_maxs: [0.6, 0.7, 0.85, 1.0]
T: 5          # steps (0.1 s)
T_hold: 5     # steps (0.1 s)
eta_rel: 0.02
eta_up: 0.05
h_rel: 0.02
h_up: 0.06
progress: distance          # Pi_T reading: distance [m] over T steps, or rate [m/s] (eta's unit)
progress_source: estimate   # estimate (raw x_hat; docs/model.md), filtered (EMA of x_hat), odometry
progress_smoothing: 0.2     # the filtered source's weight per step, in (0, 1]
