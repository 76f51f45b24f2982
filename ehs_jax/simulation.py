"""Closed-loop simulation: plant + controller + trajectory filter on an integration engine.

:func:`simulate` is pure: it runs under ``jit``, ``vmap`` (over any numeric
field of its inputs) and ``grad``.  Static configuration (horizon, solver,
tolerances, valve order, controller family, sampling, saving) is kept apart
from traced numbers, and the compiled program is cached per static
configuration, so a second call with new numbers does not recompile.

The engine is a strategy chosen by ``solver=`` (:mod:`ehs_jax.solvers`):
diffrax's error-controlled solvers (:mod:`ehs_jax.adaptive`, the default)
or the fixed-step RK4 ``lax.scan`` of the first version (here).

Failures inside a run never raise: each case carries a :class:`Status`
bit-field.  Bad configuration raises ``ValueError`` before anything runs.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from . import _tree
from ._validation import concrete
from .adaptive import run_adaptive
from .arc import ARCConfig
from .controller import Controller, resolve_controller
from .integrators import rk4_stability
from .params import ARCGains, Bounds, PIDGains, PlantParams
from .plant import FRICTION_MODELS, PRESSURE_LIMIT_FRACTION
from .precision import warn_if_not_x64
from .cylinder import CylinderParams, check_cylinder
from .loop import LoopState, _bind, _Dyn, _finite, _Loop, _Record, _Static, physical_x0, state_size
from .solution import CaseMetrics, Solution, Status, diverged, failed
from .solvers import DEFAULT_ATOL, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER, resolve_solver

__all__ = ["Status", "Solution", "CaseMetrics", "LoopState", "simulate", "ClosedLoopODE", "closed_loop_ode", "diverged",
           "failed"]

Array = Any

class _Acc(NamedTuple):
    """Running sums and maxima behind :class:`CaseMetrics`."""

    sum_e2: Array
    n_late: Array
    max_e: Array
    max_u: Array
    sum_u2: Array
    n_sat: Array
    sum_excess2: Array
    n_all: Array
    max_ratio: Array
    max_pressure: Array
    n_force: Array
    last_e: Array


def _accumulate(acc: _Acc, rec: "_Record", t: Array, loop: _Loop) -> _Acc:
    dyn = loop.dyn
    late = t >= dyn.t_settle
    abs_e, abs_u = jnp.abs(rec.e), jnp.abs(rec.u)
    ratio = loop.bound_ratio(t, rec.V4)
    force = loop.force_ratio(rec.x)
    return _Acc(acc.sum_e2 + jnp.where(late, rec.e ** 2, 0.0), acc.n_late + late.astype(abs_e.dtype),
                jnp.maximum(acc.max_e, jnp.where(late, abs_e, 0.0)), jnp.maximum(acc.max_u, abs_u),
                acc.sum_u2 + rec.u ** 2, acc.n_sat + (abs_u >= dyn.u_limit).astype(abs_e.dtype),
                acc.sum_excess2 + jnp.maximum(abs_u - dyn.u_limit, 0.0) ** 2, acc.n_all + 1.0,
                jnp.maximum(acc.max_ratio, ratio), jnp.maximum(acc.max_pressure, force),
                acc.n_force + (force >= PRESSURE_LIMIT_FRACTION).astype(abs_e.dtype), abs_e)


def _metrics(acc: _Acc, status: Array, law: Controller, t_end: Array, n_steps: Array, V4_0: Array) -> CaseMetrics:
    ratio = acc.max_ratio if law.has_lyapunov else jnp.full_like(acc.max_ratio, jnp.nan)
    return CaseMetrics(rms_e=_safe_sqrt(acc.sum_e2 / jnp.maximum(acc.n_late, 1.0)), max_e=acc.max_e,
                       final_e=acc.last_e, max_u=acc.max_u, rms_u=_safe_sqrt(acc.sum_u2 / acc.n_all),
                       sat_frac=acc.n_sat / acc.n_all, u_excess=_safe_sqrt(acc.sum_excess2 / acc.n_all),
                       max_V4_ratio=ratio, max_pressure=acc.max_pressure,
                       force_limit_frac=acc.n_force / acc.n_all, V4_0=V4_0, n_steps=n_steps,
                       n_rejected=jnp.zeros_like(n_steps), t_end=t_end, status=status)


def _safe_sqrt(x: Array) -> Array:
    # sqrt with a zero (not infinite) derivative at 0: u_excess is 0 wherever u stays in range
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def _segment_length(n: int) -> int:
    """The largest divisor of n not above sqrt(n): segments for sqrt(n)-memory checkpointing."""
    root = int(np.ceil(np.sqrt(n)))
    return max(d for d in range(1, root + 1) if n % d == 0)


def _record_zeros(nx: int, dtype) -> "_Record":
    scalar, three = jnp.zeros((), dtype), jnp.zeros(3, dtype)
    return _Record(jnp.zeros(nx, dtype), scalar, scalar, scalar, scalar, scalar, three, three, scalar, scalar)


def _run(st: _Static, init_trajectory: bool, dyn: _Dyn):
    """(CaseMetrics, {field: (n_save, ...)} of st.keep, or None when keep is empty), on st.solver's engine."""
    if st.solver.adaptive:
        loop, s0 = _bind(st, dyn, init_trajectory)
        s0 = jax.tree_util.tree_map(jnp.add, s0, _tree.anchored_zeros(s0, dyn))
        return run_adaptive(loop, s0, st.solver, save_ts=st.save_ts, save_every=st.save_every, keep=st.keep)
    return _run_rk4(st, init_trajectory, dyn)


def _run_rk4(st: _Static, init_trajectory: bool, dyn: _Dyn):
    """The fixed-step engine: (CaseMetrics, {field: (n_save + 1, ...)} of st.keep, or None when keep is empty).

    The scan runs n_segments + 1 segments of S control updates; updates
    k >= n_steps do not advance the state, and k = n_steps contributes the
    record at t_final.  (Tracing the law once more for that last record
    would double compile time; the S - 1 idle updates cost a fraction 1/n_segments.)
    """
    loop, s0 = _bind(st, dyn, init_trajectory)
    n_steps = st.n_control
    S = st.save_every if st.keep else _segment_length(n_steps)
    dtype = dyn.x0.dtype

    def guarded(carry, k):
        s, status, t_end, acc = carry
        s_new, rec = loop.step(s, k)
        live = k < n_steps
        emptied = live & loop.chamber_empty(s_new.x)
        diverged = live & (~_finite(s_new) | (jnp.abs(rec.e) > dyn.e_max) | emptied)
        advance = live & ((status & Status.DIVERGED) == 0) & ~diverged
        s_next = jax.tree_util.tree_map(lambda a, b: jnp.where(advance, a, b), s_new, s)
        hit_pressure = loop.force_ratio(s_next.x) >= PRESSURE_LIMIT_FRACTION
        flags = (jnp.where(diverged, int(Status.DIVERGED), 0) | jnp.where(hit_pressure, int(Status.PRESSURE_LIMIT), 0)
                 | jnp.where(emptied & ((status & Status.DIVERGED) == 0), int(Status.CHAMBER_EMPTY), 0))
        t = jnp.asarray(k, dtype) * loop.control_dt
        updated = _accumulate(acc, rec, t, loop)
        acc = jax.tree_util.tree_map(lambda a, b: jnp.where(k <= n_steps, a, b), updated, acc)
        t_end = jnp.where(advance, t + loop.control_dt, t_end)
        return (s_next, status | flags.astype(jnp.int32), t_end, acc), rec

    if st.checkpoint:
        guarded = jax.checkpoint(guarded)
    zero_rec = _record_zeros(dyn.x0.shape[0], dtype)
    kept_zero = _tree.anchored_zeros({f: getattr(zero_rec, f) for f in st.keep}, dyn)

    def segment(carry, kc):
        def inner(c, j):
            state, kept = c
            state, rec = guarded(state, kc * S + j)
            kept = {f: jnp.where(j == 0, getattr(rec, f), old) for f, old in kept.items()}
            return (state, kept), None

        (carry, kept), _ = jax.lax.scan(inner, (carry, kept_zero), jnp.arange(S))
        return carry, kept

    if st.checkpoint:
        segment = jax.checkpoint(segment)
    zero = jnp.zeros((), dtype)
    # anchored: every carry starts with the batch/tangent structure it ends with (see _tree.anchor)
    s0 = jax.tree_util.tree_map(jnp.add, s0, _tree.anchored_zeros(s0, dyn))
    status0, t0, acc0 = _tree.anchored_zeros((jnp.zeros((), jnp.int32), zero, _Acc(*(zero for _ in _Acc._fields))),
                                             dyn)
    (_, status, t_end, acc), kept = jax.lax.scan(segment, (s0, status0, t0, acc0), jnp.arange(n_steps // S + 1))
    metrics = _metrics(acc, status, st.law, t_end, jnp.round(t_end / st.dt).astype(jnp.int32), loop.V4_0)
    return metrics, (kept if st.keep else None)


def _solution(st: _Static, dyn: _Dyn, metrics: CaseMetrics, kept: dict) -> Solution:
    """Solution from a run's output; fields not kept are None.  t is per saved time, V4_bound per case and time."""
    if st.solver.adaptive and st.n_sub == 0:
        t = jnp.asarray(st.save_ts, dyn.x0.dtype)
    else:
        n_save = st.n_control // st.save_every
        t = jnp.arange(n_save + 1, dtype=dyn.x0.dtype) * (st.save_every * st.dt * max(st.n_sub, 1))
    # per case: V4_0 is (n,) when the metrics of a batch arrive here unmapped (run_batch)
    V4_0 = metrics.V4_0 if jnp.ndim(metrics.V4_0) == 0 else metrics.V4_0[:, None]
    bound = st.law.theorem_bound(dyn.gains, t, V4_0)
    fields = {f: kept.get(f) for f in _Record._fields}
    return Solution(t=t, V4_bound=bound, status=metrics.status, metrics=metrics, **fields)


def _simulate(st: _Static, init_trajectory: bool, dyn: _Dyn) -> Solution:
    metrics, kept = _run(st, init_trajectory, dyn)
    return _solution(st, dyn, metrics, kept)


_simulate_jit = jax.jit(_simulate, static_argnums=(0, 1))


def _steps(name: str, total: float, dt: float) -> int:
    n = int(round(total / dt))
    if n < 1 or abs(n * dt - total) > 1e-9 * max(total, dt):
        raise ValueError(f"{name} = {total!r} must be a positive integer multiple of dt = {dt!r}")
    return n


def _concrete_float(name: str, value) -> float:
    arr = concrete(value)
    if arr is None or arr.ndim != 0:
        raise ValueError(f"{name} must be a concrete scalar (it fixes the number of steps), got {value!r}")
    if not (np.isfinite(arr) and arr > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return float(arr)


def _is_traced(tree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def _save_grid(t_final: float, update: float | None, n_control: int, save_every, save_dt, ts):
    """(save_every, save_ts) from the saving options; update is the control/step period (None: adaptive continuous)."""
    given = [name for name, value in (("save_every", save_every), ("save_dt", save_dt), ("ts", ts)) if value is not None]
    if len(given) > 1:
        raise ValueError(f"give at most one of save_every, save_dt and ts, got {given}")
    if update is None:  # adaptive, continuous-time control: any times in [0, t_final]
        if save_every is not None:
            raise ValueError("save_every counts fixed steps or control updates; an adaptive continuous-time run "
                             "saves at times: pass save_dt [s] or ts")
        if ts is None:
            n = 1000 if save_dt is None else _steps("t_final", t_final, _concrete_float("save_dt", save_dt))
            ts = np.linspace(0.0, t_final, n + 1)
        ts = np.asarray(ts, dtype=float)
        if ts.ndim != 1 or ts.size < 1 or np.any(np.diff(ts) < 0) or ts[0] < 0 or ts[-1] > t_final * (1 + 1e-12):
            raise ValueError(f"ts must be a non-empty sorted 1-D array of times in [0, t_final = {t_final:g}]")
        return 1, tuple(float(t) for t in ts)
    if ts is not None:
        raise ValueError("ts (arbitrary save times) needs an adaptive solver with continuous-time control; "
                         "use save_dt or save_every")
    if save_dt is not None:
        save_every = _steps("save_dt", _concrete_float("save_dt", save_dt), update)
    save_every = 1 if save_every is None else save_every
    if not isinstance(save_every, int) or save_every < 1 or n_control % save_every:
        raise ValueError(f"save_every must be a positive int dividing the {n_control} control updates, got "
                         f"{save_every!r}")
    return save_every, ()


def _prepare(plant: PlantParams, model: PlantParams, g: ARCGains | PIDGains, b: Bounds | None,
             ref: Callable, *, t_final: float, theta_hat0: Array, solver=DEFAULT_SOLVER,
             rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
             max_steps: int = DEFAULT_MAX_STEPS, adjoint: str = "reverse",
             disturbance: Callable | None = None, x0: Array | None = None,
             controller: str | ARCConfig | Controller = "arc", valve: str = "reduced",
             cylinder: CylinderParams | None = None,
             plant_friction: str = "stribeck", u_max: Array | None = None,
             control_dt: float | None = None, noise_std: Array | None = None,
             noise_key: Array | None = None, init_trajectory: bool = True,
             save_every: int | None = None, save_dt: float | None = None, ts: Array | None = None,
             divergence_threshold: Array = 1.0,
             beta_drift: Array | None = None, t_settle: Array | None = None,
             u_limit: Array | None = None, check_dt: bool = True, stages: str = "scan"):
    """Validate the inputs of :func:`simulate`; return (static config, init flag, traced inputs)."""
    warn_if_not_x64()
    law, variant = resolve_controller(controller)
    if not isinstance(g, law.gains_type):
        raise ValueError(f"controller {controller!r} needs {law.gains_type.__name__} as g, got {type(g).__name__}")
    if law.uses_bounds and not isinstance(b, Bounds):
        raise ValueError(f"controller {controller!r} needs Bounds as b, got {type(b).__name__}")
    if not isinstance(plant, PlantParams) or not isinstance(model, PlantParams):
        raise ValueError("plant and model must be PlantParams")
    if valve not in ("reduced", "full"):
        raise ValueError(f"valve must be 'reduced' or 'full', got {valve!r}")
    if cylinder is not None:
        check_cylinder(cylinder, plant)
    if plant_friction not in FRICTION_MODELS:
        raise ValueError(f"plant_friction must be one of {FRICTION_MODELS}, got {plant_friction!r}")
    if not callable(ref):
        raise ValueError("ref must be callable t -> (5,)")
    t_final = _concrete_float("t_final", t_final)
    if control_dt is not None:
        control_dt = _concrete_float("control_dt", control_dt)
    numerics = resolve_solver(solver, rtol=rtol, atol=atol, dt=None if dt is None else _concrete_float("dt", dt),
                              max_steps=max_steps, t_final=t_final, stages=stages, adjoint=adjoint,
                              control_dt=control_dt)
    if numerics.adaptive:
        if plant_friction == "coulomb":
            raise ValueError("plant_friction='coulomb' (Fc sgn v) is discontinuous at every velocity reversal, "
                             "where an error-controlled solver chatters: use solver='rk4' for it, or the smooth "
                             "'stribeck' law")
        if noise_std is not None and control_dt is None:
            raise ValueError("measurement noise is drawn at control instants: with an adaptive solver it needs "
                             "sampled-data control (control_dt)")
        if control_dt is None:
            step, n_sub, n_control = t_final, 0, 1
        else:
            step, n_sub, n_control = control_dt, 1, _steps("t_final", t_final, control_dt)
        save_every, save_ts = _save_grid(t_final, None if control_dt is None else control_dt, n_control,
                                         save_every, save_dt, ts)
    else:
        step = numerics.dt
        if control_dt is None:
            n_sub, n_control = 0, _steps("t_final", t_final, step)
        else:
            n_sub = _steps("control_dt", control_dt, step)
            n_control = _steps("t_final", t_final, control_dt)
        save_every, save_ts = _save_grid(t_final, step * max(n_sub, 1), n_control, save_every, save_dt, ts)

    dtype = jnp.result_type(float)
    plant_kind = "paper" if cylinder is None else "two-chamber"
    nx = state_size(valve, plant_kind)
    theta_hat0 = jnp.asarray(theta_hat0, dtype)
    if theta_hat0.shape != (3,):
        raise ValueError(f"theta_hat0 must have shape (3,), got {theta_hat0.shape}")
    if x0 is None:
        x0 = jnp.zeros(4, dtype)  # rest: P_L = 0 (two-chamber: at the valve null)
    x0 = jnp.asarray(x0, dtype)
    if x0.shape not in ((4,), (nx,)):
        raise ValueError(f"x0 must have shape (4,) (x_L, v, P_L, x_v) or ({nx},) for the {valve} valve"
                         f"{' and the two-chamber plant' if cylinder is not None else ''}, got {x0.shape}")
    noisy = noise_std is not None
    if noisy:
        noise_std = jnp.broadcast_to(jnp.asarray(noise_std, dtype), (4,))
        if noise_key is None:
            raise ValueError("noise_std needs a noise_key (jax.random.key)")
    ref_dyn, ref_static = _tree.partition(ref)
    dist_dyn, dist_static = (None, None) if disturbance is None else _tree.partition(disturbance)
    if disturbance is not None and not callable(disturbance):
        raise ValueError("disturbance must be callable d(t, x) -> m/s^2")
    settle = concrete(t_settle)
    if settle is not None and not (0.0 <= float(np.max(settle)) and float(np.max(settle)) < t_final):
        raise ValueError(f"t_settle must lie in [0, t_final = {t_final:g}), got {t_settle!r}")

    t_settle = 0.5 * t_final if t_settle is None else t_settle
    if u_limit is None:
        u_limit = np.inf if u_max is None else u_max
    st = _Static(law, valve, plant_friction, numerics, t_final, step, n_control, n_sub,
                 save_every, u_max is not None, noisy, ref_static, dist_static, drift=beta_drift is not None,
                 keep=_Record._fields, save_ts=save_ts, plant=plant_kind)
    x0 = physical_x0(x0, st, plant, cylinder)
    dyn = _Dyn(plant, model, g, b if law.uses_bounds else None, variant, ref_dyn, dist_dyn,
               theta_hat0, x0, None if u_max is None else jnp.asarray(u_max, dtype),
               noise_std if noisy else None, noise_key if noisy else None,
               jnp.asarray(divergence_threshold, dtype),
               jnp.asarray(0.0 if beta_drift is None else beta_drift, dtype),
               jnp.asarray(t_settle, dtype), jnp.asarray(u_limit, dtype), cylinder)
    if check_dt and not numerics.adaptive and not _is_traced(dyn):
        _check_rk4_stability(st, bool(init_trajectory), dyn)
    return st, bool(init_trajectory), dyn


def _linear_modes_impl(st: _Static, init_trajectory: bool, dyn: _Dyn):
    """Eigen-inputs: the Jacobian at t = 0 of what RK4 integrates with step dt."""
    loop, s0 = _bind(st, dyn, init_trajectory)
    if loop.sampled:
        r = loop.r(0.0, s0.ed)
        u = loop.control(loop.measure(s0.x), s0.xi, s0.theta_hat, r)[0]
        return jax.jacfwd(lambda x: loop.plant_rhs(0.0, x, u))(s0.x)
    flat, unravel = ravel_pytree(s0)
    return jax.jacfwd(lambda f: ravel_pytree(loop.rhs(0.0, unravel(f))[0])[0])(flat)


_linear_modes_jit = jax.jit(_linear_modes_impl, static_argnums=(0, 1))


def _check_rk4_stability(st: _Static, init_trajectory: bool, dyn: _Dyn) -> None:
    # the horizon and saving do not change the modes: share one compilation
    st_modes = dataclasses.replace(st, n_control=1, save_every=1)
    jac = np.asarray(_linear_modes_jit(st_modes, init_trajectory, dyn))
    if not np.all(np.isfinite(jac)):
        return  # an ill-posed start is reported per case by the run itself
    lam = np.linalg.eigvals(jac)
    stable = lam.real < 0
    growth = np.abs(rk4_stability(lam * st.dt))
    bad = stable & (growth > 1.0 + 1e-9)
    if np.any(bad):
        fastest = lam[bad][np.argmax(np.abs(lam[bad]))]
        limit = 2.78 / np.abs(fastest)
        raise ValueError(
            f"dt = {st.dt:g} s is too large for RK4: the closed loop has a stable mode at "
            f"lambda = {fastest:.4g} 1/s at t = 0 that RK4 amplifies (|R(lambda dt)| = "
            f"{growth[bad].max():.3g} > 1). Use dt below about {limit:.3g} s.")


def simulate(plant: PlantParams, model: PlantParams, g: ARCGains | PIDGains, b: Bounds | None,
             ref: Callable, *, t_final: float, theta_hat0: Array, solver=DEFAULT_SOLVER,
             rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
             max_steps: int = DEFAULT_MAX_STEPS, adjoint: str = "reverse",
             disturbance: Callable | None = None, x0: Array | None = None,
             controller: str | ARCConfig | Controller = "arc", valve: str = "reduced", cylinder: CylinderParams | None = None,
             plant_friction: str = "stribeck", u_max: Array | None = None, control_dt: float | None = None, noise_std: Array | None = None,
             noise_key: Array | None = None, init_trajectory: bool = True, save_every: int | None = None,
             save_dt: float | None = None, ts: Array | None = None, divergence_threshold: Array = 1.0,
             beta_drift: Array | None = None, t_settle: Array | None = None, u_limit: Array | None = None,
             check_dt: bool = True, stages: str = "scan") -> Solution:
    """Simulate the closed loop from t = 0 to t_final.

    Args:
      plant: the true plant.  model: the controller's nominal plant.
      g: the controller's gains (its ``gains_type``): :class:`ARCGains` for the ARC family,
        :class:`PIDGains` for "pid".
      b: uncertainty :class:`Bounds` (read by the ARC family; may be None for a law without them).
      ref: reference, a callable pytree t -> (5,) (see :mod:`ehs_jax.references`).
      t_final: horizon [s], a concrete number.
      theta_hat0: (3,) initial estimates of (1/m, d_n, 4 beta_e/Vt).
    Numerics (static; see :mod:`ehs_jax.solvers`):
      solver: "tsit5" (default), "dopri5", "dopri8", "kvaerno5" (stiff), a
        diffrax adaptive solver instance, or "rk4" (fixed step dt, the first
        version's engine: its results reproduce to round-off).
      rtol, atol: tolerances of the adaptive solvers; atol is in units of
        each state component's typical magnitude (:data:`ehs_jax.adaptive.STATE_SCALES`).
      dt: adaptive solvers: the initial step [s] (default: diffrax's
        estimate); "rk4": the fixed step, t_final/dt an integer.
      max_steps: the adaptive solvers' step budget (accepted + rejected);
        a run that uses it up stops with :attr:`Status.MAX_STEPS`.
      adjoint: how gradients pass through an adaptive solve: "reverse"
        (``jax.grad``, checkpointed; default) or "forward" (``jax.jvp``, ``jacfwd``).
      stages: RK4's stage layout, "scan" (default; shortest compile) or
        "unrolled" (faster per step, longer compile; :func:`~ehs_jax.rk4_step`).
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
    st, init, dyn = _prepare(
        plant, model, g, b, ref, t_final=t_final, theta_hat0=theta_hat0, solver=solver, rtol=rtol, atol=atol,
        dt=dt, max_steps=max_steps, adjoint=adjoint, disturbance=disturbance, x0=x0, controller=controller,
        valve=valve, cylinder=cylinder, plant_friction=plant_friction, u_max=u_max, control_dt=control_dt,
        noise_std=noise_std,
        noise_key=noise_key, init_trajectory=init_trajectory, save_every=save_every, save_dt=save_dt, ts=ts,
        divergence_threshold=divergence_threshold, beta_drift=beta_drift, t_settle=t_settle, u_limit=u_limit,
        check_dt=check_dt, stages=stages)
    return _simulate_jit(st, init, dyn)


class ClosedLoopODE(NamedTuple):
    """The continuous-time closed loop as an ODE, for other integrators (SciPy, diffrax).

    rhs(t, y) -> dy/dt and y0 are flat (n,) arrays over the integrated
    coordinates (:class:`LoopState`, with Q_L in place of x_v for the
    reduced valve); physical(y) -> (nx,) true plant state (x_L, v, P_L, x_v, ...).
    """

    rhs: Callable
    y0: Array
    physical: Callable
    unravel: Callable


def closed_loop_ode(plant: PlantParams, model: PlantParams, g: ARCGains | PIDGains, b: Bounds | None,
                    ref: Callable, *, theta_hat0: Array, disturbance: Callable | None = None,
                    x0: Array | None = None, controller: str | ARCConfig | Controller = "arc", valve: str = "reduced",
                    cylinder: CylinderParams | None = None, plant_friction: str = "stribeck", u_max: Array | None = None, init_trajectory: bool = True,
                    beta_drift: Array | None = None) -> ClosedLoopODE:
    """The same closed loop that :func:`simulate` integrates, with continuous-time control.

    The options are :func:`simulate`'s of the same names.
    """
    st, init, dyn = _prepare(plant, model, g, b, ref, t_final=1.0, theta_hat0=theta_hat0, solver="rk4", dt=1.0,
                             disturbance=disturbance, x0=x0, controller=controller, valve=valve, cylinder=cylinder,
                             plant_friction=plant_friction, u_max=u_max, init_trajectory=init_trajectory,
                             beta_drift=beta_drift, check_dt=False)
    loop, s0 = _bind(st, dyn, init)
    y0, unravel = ravel_pytree(s0)

    def rhs(t, y):
        return ravel_pytree(loop.rhs(t, unravel(y))[0])[0]

    return ClosedLoopODE(rhs, y0, lambda y: loop.to_physical(unravel(y).x), unravel)
