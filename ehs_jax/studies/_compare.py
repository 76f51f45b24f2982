"""The controller comparison on one problem setup (the main job's table)."""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp

from ..controllers._laws import resolve_controller
from ..numerics._solvers import DEFAULT_ATOL, DEFAULT_RTOL, DEFAULT_SOLVER, fixed_step_dt
from ..simulation import Solution, simulate
from ._setup import Setup, default_setup

__all__ = ["COMPARED_CONTROLLERS", "comparison_metrics", "compare_controllers"]

COMPARED_CONTROLLERS = ("arc", "drc", "ac", "nominal", "pid")
"""The paper's comparison: ARC, DRC, AC and nominal backstepping, with the industrial PID."""


def comparison_metrics(sol: Solution) -> dict[str, Any]:
    """rms_e and max_e [m] after the run's t_settle, max_u [A] and status: the run's exact metrics
    (``sol.metrics``); max_e1 [m], max |x_L - x1d| over the run, from the saved points.
    """
    m = sol.metrics
    return {"rms_e": m.rms_e, "max_e": m.max_e, "max_e1": jnp.max(jnp.abs(sol.e1)), "max_u": m.max_u,
            "n_steps": m.n_steps, "status": sol.status}


def compare_controllers(setup: Setup | None = None, controllers=COMPARED_CONTROLLERS, *,
                        gains: Mapping[str, Any] | None = None, t_final: float | None = None, solver=DEFAULT_SOLVER, rtol: float = DEFAULT_RTOL,
                        atol: float = DEFAULT_ATOL, dt: float | None = None, plant_friction: str = "stribeck",
                        save_dt: float = 1e-3, progress=None):
    """Simulate each controller on one setup (default :func:`~ehs_jax.default_setup`).

    ``gains`` maps a controller's name to the gains it runs at (e.g. tuned
    ones, :func:`~ehs_jax.load_gains`); the others run at their
    ``default_gains(setup)``.

    Returns {name: (Solution, metrics)} with metrics of :func:`comparison_metrics`;
    the numerics are :func:`~ehs_jax.simulate`'s ("rk4" without dt takes the
    setup's dt); trajectories are saved every ``save_dt`` seconds.
    ``progress`` wraps the controller iterable (e.g. ``tqdm``).
    """
    setup = default_setup() if setup is None else setup
    t_final = setup.t_final if t_final is None else t_final
    t_settle = min(setup.t_settle, t_final / 2)
    dt = fixed_step_dt(solver, dt, setup.dt)
    gains = dict(gains or {})
    unknown = sorted(set(gains) - set(controllers))
    if unknown:
        raise ValueError(f"gains given for {unknown}, which are not among the compared controllers {list(controllers)}")
    out = {}
    names = controllers if progress is None else progress(controllers)
    for name in names:
        law, _ = resolve_controller(name)
        run_gains = gains[name] if name in gains else law.default_gains(setup)
        sol = simulate(setup.plant, setup.model, run_gains, setup.bounds if law.uses_bounds else None,
                       setup.ref, t_final=t_final, theta_hat0=setup.theta_hat0,
                       solver=solver, rtol=rtol, atol=atol, dt=dt, disturbance=setup.disturbance, controller=name,
                       plant_friction=plant_friction, t_settle=t_settle, save_dt=save_dt)
        sol = jax.block_until_ready(sol)
        out[name] = (sol, comparison_metrics(sol))
    return out
