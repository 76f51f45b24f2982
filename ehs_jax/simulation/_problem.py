"""A simulation's inputs, validated and split into static configuration and traced numbers.

:func:`prepare` checks every option of :func:`~ehs_jax.simulate` on concrete
values, before anything runs, and raises ``ValueError`` for bad configuration;
traced values pass.  It returns ``(static, init_trajectory, traced)``: the
hashable :class:`Static` keys the compiled program, :class:`Traced` carries
the numbers that ``jit``, ``vmap`` and ``grad`` reach.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .. import _tree
from .._validation import concrete
from ..controllers._arc import ARCConfig
from ..controllers._laws import Controller, resolve_controller
from ..cylinder import CylinderParams, check_cylinder
from ..params import ARCGains, Bounds, PIDGains, PlantParams
from ..plant import FRICTION_MODELS
from ..numerics._precision import warn_if_not_x64
from ..numerics._solvers import DEFAULT_ATOL, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER, resolve_solver
from ._loop import Record, Static, Traced, physical_x0, state_size
from ._stability import check_rk4_stability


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


def prepare(plant: PlantParams, model: PlantParams, gains: ARCGains | PIDGains, bounds: Bounds | None,
             ref: Callable, *, t_final: float, theta_hat0: ArrayLike, solver=DEFAULT_SOLVER,
             rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
             max_steps: int = DEFAULT_MAX_STEPS, adjoint: str = "reverse",
             disturbance: Callable | None = None, x0: ArrayLike | None = None,
             controller: str | ARCConfig | Controller = "arc", valve: str = "reduced",
             cylinder: CylinderParams | None = None,
             plant_friction: str = "stribeck", u_max: ArrayLike | None = None,
             control_dt: float | None = None, noise_std: ArrayLike | None = None,
             noise_key: ArrayLike | None = None, init_trajectory: bool = True,
             save_every: int | None = None, save_dt: float | None = None, ts: ArrayLike | None = None,
             divergence_threshold: ArrayLike = 1.0,
             beta_drift: ArrayLike | None = None, t_settle: ArrayLike | None = None,
             u_limit: ArrayLike | None = None, check_dt: bool = True, stages: str = "scan"):
    """Validate the inputs of :func:`simulate`; return (static config, init_trajectory flag, traced inputs)."""
    warn_if_not_x64()
    law, variant = resolve_controller(controller)
    if not isinstance(gains, law.gains_type):
        raise ValueError(f"controller {controller!r} needs {law.gains_type.__name__} as gains, got {type(gains).__name__}")
    if law.uses_bounds and not isinstance(bounds, Bounds):
        raise ValueError(f"controller {controller!r} needs Bounds as bounds, got {type(bounds).__name__}")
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
    static = Static(law, valve, plant_friction, numerics, t_final, step, n_control, n_sub,
                    save_every, u_max is not None, noisy, ref_static, dist_static, drift=beta_drift is not None,
                    keep=Record._fields, save_ts=save_ts, plant=plant_kind)
    x0 = physical_x0(x0, static, plant, cylinder)
    traced = Traced(plant, model, gains, bounds if law.uses_bounds else None, variant, ref_dyn, dist_dyn,
                    theta_hat0, x0, None if u_max is None else jnp.asarray(u_max, dtype),
                    noise_std if noisy else None, noise_key if noisy else None,
                    jnp.asarray(divergence_threshold, dtype),
                    jnp.asarray(0.0 if beta_drift is None else beta_drift, dtype),
                    jnp.asarray(t_settle, dtype), jnp.asarray(u_limit, dtype), cylinder)
    if check_dt and not numerics.adaptive and not _is_traced(traced):
        check_rk4_stability(static, bool(init_trajectory), traced)
    return static, bool(init_trajectory), traced
