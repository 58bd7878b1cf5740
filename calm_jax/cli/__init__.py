"""Layer 9: the command lines (``calm-jax``, ``calm-jax-reproduce``, ``calm-jax-bench``,
``calm-jax-study``)."""
