"""Layer 6: the Hydra schema, eager validation, and lowering a validated config to the sim
layer's parameters (the only layer that knows both)."""
