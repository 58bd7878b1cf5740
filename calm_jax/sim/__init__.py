"""Layer 5: typed run parameters, one simulation step, running statistics, the scanned rollout
and gradients through it. Knows nothing of the config schema."""
