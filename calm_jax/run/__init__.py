"""Layer 8: the engine that runs sweeps, studies and the bench; job reports, the reproduction,
process set-up, provenance and the launcher hand-off."""
