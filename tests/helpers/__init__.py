"""Shared test helpers (reference solvers, instance generators, checks), imported by the test
modules as ``from helpers.<module> import ...`` (tests/ is on ``sys.path``: it has no
``__init__.py``)."""
