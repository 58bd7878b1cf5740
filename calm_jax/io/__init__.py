"""Layer 7: atomic result files, figures and the animation."""
