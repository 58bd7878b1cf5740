# r2: CALM-CBF: eps_hat, grid percentile envelope, risk-aware supervisor
name: r2
gamma: 1.0
gain: 2.0
eps_scale: 1.0
