"""The Hydra configs, installed as the package ``calm_jax.conf`` (pyproject.toml maps this folder
there) and read by the apps as ``pkg://calm_jax.conf``.

This file is what makes the folder a package for both readers: Hydra's ``pkg://`` source counts
a package as available only when it holds an ``__init__.py``, and setuptools' editable finder
maps ``calm_jax.conf`` to this folder only when it finds one here.
"""
