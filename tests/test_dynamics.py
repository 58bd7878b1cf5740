"""The robots beyond the single integrator: the dynamics protocol's maths (tracking, exact
integration, the body-safety argument of the unicycle's inflated radius, the certified
Lipschitz bounds) and their config checks. The maths is jitted once per robot (the examples
draw values, not shapes): about 5 s in all."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calm_jax.config import schema
from calm_jax.config.validate import validate
from calm_jax.core.constants import D_ROBOT
from calm_jax.dynamics import DYNAMICS, DoubleIntegrator, Unicycle, make_dynamics, parameters
from calm_jax.model.barrier import circle_barrier, lie_derivatives, obstacle_barrier

ROBOTS = {"unicycle": Unicycle(), "double_integrator": DoubleIntegrator()}
CENTER, RADIUS = np.array([0.3, -0.2]), 0.6
reals = st.floats(-3.0, 3.0)


def _state(dyn, p, extra):
    """A state at position p with the other coordinates from ``extra`` (in the covered box)."""
    if isinstance(dyn, Unicycle):
        return jnp.array([*p, extra[0]])
    return jnp.array([*p, *np.clip(extra, -dyn.velocity_bound, dyn.velocity_bound)])


@pytest.mark.parametrize("name", ROBOTS)
@settings(max_examples=30, deadline=None, derandomize=True)
@given(p=st.tuples(reals, reals), extra=st.tuples(reals, reals), v=st.tuples(reals, reals))
def test_track_moves_the_barrier_point_as_asked(name, p, extra, v):
    """Unicycle: q' = v_des exactly. Double integrator: the commanded acceleration drives the
    velocity toward v_des (d/dt |v - v_des|^2 < 0)."""
    dyn = ROBOTS[name]
    x, v = _state(dyn, p, extra), jnp.array(v)
    u = dyn.track(x, v)
    xdot = dyn.drift(x) + dyn.input_matrix(x) @ u
    if name == "unicycle":
        qdot = jax.jvp(dyn.barrier_point, (x,), (xdot,))[1]
        np.testing.assert_allclose(qdot, v, atol=1e-6)
    else:
        err = x[2:] - v
        assert float(err @ xdot[2:]) <= 0.0


@pytest.mark.parametrize("name", ROBOTS)
@settings(max_examples=20, deadline=None, derandomize=True)
@given(p=st.tuples(reals, reals), extra=st.tuples(reals, reals), u=st.tuples(reals, reals))
def test_integrate_is_the_flow_of_the_held_input(name, p, extra, u):
    """One step of integrate equals the flow of x' = f + g u with u held (RK4, 100 steps)."""
    x, u = _state(ROBOTS[name], p, extra), jnp.array(u)  # float64 (conftest)
    step, flow = _integrate_and_flow(name)
    np.testing.assert_allclose(step(x, u), flow(x, u), atol=1e-10)


@functools.cache
def _integrate_and_flow(name, dt=0.05, n=100):
    """jit(integrate) and jit(RK4 flow of x' = f + g u over dt in n steps) of a robot."""
    dyn = ROBOTS[name]

    def flow(x, u):
        def f(y):
            return dyn.drift(y) + dyn.input_matrix(y) @ u

        def rk4(_, y, h=dt / n):
            k1 = f(y)
            k2 = f(y + h / 2 * k1)
            k3 = f(y + h / 2 * k2)
            return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + f(y + h * k3))

        return jax.lax.fori_loop(0, n, rk4, x)

    return jax.jit(lambda x, u: dyn.integrate(x, u, dt)), jax.jit(flow)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(p=st.tuples(reals, reals), th=reals)
def test_unicycle_look_ahead_barrier_keeps_the_body_clear(p, th):
    """B >= 0 (look-ahead point outside r + d/2 + l) implies the body's clearance >= 0."""
    dyn = ROBOTS["unicycle"]
    x = jnp.array([*p, th])
    B = obstacle_barrier(dyn, CENTER, RADIUS)(x)
    if float(B) >= 0:
        assert float(circle_barrier(x[:2], CENTER, RADIUS)) >= -1e-6


@pytest.mark.parametrize("name", ROBOTS)
@settings(max_examples=150, deadline=None, derandomize=True)
@given(p=st.tuples(reals, reals), extra=st.tuples(reals, reals))
def test_lipschitz_sup_bounds_the_derivatives(name, p, extra):
    """||D_j m(x)|| <= lipschitz_sup(rho(x)) per error block j for m = (L_f B, L_g B, B), with
    rho the barrier
    point's distance from the centre, at every covered state outside the inflated obstacle
    (the bound the certified tables rest on)."""
    dyn = ROBOTS[name]
    x = _state(dyn, p, extra)
    rho = float(jnp.linalg.norm(dyn.barrier_point(x) - CENTER))
    if rho < RADIUS + D_ROBOT / 2 + dyn.barrier_offset:
        return
    jacobian, sup = _jacobian_and_bound(name)
    jac = jax.device_get(jacobian(x))
    norms = [n for cols in (slice(0, 2), slice(2, None))  # blocks: position, then the rest
             for n in (np.linalg.norm(jac[1][cols]), np.linalg.norm(jac[2][:, cols], 2),
                       np.linalg.norm(jac[0][cols]))]
    bound = np.asarray(sup(jnp.asarray(rho)))
    assert np.all(np.asarray(norms) <= bound * (1 + 1e-5) + 1e-6), (norms, bound)


@functools.cache
def _jacobian_and_bound(name):
    """jit(x -> the Jacobian of (L_f B, L_g B, B)) and jit(lipschitz_sup) of a robot."""
    dyn = ROBOTS[name]
    h_fn = obstacle_barrier(dyn, CENTER, RADIUS)
    return (jax.jit(jax.jacobian(lambda y: lie_derivatives(h_fn, y, dyn))),
            jax.jit(dyn.lipschitz_sup))


def test_every_dynamics_has_a_config_file_and_takes_its_schema_fields():
    for name in DYNAMICS:
        dyn = make_dynamics(schema.DynamicsConf(name=name))
        assert isinstance(dyn, DYNAMICS[name])
        for f in parameters(name):
            assert hasattr(schema.DynamicsConf, f)
    assert parameters("single_integrator") == ()


@pytest.mark.parametrize("changes, field, needle", [
    ({"dynamics.lookahead": 0.4}, "dynamics.lookahead", "parameter of unicycle"),
    ({"dynamics.name": "unicycle", "dynamics.alpha1": 3.0}, "dynamics.alpha1",
     "parameter of double_integrator"),
    ({"dynamics.name": "double_integrator", "dynamics.velocity_bound": 0.5},
     "dynamics.velocity_bound", "every level's speed cap"),
    ({"dynamics.name": "unicycle", "dynamics.lookahead": 0.0}, "dynamics.lookahead", "(0, 10]"),
    ({"dynamics.name": "unicycle", "dynamics.v_min_ratio": 2.0}, "dynamics.v_min_ratio",
     "[-1, 1]"),
    ({"dynamics.name": "unicycle", "dynamics.lookahead": 5.0}, "world.start", "offset 5.0"),
])
def test_bad_dynamics_configs_name_the_field(changes, field, needle):
    with pytest.raises(schema.ConfigError) as e:
        validate(schema.replace(schema.Config(), **changes))
    assert any(p.startswith(f"{field} = ") and needle in p for p in e.value.problems), \
        e.value.problems
