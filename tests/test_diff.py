"""Gradients through the rollout: central finite differences (float64) and finiteness. One
compile of the differentiated rollout per dynamics (the robot variants share it): the single
integrator's about 35 s in the default run; the unicycle's and the double integrator's are
``slow`` (about 50 s each; CI runs them)."""

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.flatten_util import ravel_pytree

from calm_jax.config import schema
from calm_jax.core.sharding import stack_params
from calm_jax.run import engine
from calm_jax.sim import diff

SLOW = pytest.mark.slow  # (each about 50 s: the unicycle's and the double integrator's own
# differentiated rollouts; run by CI with -m slow)


@pytest.fixture(scope="module", params=[
    ("r0", "single_integrator"), ("r1", "single_integrator"), ("r2", "single_integrator"),
    pytest.param(("r2", "unicycle"), marks=SLOW),
    pytest.param(("r1", "double_integrator"), marks=SLOW)], ids=lambda p: "-".join(p))
def problem(request):
    """A short rollout next to the first opening, where the filter is active (the double
    integrator starts further back: its margin holds it off farther, and at [2.6, 0.3] it is
    pushed back behind the route's start, where the loss is flat)."""
    robot, dynamics = request.param
    start = [1.6, 0.3] if dynamics == "double_integrator" else [2.6, 0.3]
    cfg = schema.replace(schema.Config(), **{
        "robot.name": robot, "dynamics.name": dynamics, "sim.horizon": 0.6,
        "world.start": start, "robot.eps_scale": 1.2})
    g = engine.seed_group(cfg, 3, scan=True)
    params = stack_params(g.params)
    theta = diff.init_theta(jax.tree.map(lambda a: a[0], params), g.static.dt)
    return g, params, theta


def test_init_theta_round_trips(problem):
    g, params, theta = problem
    p0 = jax.tree.map(lambda a: a[0], params)
    back = diff.apply_theta(p0, theta, g.static.dt)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(p0), strict=True):
        assert np.allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-9)


def test_gradient_matches_central_differences(problem):
    g, params, theta = problem
    f = diff.value_and_grad(g.static)
    _, grad = f(theta, g.worlds, g.tables, params, 100.0)

    def loss(th):  # (the value of the same program: no second compile for the loss alone)
        return f(th, g.worlds, g.tables, params, 100.0)[0]

    flat, unravel = ravel_pytree(theta)
    gflat = np.asarray(ravel_pytree(grad)[0])
    # directional derivatives along 3 random unit directions (each mixes every parameter)
    dirs = np.random.default_rng(0).normal(size=(3, flat.size))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    h = 1e-4
    fd = np.array([(loss(unravel(flat + h * e)) - loss(unravel(flat - h * e))) / (2 * h)
                   for e in dirs])
    assert np.linalg.norm(fd) > 1e-4  # the test would be vacuous with a flat loss
    assert np.linalg.norm(dirs @ gflat - fd) / np.linalg.norm(fd) < 1e-4


@settings(max_examples=4, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=7, max_size=7))
def test_gradients_are_finite_for_random_parameters(problem, values):
    g, params, theta = problem
    flat, unravel = ravel_pytree(theta)
    th = unravel(np.asarray(values, dtype=flat.dtype))
    value, grad = diff.value_and_grad(g.static)(th, g.worlds, g.tables, params, 100.0)
    assert np.isfinite(float(value))
    assert np.all(np.isfinite(np.asarray(ravel_pytree(grad)[0])))


def test_parametrisation_keeps_the_guarantee(problem):
    """eps_scale >= 1 (P1 kept), 0 < gamma dt < 1 (the discrete-time condition), v_max levels
    positive and non-decreasing, for any theta."""
    g, params, theta = problem
    flat, unravel = ravel_pytree(theta)
    for v in (-50.0, 0.0, 50.0):
        p = diff.apply_theta(jax.tree.map(lambda a: a[0], params),
                             unravel(np.full(flat.shape, v)), g.static.dt)
        assert float(p.eps_scale) >= 1.0 and 0.0 <= float(p.gamma) * g.static.dt < 1.0
        vm = np.asarray(p.supervisor.v_maxs)
        assert np.all(vm >= 0) and np.all(np.diff(vm) >= 0)
