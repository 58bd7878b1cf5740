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
BARRIERS = {"unicycle-body": Unicycle(barrier="body"), "unicycle-lookahead": Unicycle(),
            "double_integrator-braking": DoubleIntegrator(barrier="braking"),
            "double_integrator-hocbf": DoubleIntegrator()}
"""Every barrier of every robot (the bounds and the body-safety argument differ by barrier)."""
CENTER, RADIUS = np.array([0.3, -0.2]), 0.6
reals = st.floats(-3.0, 3.0)


def _state(dyn, p, extra):
    """A state at position p with the other coordinates from ``extra`` (heading, velocity)."""
    if isinstance(dyn, Unicycle):
        return jnp.array([*p, extra[0]])
    return jnp.array([*p, *extra])


@pytest.mark.parametrize("name", ROBOTS)
@settings(max_examples=30, deadline=None, derandomize=True)
@given(p=st.tuples(reals, reals), extra=st.tuples(reals, reals), v=st.tuples(reals, reals))
def test_track_moves_the_tracking_point_as_asked(name, p, extra, v):
    """Unicycle: q' = v_des exactly. Double integrator: the commanded acceleration drives the
    velocity toward v_des (d/dt |v - v_des|^2 < 0)."""
    dyn = ROBOTS[name]
    x, v = _state(dyn, p, extra), jnp.array(v)
    u = dyn.track(x, v)
    xdot = dyn.drift(x) + dyn.input_matrix(x) @ u
    if name == "unicycle":
        qdot = jax.jvp(dyn.tracking_point, (x,), (xdot,))[1]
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


@pytest.mark.parametrize("name", BARRIERS)
@settings(max_examples=100, deadline=None, derandomize=True)
@given(p=st.tuples(reals, reals), extra=st.tuples(reals, reals))
def test_every_barrier_keeps_the_body_clear(name, p, extra):
    """B >= 0 implies the body's clearance h(p) >= 0: the unicycle's look-ahead point outside
    r + d/2 + l, the braking barrier's B <= h; at rest every B is h (a start at rest is safe
    exactly when B is)."""
    dyn = BARRIERS[name]
    x = _state(dyn, p, extra)
    B, h = (float(v) for v in _barrier_and_clearance(name)(x))
    if B >= 0 and not name.endswith("hocbf"):  # (hocbf: B >= 0 bounds h' only)
        assert h >= -1e-6
    if name.startswith("double"):
        rest = x.at[2:].set(0.0)
        B0, h0 = (float(v) for v in _barrier_and_clearance(name)(rest))
        assert B0 == pytest.approx(h0, abs=1e-12)


@functools.cache
def _barrier_and_clearance(name):
    dyn = BARRIERS[name]
    B = obstacle_barrier(dyn, CENTER, RADIUS)
    return jax.jit(lambda x: (B(x), circle_barrier(dyn.position(x), CENTER, RADIUS)))


@pytest.mark.parametrize("name", BARRIERS)
@settings(max_examples=150, deadline=None, derandomize=True)
@given(p=st.tuples(reals, reals), extra=st.tuples(reals, reals))
def test_lipschitz_sup_bounds_the_derivatives(name, p, extra):
    """||D_j m(x)|| <= lipschitz_sup(rho(x), |v|) per error block j for m = (L_f B, L_g B, B),
    with rho the barrier point's distance from the centre and |v| the speed (the double
    integrator's; ignored otherwise), at every state outside the inflated obstacle (the
    bound the certified tables rest on)."""
    dyn = BARRIERS[name]
    x = _state(dyn, p, extra)
    rho = float(jnp.linalg.norm(dyn.barrier_point(x) - CENTER))
    if rho < RADIUS + D_ROBOT / 2 + dyn.barrier_offset:
        return
    jacobian, sup = _jacobian_and_bound(name)
    jac = jax.device_get(jacobian(x))
    norms = [n for cols in (slice(0, 2), slice(2, None))  # blocks: position, then the rest
             for n in (np.linalg.norm(jac[1][cols]), np.linalg.norm(jac[2][:, cols], 2),
                       np.linalg.norm(jac[0][cols]))]
    speed = float(jnp.linalg.norm(x[2:])) if dyn.state_dim == 4 else 0.0
    bound = np.asarray(sup(jnp.asarray(rho), jnp.asarray(speed)))
    assert np.all(np.asarray(norms) <= bound * (1 + 1e-5) + 1e-6), (norms, bound)


@functools.cache
def _jacobian_and_bound(name):
    """jit(x -> the Jacobian of (L_f B, L_g B, B)) and jit(lipschitz_sup) of a barrier."""
    dyn = BARRIERS[name]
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
    ({"dynamics.name": "double_integrator", "dynamics.braking": 1.2},
     "dynamics.braking", "below every level's acceleration bound"),
    ({"dynamics.name": "unicycle", "dynamics.barrier": "braking"}, "dynamics.barrier",
     "one of ['lookahead', 'body']"),
    ({"dynamics.barrier": "body"}, "dynamics.barrier", "parameter of unicycle"),
    ({"dynamics.name": "unicycle", "dynamics.lookahead": 0.0}, "dynamics.lookahead", "(0, 10]"),
    ({"dynamics.name": "unicycle", "dynamics.v_min_ratio": 2.0}, "dynamics.v_min_ratio",
     "[-1, 1]"),
    ({"dynamics.name": "unicycle", "dynamics.barrier": "lookahead", "dynamics.lookahead": 5.0},
     "world.start", "offset 5.0"),
])
def test_bad_dynamics_configs_name_the_field(changes, field, needle):
    with pytest.raises(schema.ConfigError) as e:
        validate(schema.replace(schema.Config(), **changes))
    assert any(p.startswith(f"{field} = ") and needle in p for p in e.value.problems), \
        e.value.problems


def test_speed_bins_nest_and_the_layer_reads_the_first_that_holds_the_speed():
    """The double integrator's bins split table_speed evenly; a speed picks the first bin
    whose disc holds it, and one above the last bin is flagged (the layer then takes the
    certified bound at that speed); robots without a speed have one unbounded bin."""
    from calm_jax.model.lipschitz import speed_bin

    dyn = DoubleIntegrator(table_speed=1.6)
    assert dyn.speed_bins == pytest.approx((0.4, 0.8, 1.2, 1.6))
    for speed, want in [(0.0, (0, False)), (0.4, (0, False)), (0.41, (1, False)),
                        (1.6, (3, False)), (1.61, (3, True))]:
        i, beyond = speed_bin(dyn, jnp.asarray(speed))
        assert (int(i), bool(beyond)) == want, speed
    assert Unicycle().speed_bins == (float("inf"),)
    x_hat = jnp.array([0.0, 0.0, 0.3, 0.4])
    assert float(dyn.speed_bound(x_hat, (0.2, 0.05))) == pytest.approx(0.55)
