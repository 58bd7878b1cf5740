# Beacon noise field (paper Sec. VI-A). eps_max = confidence * sigma_max.
sigma_min: 0.02
sigma_max: 0.1
s_max: 6.0
confidence: 3.0
noise_trunc: .inf   # untruncated Gaussian; e.g. 3.0 truncates errors at 3 sigma (P1 holds)
