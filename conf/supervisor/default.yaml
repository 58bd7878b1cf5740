# Risk-aware percentile supervisor (Definition 3), paper defaults for T, T_hold and thresholds.
# Levels from the most permissive to the most conservative (README "Model").
betas: [40.0, 60.0, 80.0, 100.0]
v_maxs: [0.6, 0.7, 0.85, 1.0]
T: 5          # steps (0.1 s)
T_hold: 5     # steps (0.1 s)
eta_rel: 0.02
eta_up: 0.05
h_rel: 0.02
h_up: 0.06
