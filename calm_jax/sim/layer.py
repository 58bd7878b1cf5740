"""The CALM-CBF safety layer: from a state estimate and ANY nominal input (a policy network, an
MPC, a joystick log, the built-in controller) to the filtered input, the supervisor's next state
and what the filter did. The simulator's own step (:func:`calm_jax.sim.step.step`) runs its
control through this layer, so the library and the simulator share one path.

Per step, for a robot variant (R0, R1, R2: ``RunParams.variant``) and the supervisor's level:

1. error bound: ``eps_hat(x_hat)`` from the beacons (eq. 19; R0 uses ``eps_max``), scaled by
   ``eps_scale``, per error block of the dynamics;
2. Lipschitz constants: R2 reads the grid envelope at the level's percentile over the cells
   meeting the error ball plus the two-step reachable set (eq. 12-13), R0 / R1 the global ones;
3. margins and rows: ``a = (L_Lfh + L_alpha_h) eps``, ``b = L_Lgh eps`` (eq. 7/9) and the
   constraint ``G_k u - b_k ||u|| >= c_k`` of eq. (6) per obstacle;
4. the exact filter: ``min ||u - u_nom||^2`` over those rows and the level's input box;
5. the supervisor (Definition 3, R2 only): progress along the route and the robust clearance
   ``min_k h_k - a_k / gamma`` move the level.

Everything is pure JAX on one run (no batch axis): ``jax.vmap`` it over runs, ``jax.jit`` it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from calm_jax.core import tree
from calm_jax.core.constants import R0, R2
from calm_jax.core.math import first_argmin, value_at_min
from calm_jax.model import supervisor as sup
from calm_jax.model.barrier import barrier_terms
from calm_jax.model.certificate import failed_bits
from calm_jax.model.filter.qp import safety_filter
from calm_jax.model.lipschitz import LipschitzTables, analytic_sup, envelope, speed_bin
from calm_jax.model.margin import (
    constraint_rows,
    margin_coefficients,
    robust_barrier,
    safety_margin,
)
from calm_jax.model.nominal import nominal_control
from calm_jax.model.perception import eps_hat
from calm_jax.sim.params import RunParams, Static
from calm_jax.worlds.route import route_progress
from calm_jax.worlds.world import World


@tree.pytree_dataclass
class LayerParams:
    """What the layer reads for one run: its world (unbatched), the Lipschitz tables (stacked
    over worlds, read at ``run.world_index``) and the run's :class:`RunParams` (robot variant,
    gamma, eps_scale, perception, supervisor). :func:`calm_jax.make_layer` builds them from a
    config."""

    world: World
    tables: LipschitzTables
    run: RunParams


@tree.pytree_dataclass
class Limits:
    """What the supervisor's level allows this step: level () int32, beta () the percentile of
    the Lipschitz envelope, v_max () the speed cap [m/s] that sets the input box. A nominal
    controller should aim within this cap (the built-in one does)."""

    level: jax.Array
    beta: jax.Array
    v_max: jax.Array


@tree.pytree_dataclass
class LayerInfo:
    """What the layer did at one step.

    feasible () bool: an input satisfies every row (else ``u`` is the least-violating one);
    active () bool: the filter changed the nominal input; u_nom (m,) the nominal input given;
    eps () the position's error radius used [m]; sigma_star () the worst noise level over the
    confidence ball [m]; level () int32, beta (), v_max () the supervisor's limits used;
    h_hat () the robust clearance ``min_k h_k - a_k / gamma`` [m]; margin () the MR-CBF margin
    ``a + b ||u||`` of the binding row; binding () int32 the binding row (the obstacle with
    the smallest estimated barrier); env (K, 3J) the Lipschitz constants used; covered () bool:
    the active window covered the box (always for R0 / R1); rows_finite () bool;
    certificate () int32: the step's failed preconditions (:mod:`calm_jax.model.certificate`
    bits; ``p1`` needs the true state and is left to the caller: it is reported as held here).
    """

    feasible: jax.Array
    active: jax.Array
    u_nom: jax.Array
    eps: jax.Array
    sigma_star: jax.Array
    level: jax.Array
    beta: jax.Array
    v_max: jax.Array
    h_hat: jax.Array
    margin: jax.Array
    binding: jax.Array
    env: jax.Array
    covered: jax.Array
    rows_finite: jax.Array
    certificate: jax.Array


@dataclasses.dataclass(frozen=True)
class SafetyLayer:
    """The CALM-CBF safety layer of one static signature (the dynamics, the filter's working
    set, the envelope window and the time step of :class:`~calm_jax.sim.params.Static`);
    every method takes one run's :class:`LayerParams`.
    """

    static: Static

    def init(self, params: LayerParams) -> sup.SupervisorState:
        """The supervisor's first state: the top (most conservative) level."""
        return sup.init_state(params.run.supervisor, params.world.start.dtype)

    def limits(self, state: sup.SupervisorState, params: LayerParams) -> Limits:
        """The level, percentile and speed cap in force (R0 / R1 keep the top level)."""
        run = params.run
        is_r2 = run.variant == R2
        top = run.supervisor.betas.shape[-1] - 1
        level = jnp.where(is_r2, state.level, top)
        return Limits(level=level, beta=jnp.where(is_r2, run.supervisor.betas[level], 100.0),
                      v_max=run.supervisor.v_maxs[level])

    def nominal(self, state: sup.SupervisorState, x_hat, params: LayerParams) -> jax.Array:
        """The built-in nominal input at estimate x_hat (n,): route following at the level's
        speed cap; -> (m,)."""
        return nominal_control(x_hat, params.world.route, self.limits(state, params).v_max,
                               params.run.gain, self.static.dynamics)

    def filter(self, state: sup.SupervisorState, x_hat, u_nom, params: LayerParams
               ) -> tuple[jax.Array, LayerInfo]:
        """Steps 1-4: the filtered input (m,) for estimate x_hat (n,) and nominal u_nom (m,),
        and the step's :class:`LayerInfo`. The supervisor's state is only read."""
        world, tables, run = params.world, params.tables, params.run
        dyn, st, perc = self.static.dynamics, self.static, run.perception
        lim = self.limits(state, params)
        p_hat = dyn.position(x_hat)
        is_r2 = run.variant == R2
        with jax.named_scope("perception"):
            e_hat = eps_hat(p_hat, world, perc)
        bounds = tuple(e * run.eps_scale for e in dyn.error_bounds(
            jnp.where(run.variant == R0, perc.eps_max, e_hat)))
        eps = bounds[0]  # the position's
        with jax.named_scope("envelope"):
            speed = dyn.speed_bound(x_hat, bounds)
            bin_index, beyond = speed_bin(dyn, speed)
            env, covered = envelope(tables, run.world_index, p_hat,
                                    eps + dyn.reach(lim.v_max, speed, st.dt), lim.beta,
                                    st.window, bin_index)
            L = jnp.where(is_r2, env, tables.global_L[run.world_index, bin_index])
            if math.isfinite(dyn.speed_bins[-1]):  # above the last bin: the certified bound
                rb = world.barrier_radii
                L = jnp.where(beyond & world.obstacle_mask[:, None],
                              analytic_sup(rb, rb, dyn, speed).T, L)
        with jax.named_scope("barrier"):
            h, lfh, lgh = barrier_terms(x_hat, world, dyn)
            a, b = margin_coefficients(L, bounds, run.gamma)
            G, c = constraint_rows(h, lfh, lgh, a, run.gamma)
        with jax.named_scope("filter"):
            res = safety_filter(u_nom, G, c, dyn.input_box(lim.v_max), b,
                                mask=world.obstacle_mask, working_set=st.working_set)
        with jax.named_scope("barrier"):
            h_hat = jnp.min(robust_barrier(h, a, run.gamma))
            margin = value_at_min(h, safety_margin(a, b, res.u))
            rows_finite = (jnp.all(jnp.isfinite(G)) & jnp.all(jnp.isfinite(c))
                           & jnp.all(jnp.isfinite(b)))
        covered = covered | ~is_r2
        return res.u, LayerInfo(
            feasible=res.feasible, active=res.active, u_nom=u_nom, eps=eps,
            sigma_star=e_hat / perc.confidence, level=lim.level, beta=lim.beta, v_max=lim.v_max,
            h_hat=h_hat, margin=margin, binding=first_argmin(h), env=L, covered=covered,
            rows_finite=rows_finite,
            certificate=self._certificate(res.feasible, covered, lim.beta, rows_finite
                                          & jnp.all(jnp.isfinite(res.u)), run))

    def _certificate(self, feasible, covered, beta, finite, run: RunParams) -> jax.Array:
        """The step's certificate bits (p1 reported as held: it needs the true state)."""
        perc = run.perception
        return failed_bits(
            noise_truncated=perc.noise_trunc <= perc.confidence,
            eps_scale=run.eps_scale >= 1.0, p1=jnp.asarray(True),
            lipschitz_certified=run.tables_certified, beta_100=beta >= 100.0,
            window_covered=covered, feasible=feasible,
            discrete_time=run.gamma * self.static.dt < 1.0, finite=finite)

    def supervise(self, state: sup.SupervisorState, x_hat, u, info: LayerInfo,
                  params: LayerParams) -> tuple[sup.SupervisorState, jax.Array]:
        """Step 5: the supervisor's next state after applying u from estimate x_hat (R2 only;
        R0 / R1 keep theirs) and whether it switched level; -> (state, () bool).

        Its progress signal is read at the estimate: the route position of x_hat, and the
        odometry of the commanded step x_hat -> integrate(x_hat, u)."""
        dyn, dt, world, run = self.static.dynamics, self.static.dt, params.world, params.run
        with jax.named_scope("supervisor"):
            s_hat = route_progress(dyn.position(x_hat), world.route)
            d_prog = (route_progress(dyn.position(dyn.integrate(x_hat, u, dt)), world.route)
                      - s_hat)
            new, switched = sup.step(state, run.supervisor,
                                     sup.next_progress(state, run.supervisor, d_prog, s_hat),
                                     info.h_hat, dt)
        is_r2 = run.variant == R2
        return tree.where(is_r2, new, state), switched & is_r2

    def __call__(self, state: sup.SupervisorState, x_hat, u_nom, params: LayerParams
                 ) -> tuple[jax.Array, sup.SupervisorState, LayerInfo]:
        """Filter u_nom (m,) at estimate x_hat (n,), then advance the supervisor; -> (u (m,),
        the supervisor's next state, :class:`LayerInfo`)."""
        u, info = self.filter(state, x_hat, u_nom, params)
        new, _ = self.supervise(state, x_hat, u, info, params)
        return u, new, info
