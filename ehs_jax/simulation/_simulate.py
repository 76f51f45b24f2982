"""Closed-loop simulation: plant + controller + trajectory filter on an integration engine.

:func:`simulate` is pure: it runs under ``jit``, ``vmap`` (over any numeric
field of its inputs) and ``grad``.  Static configuration (horizon, solver,
tolerances, valve order, controller family, sampling, saving) is kept apart
from traced numbers, and the compiled program is cached per static
configuration, so a second call with new numbers does not recompile.

The engine is a strategy chosen by ``solver=`` (:mod:`ehs_jax.numerics`):
diffrax's error-controlled solvers (the default)
or the fixed-step RK4 ``lax.scan`` of the first version.

Failures inside a run never raise: each case carries a :class:`Status`
bit-field.  Bad configuration raises ``ValueError`` before anything runs.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from .. import _tree
from ..controllers._arc import ARCConfig
from ..controllers._laws import Controller
from ..cylinder import CylinderParams
from ..params import ARCGains, Bounds, PIDGains, PlantParams
from ..numerics._solvers import DEFAULT_ATOL, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER
from ._adaptive import run_adaptive
from ._loop import Record, Static, Traced, bind
from ._problem import prepare
from ._rk4 import run_fixed_step
from ._solution import CaseMetrics, Solution


def run(static: Static, init_trajectory: bool, traced: Traced):
    """(CaseMetrics, {field: (n_save, ...)} of static.keep, or None when keep is empty), on static.solver's engine."""
    loop, s0 = bind(static, traced, init_trajectory)
    # anchored: the state starts with the batch/tangent structure it ends with (see _tree.anchor)
    s0 = jax.tree_util.tree_map(jnp.add, s0, _tree.anchored_zeros(s0, traced))
    if static.solver.adaptive:
        return run_adaptive(loop, s0, static.solver, save_ts=static.save_ts, save_every=static.save_every,
                            keep=static.keep)
    return run_fixed_step(loop, s0)


def solution(static: Static, traced: Traced, metrics: CaseMetrics, kept: dict) -> Solution:
    """Solution from a run's output; fields not kept are None.  t is per saved time, V4_bound per case and time."""
    if static.solver.adaptive and static.n_sub == 0:
        t = jnp.asarray(static.save_ts, traced.x0.dtype)
    else:
        n_save = static.n_control // static.save_every
        t = jnp.arange(n_save + 1, dtype=traced.x0.dtype) * (static.save_every * static.dt * max(static.n_sub, 1))
    # per case: V4_0 is (n,) when the metrics of a batch arrive here unmapped (run_batch)
    V4_0 = metrics.V4_0 if jnp.ndim(metrics.V4_0) == 0 else metrics.V4_0[:, None]
    bound = static.law.theorem_bound(traced.gains, t, V4_0)
    fields = {f: kept.get(f) for f in Record._fields}
    return Solution(t=t, V4_bound=bound, status=metrics.status, metrics=metrics, **fields)


def _simulate(static: Static, init_trajectory: bool, traced: Traced) -> Solution:
    metrics, kept = run(static, init_trajectory, traced)
    return solution(static, traced, metrics, kept)


_simulate_jit = jax.jit(_simulate, static_argnums=(0, 1))


def simulate(plant: PlantParams, model: PlantParams, gains: ARCGains | PIDGains, bounds: Bounds | None,
             ref: Callable, *, t_final: float, theta_hat0: ArrayLike, solver=DEFAULT_SOLVER,
             rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
             max_steps: int = DEFAULT_MAX_STEPS, adjoint: str = "reverse",
             disturbance: Callable | None = None, x0: ArrayLike | None = None,
             controller: str | ARCConfig | Controller = "arc", valve: str = "reduced", cylinder: CylinderParams | None = None,
             plant_friction: str = "stribeck", u_max: ArrayLike | None = None, control_dt: float | None = None, noise_std: ArrayLike | None = None,
             noise_key: ArrayLike | None = None, init_trajectory: bool = True, save_every: int | None = None,
             save_dt: float | None = None, ts: ArrayLike | None = None, divergence_threshold: ArrayLike = 1.0,
             beta_drift: ArrayLike | None = None, t_settle: ArrayLike | None = None, u_limit: ArrayLike | None = None,
             check_dt: bool = True, stages: str = "scan") -> Solution:
    """Simulate the closed loop from t = 0 to t_final.

    Args:
      plant: the true plant.  model: the controller's nominal plant.
      gains: the controller's gains (its ``gains_type``): :class:`ARCGains` for the ARC family,
        :class:`PIDGains` for "pid".
      bounds: uncertainty :class:`Bounds` (read by the ARC family; may be None for a law without them).
      ref: reference, a callable pytree t -> (5,) (see :mod:`ehs_jax.references`).
      t_final: horizon [s], a concrete number.
      theta_hat0: (3,) initial estimates of (1/m, d_n, 4 beta_e/Vt).
    Numerics (static; see :mod:`ehs_jax.numerics`):
      solver: "tsit5" (default), "dopri5", "dopri8", "kvaerno5" (stiff), a
        diffrax adaptive solver instance, or "rk4" (fixed step dt, the first
        version's engine: its results reproduce to round-off); or the
        numerics as one object, :class:`~ehs_jax.Adaptive` or
        :class:`~ehs_jax.FixedStep`, which carries its own tolerances, steps
        and budget (leave rtol, atol, dt and max_steps unset).
      rtol, atol: tolerances of the adaptive solvers; atol is in units of
        each state component's typical magnitude (:data:`~ehs_jax.STATE_SCALES`).
      dt: adaptive solvers: the initial step [s] (default: diffrax's
        estimate); "rk4": the fixed step, t_final/dt an integer.
      max_steps: the adaptive solvers' step budget (accepted + rejected);
        a run that uses it up stops with :attr:`Status.MAX_STEPS`.
      adjoint: how gradients pass through an adaptive solve: "reverse"
        (``jax.grad``, checkpointed; default) or "forward" (``jax.jvp``, ``jacfwd``).
      stages: the Runge-Kutta stage layout, "scan" (default; shortest
        compile) or "unrolled" (faster per step, longer compile): RK4's
        (:func:`~ehs_jax.rk4_step`) and the fused adaptive engine's
        (:class:`~ehs_jax.Adaptive`).
      check_dt: "rk4" with concrete inputs: refuse a dt for which RK4 is
        unstable on a stable linear mode of the closed loop at t = 0.
    The loop:
      disturbance: d(t, x) -> m/s^2 added to the load acceleration (x the true
        plant state); a pytree (e.g. :class:`SinusoidalDisturbance`) stays
        traceable, a plain function is static (reuse the object to avoid recompiles).
      x0: initial plant state: (4,) (x_L, v, P_L, x_v), or the whole physical
        state (nx,) (full valve: x_v' and x_v'' appended; two-chamber: P1, P2 in
        place of P_L); default rest at 0.  From (4,), the full valve's x_v',
        x_v'' start at 0 and the chamber pressures at the valve's null
        (:func:`ehs_jax.chamber_pressures`).
      controller: "arc" (default), "drc", "ac", "nominal", "arc-practical",
        "pid", an :class:`ARCConfig` (a variant of the ARC law), or a
        :class:`~ehs_jax.Controller`.
      valve: "reduced" (first-order valve (5), the design model) or "full"
        (third-order valve (4) as unmodeled dynamics).
      cylinder: None for the paper's load-pressure model (6); a
        :class:`~ehs_jax.CylinderParams` for the two-chamber cylinder
        (:func:`ehs_jax.plant_rhs_two_chamber`): chamber pressures, signed port
        flows, entrained air.  The controller still uses the paper's model.
      plant_friction: "stribeck" (default), "tanh", or "coulomb" (Fc sgn v,
        "rk4" only; see :func:`ehs_jax.friction`).
      u_max: valve current limit [A]; None = no saturation.
      control_dt: None for continuous-time control (the law is evaluated
        inside the solver, at every stage); else the sampling period of a
        ZOH digital controller: between instants the plant is integrated
        with u held (adaptive: one error-controlled solve per interval;
        "rk4": control_dt/dt sub-steps), xi and theta_hat are updated by
        forward Euler and the trajectory filter by its exact transition matrix.
      noise_std: (4,) std of additive measurement noise on (x_L, v, P_L, x_v),
        drawn once per control update ("rk4" continuous: per step); needs noise_key.
      init_trajectory: trajectory initialization (53), so that V4(0) = 0
        (default True); False starts the filter at x_Ld.  PID tracks x_Ld.
      divergence_threshold: |x_L - x_Ld| [m] beyond which a run is flagged
        DIVERGED and stopped (default 1.0).
      beta_drift: relative drift rate of the true beta_e [1/s] (oil
        temperature): beta_e(t) = beta_e (1 + beta_drift t); default none.
      t_settle: start of the e metrics in ``Solution.metrics`` [s] (default t_final / 2).
      u_limit: current counted by ``metrics.sat_frac`` [A] (default u_max, else none).
    Saving (at most one of):
      ts: the save times [s] (adaptive, continuous-time control only).
      save_dt: the spacing of saved points [s]; "rk4" and sampled-data runs:
        a multiple of their update period.
      save_every: save every this many control updates ("rk4" and sampled-data runs).
      Default: 1001 points (adaptive continuous), every update otherwise.
    Returns:
      :class:`Solution` at the saved times, with metrics over the whole run.
    Raises:
      ValueError: for bad configuration (checked on concrete values only).
    """
    static, init_trajectory, traced = prepare(
        plant, model, gains, bounds, ref, t_final=t_final, theta_hat0=theta_hat0, solver=solver, rtol=rtol, atol=atol,
        dt=dt, max_steps=max_steps, adjoint=adjoint, disturbance=disturbance, x0=x0, controller=controller,
        valve=valve, cylinder=cylinder, plant_friction=plant_friction, u_max=u_max, control_dt=control_dt,
        noise_std=noise_std,
        noise_key=noise_key, init_trajectory=init_trajectory, save_every=save_every, save_dt=save_dt, ts=ts,
        divergence_threshold=divergence_threshold, beta_drift=beta_drift, t_settle=t_settle, u_limit=u_limit,
        check_dt=check_dt, stages=stages)
    return _simulate_jit(static, init_trajectory, traced)
