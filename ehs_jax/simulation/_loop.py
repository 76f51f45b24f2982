"""The closed loop bound to one configuration: state, static and traced inputs, the equations.

:class:`Loop` assembles the true plant, the controller, the reference and
its initialization filter into the right-hand side that every engine
integrates (:meth:`Loop.rhs` for continuous-time control, the plant with a
held input for sampled-data control), and the fixed-step RK4 update.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .. import _tree
from ..controllers._arc import _MIN_DROP_FRACTION, ARCConfig
from ..controllers._laws import Controller
from ..cylinder import CylinderParams, chamber_pressures, chamber_volumes, load_pressure, plant_rhs_two_chamber
from ..numerics._integrators import rk4_step
from ..params import ARCGains, Bounds, PIDGains, PlantParams, with_fields
from ..plant import load_flow, load_flow_gain, plant_rhs, plant_rhs_full
from ..numerics._solvers import Adaptive, FixedStep
from ..controllers._trajectory import filter_derivative, filter_matrix, initial_planning_error, reference_with_filter


class LoopState(NamedTuple):
    """Integrated closed-loop state."""

    x: Array          # (nx,) integrated plant coordinates (see Loop.to_physical)
    xi: Array         # () integral of the tracking error seen by the controller [m s]
    theta_hat: Array  # (3,) parameter estimates
    ed: Array         # (4,) planning error x1d - x_Ld and derivatives (trajectory filter)


class Record(NamedTuple):
    x: Array
    u: Array
    e: Array
    e1: Array
    x_ref: Array
    V4: Array
    theta_hat: Array
    z: Array
    u_a: Array
    u_s: Array
    u_cmd: Array  # the law's current before any clip [A] (u where none)


PLANTS = ("paper", "two-chamber")
"""The true plant's cylinder models: the paper's load-pressure (6), or two chambers (:mod:`ehs_jax.cylinder`)."""


EMPTY_FRACTION = 0.01
"""A chamber down to this fraction of its volume at the centre counts as empty
(Status.CHAMBER_EMPTY): the piston has run through the end of its stroke into
the dead volume, where beta/V_i, hence the loop's stiffness, grows without bound."""


def state_size(valve: str, plant: str) -> int:
    """Size of the physical plant state (x_L, v, P_L | P1, P2, x_v[, x_v', x_v''])."""
    return (4 if valve == "reduced" else 6) + (plant == "two-chamber")


@dataclass(frozen=True)
class Static:
    law: Controller       # the control law (ehs_jax.controllers)
    valve: str            # "reduced" | "full"
    plant_friction: str   # ehs_jax.plant.FRICTION_MODELS
    solver: Adaptive | FixedStep  # the integration engine (ehs_jax.numerics)
    t_final: float        # horizon [s]
    dt: float             # RK4: the plant step; adaptive: the control period (sampled) or t_final
    n_control: int        # control updates (continuous RK4: = plant steps; adaptive continuous: 1)
    n_sub: int            # plant steps per control update (adaptive sampled: 1); 0 = continuous-time control
    save_every: int       # control updates per saved point (RK4 and sampled-data runs)
    saturate: bool
    noisy: bool
    ref: _tree.Static
    dist: _tree.Static | None
    drift: bool = False      # beta_e drifts linearly in time
    keep: tuple = ()         # record fields returned as trajectories (() = metrics only)
    checkpoint: bool = False  # rematerialize steps and segments in reverse mode (bounded memory)
    partials: str = "sparse"  # the ARC law's linearization strategy (arc.arc_control)
    save_ts: tuple = ()       # saved times of an adaptive continuous-control run [s]
    plant: str = "paper"      # "paper" (load pressure, (6)) | "two-chamber" (ehs_jax.cylinder)
    lanes: int = 0            # a batch on the fused engine: runs advanced at once per device, refilled (0: vmap)

    @property
    def nx(self) -> int:
        return state_size(self.valve, self.plant)

    @property
    def stages(self) -> str:
        return self.solver.stages if isinstance(self.solver, FixedStep) else "scan"


class Traced(NamedTuple):
    plant: PlantParams
    model: PlantParams
    gains: ARCGains | PIDGains  # the law's gains pytree (law.gains_type)
    bounds: Bounds | None       # None unless law.uses_bounds
    config: ARCConfig | None    # the law's traced variant (the ARC family's weights), or None
    ref: list
    dist: list | None
    theta_hat0: Array
    x0: Array
    u_max: Array | None
    noise_std: Array | None
    noise_key: Array | None
    e_max: Array
    beta_drift: Array  # relative drift rate of beta_e [1/s]
    t_settle: Array    # start of the e metrics [s]
    u_limit: Array     # current counted by sat_frac [A]
    cylinder: CylinderParams | None = None  # the two-chamber plant's own parameters


class Loop(NamedTuple):
    """The closed loop's pieces, bound to one configuration."""

    static: Static
    traced: Traced
    ref: Callable
    dist: Callable | None
    transition: Array  # (4, 4) exact ZOH transition of the trajectory filter over control_dt
    V4_0: Array        # V4 of the initial state (0 with trajectory initialization): where (48) starts

    @property
    def sampled(self) -> bool:
        return self.static.n_sub > 0

    @property
    def control_dt(self) -> float:
        return self.static.dt * max(self.static.n_sub, 1)

    def r(self, t, ed):
        ref_t = self.ref(t)
        if not self.static.law.filters_reference:
            return ref_t
        return reference_with_filter(ref_t, ed, self.traced.gains.filter_pole)

    def ed_dot(self, ed):
        if not self.static.law.filters_reference:
            return jnp.zeros_like(ed)
        return filter_derivative(ed, self.traced.gains.filter_pole)

    def theorem_bound(self, t):
        """Theorem 1 A's bound (48) on V4(t) for this run (NaN for a law without a Lyapunov function)."""
        return self.static.law.theorem_bound(self.traced.gains, t, self.V4_0)

    def V4(self, V4):
        """V4 where the law defines it, else 0: what the V4 quadrature integrates."""
        return V4 if self.static.law.has_lyapunov else jnp.zeros_like(V4)

    def bound_ratio(self, t, V4):
        """V4 / bound (48); 0 where the bound is 0 (t = 0 with V4(0) = 0) and without a Lyapunov function."""
        if not self.static.law.has_lyapunov:
            return jnp.zeros_like(V4)
        bound = self.theorem_bound(t)
        positive = bound > 0
        return jnp.where(positive, V4 / jnp.where(positive, bound, 1.0), 0.0)

    def noise(self, k):
        if not self.static.noisy:
            return 0.0
        key = jax.random.fold_in(self.traced.noise_key, k)
        return self.traced.noise_std * jax.random.normal(key, (4,), dtype=self.traced.x0.dtype)

    def control(self, meas, xi, theta_hat, r):
        """(u applied, theta_hat_dot, (V4, z, u_a, u_s, u commanded))."""
        d = self.traced
        out = self.static.law.control(meas, xi, theta_hat, r, model=d.model, gains=d.gains, bounds=d.bounds,
                                  variant=d.config, partials=self.static.partials)
        u = jnp.clip(out.u, -d.u_max, d.u_max) if self.static.saturate else out.u
        return u, out.theta_hat_dot, (out.V4, out.z, out.u_a, out.u_s, out.u)

    @property
    def _xv(self) -> int:
        """Index of x_v in the plant state."""
        return 4 if self.static.plant == "two-chamber" else 3

    def load_pressure(self, x):
        """P_L [Pa] of a plant state (physical or integrated: the pressures are the same)."""
        if self.static.plant == "two-chamber":
            return load_pressure(x[2], x[3], self.traced.cylinder)
        return x[2]

    @property
    def stall_pressure(self):
        """The load pressure at which the valve passes no flow into the loaded chamber [Pa]."""
        if self.static.plant == "two-chamber":
            return self.traced.plant.Ps - self.traced.cylinder.P_r
        return self.traced.plant.Ps

    def force_ratio(self, x):
        """|P_L| / stall pressure of a plant state: the fraction of the actuator's stall force in use."""
        return jnp.abs(self.load_pressure(x)) / self.stall_pressure

    def chamber_empty(self, x):
        """Bool: a chamber of the two-chamber plant is down to EMPTY_FRACTION of its volume at the centre
        (False for the paper's plant)."""
        if self.static.plant != "two-chamber":
            return jnp.zeros((), bool)
        cyl = self.traced.cylinder
        V1, V2 = chamber_volumes(x[0], self.traced.plant, cyl)
        return (V1 <= EMPTY_FRACTION * cyl.V1_0) | (V2 <= EMPTY_FRACTION * cyl.V2_0)

    def measured(self, x):
        """(x_L, v, P_L, x_v) of a physical plant state: what the controller measures."""
        if self.static.plant == "paper":
            return x[:4]
        return jnp.stack([x[0], x[1], self.load_pressure(x), x[self._xv]])

    def measure(self, xs):
        """:meth:`measured` from the integrated coordinates."""
        return self.measured(self.to_physical(xs))

    # With the reduced valve the loop integrates q = Q_L in place of x_v.  The ARC
    # law's u jumps where x_v changes sign (g3 does), so x_v' is discontinuous
    # there, but Q_L' = dQ_L/dx3 x3' + g3 x_v' is continuous: in these
    # coordinates RK4 keeps its order across valve reversals.  q takes the
    # pressure drop floored as the law's g3 does (a millionth of Ps), so it
    # stays invertible past the pressure limit, where the plant's flow is 0
    # but the spool still moves: there q = kq sqrt(floor) x_v.  The two-chamber
    # plant takes the same q of its load pressure: the law's jump is the same.
    def _coordinate(self, P_L, x_v):
        p = self.traced.plant
        return load_flow(P_L, x_v, p, _MIN_DROP_FRACTION * p.Ps)

    def to_physical(self, xs):
        """Integrated plant coordinates -> the physical state (x_L, v, P_L | P1, P2, x_v[, x_v', x_v''])."""
        if self.static.valve == "full":
            return xs
        p = self.traced.plant
        i = self._xv
        g3 = load_flow_gain(self.load_pressure(xs), xs[i], p, _MIN_DROP_FRACTION * p.Ps)  # sgn(q) = sgn(x_v)
        return xs.at[i].set(xs[i] / g3)

    def from_physical(self, x):
        if self.static.valve == "full":
            return x
        i = self._xv
        return x.at[i].set(self._coordinate(self.load_pressure(x), x[i]))

    def plant_at(self, t) -> PlantParams:
        """The true plant at time t: beta_e(t) = beta_e (1 + beta_drift t) when drifting."""
        p = self.traced.plant
        if not self.static.drift:
            return p
        return with_fields(p, beta_e=p.beta_e * (1.0 + self.traced.beta_drift * t))

    def plant_rhs(self, t, xs, u):
        """d/dt of the integrated plant coordinates."""
        x = self.to_physical(xs)
        d = 0.0 if self.dist is None else self.dist(t, x)
        p = self.plant_at(t)
        if self.static.plant == "two-chamber":
            dx = plant_rhs_two_chamber(x, u, p, self.traced.cylinder, d, friction_model=self.static.plant_friction)
        elif self.static.valve == "full":
            dx = plant_rhs_full(x, u, p, d, self.static.plant_friction)
        else:
            dx = plant_rhs(x, u, p, d, self.static.plant_friction)
        if self.static.valve == "full":
            return dx
        i = self._xv
        _, dq = jax.jvp(lambda xx: self._coordinate(self.load_pressure(xx), xx[i]), (x,), (dx,))
        return dx.at[i].set(dq)

    def rhs(self, t, s: LoopState, noise=0.0):
        """Continuous-time closed loop: (dS/dt, record at (t, s))."""
        r = self.r(t, s.ed)
        meas = self.measure(s.x) + noise
        u, thd, law = self.control(meas, s.xi, s.theta_hat, r)
        ds = LoopState(self.plant_rhs(t, s.x, u), meas[0] - r[0], thd, self.ed_dot(s.ed))
        return ds, self.record(t, s, r, u, law)

    def record(self, t, s, r, u, law):
        x_ref = self.ref(t)[0]
        V4, z, u_a, u_s, u_cmd = law
        x = self.to_physical(s.x)
        return Record(x, u, x[0] - x_ref, x[0] - r[0], x_ref, V4, s.theta_hat, z, u_a, u_s, u_cmd)

    def step(self, s: LoopState, k):
        """One control update k -> k+1: (next state, record at step start)."""
        t = jnp.asarray(k, self.traced.x0.dtype) * self.control_dt
        if not self.sampled:
            return rk4_step(lambda tt, ss: self.rhs(tt, ss, self.noise(k)), t, s, self.static.dt, has_aux=True,
                            stages=self.static.stages)
        r = self.r(t, s.ed)
        meas = self.measure(s.x) + self.noise(k)
        u, thd, law = self.control(meas, s.xi, s.theta_hat, r)

        def substep(x, j):
            tj = t + jnp.asarray(j, t.dtype) * self.static.dt
            return rk4_step(lambda tt, xx: self.plant_rhs(tt, xx, u), tj, x, self.static.dt, stages=self.static.stages), None

        x_next, _ = jax.lax.scan(substep, s.x, jnp.arange(self.static.n_sub))
        Ts = self.control_dt
        ed_next = self.transition @ s.ed
        s_next = LoopState(x_next, s.xi + Ts * (meas[0] - r[0]), s.theta_hat + Ts * thd, ed_next)
        return s_next, self.record(t, s, r, u, law)


def make_loop(static: Static, traced: Traced) -> Loop:
    """The closed loop for one configuration."""
    ref = _tree.combine(traced.ref, static.ref)
    dist = None if static.dist is None else _tree.combine(traced.dist, static.dist)
    loop = Loop(static, traced, ref, dist, jnp.eye(4, dtype=traced.x0.dtype), jnp.zeros((), traced.x0.dtype))
    if static.law.filters_reference and loop.sampled:  # loop-invariant: computed once here, not per control update
        loop = loop._replace(transition=jax.scipy.linalg.expm(filter_matrix(traced.gains.filter_pole) * loop.control_dt))
    return loop


def physical_x0(x0: ArrayLike, static: Static, plant: PlantParams, cylinder: CylinderParams | None) -> Array:
    """The (nx,) physical initial plant state from x0: (nx,) as is, or (4,) (x_L, v, P_L, x_v).

    From (4,) the valve's higher derivatives start at 0 and the two-chamber
    plant's pressures at the valve's null for P_L (:func:`ehs_jax.chamber_pressures`).
    """
    if x0.shape[-1] == static.nx:
        return x0
    x_L, v, P_L, x_v = x0[0], x0[1], x0[2], x0[3]
    zero = jnp.zeros_like(x_L)
    head = [x_L, v, *chamber_pressures(P_L, plant, cylinder)] if static.plant == "two-chamber" else [x_L, v, P_L]
    return jnp.stack(head + [x_v] + ([zero, zero] if static.valve == "full" else []))


def bind(static: Static, traced: Traced, init_trajectory: bool) -> tuple[Loop, LoopState]:
    """The closed loop for one configuration, and its initial state."""
    loop = make_loop(static, traced)
    x0 = traced.x0
    if static.law.filters_reference and init_trajectory:
        ed0 = initial_planning_error(loop.measured(x0), traced.theta_hat0, loop.ref(jnp.zeros((), x0.dtype)), traced.model,
                                     traced.bounds)
    else:
        ed0 = jnp.zeros(4, x0.dtype)
    s0 = LoopState(loop.from_physical(x0), jnp.zeros((), x0.dtype), traced.theta_hat0, ed0)
    if not static.law.has_lyapunov:
        loop = loop._replace(V4_0=jnp.full((), jnp.nan, x0.dtype))
    elif not init_trajectory:
        # (48) starts from V4(0) of the true (noise-free) initial state.  With trajectory
        # initialization V4(0) = 0 by construction (Lemma 4) and stays exactly 0: the
        # round-off of a computed V4(0) would make V4/bound at t = 0 a ratio of round-offs.
        V4_0 = loop.control(loop.measured(x0), s0.xi, s0.theta_hat, loop.r(jnp.zeros((), x0.dtype), ed0))[2][0]
        loop = loop._replace(V4_0=V4_0)
    return loop, s0


def flatten_state(s: LoopState) -> Array:
    """The raveled loop state (nx + 8,): x, xi, theta_hat, e_d (the order of ``ravel_pytree``)."""
    return jnp.concatenate([s.x, s.xi[None], s.theta_hat, s.ed])


def unflatten_state(y: ArrayLike, nx: int) -> LoopState:
    """:class:`LoopState` from the first nx + 8 entries of y."""
    return LoopState(y[:nx], y[nx], y[nx + 1:nx + 4], y[nx + 4:nx + 8])


def all_finite(tree) -> Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(tree)]))


