"""Test configuration: float64, JAX footguns as errors, headless matplotlib, shared fixtures."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(scope="session")
def gap():
    from calm_jax.world import gap_world

    return gap_world()


@pytest.fixture(scope="session")
def gap_tables(gap):
    from calm_jax.lipschitz import build_tables

    return build_tables(jax.random.key(0), gap, cell=0.5, n_pairs=32, n_global_pairs=4000)
