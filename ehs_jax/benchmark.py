"""The default benchmark of the design notes and a controller comparison on it."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .disturbances import SinusoidalDisturbance
from .params import ARCGains, Bounds, PIDGains, PlantParams, replace, theta_from_plant
from .references import Sinusoid, sinusoid
from .controller import resolve_controller
from .simulation import Solution, simulate
from .solvers import DEFAULT_ATOL, DEFAULT_RTOL, DEFAULT_SOLVER, fixed_step_dt

__all__ = ["Benchmark", "default_benchmark", "benchmark_metrics", "compare_controllers", "BENCHMARK_CONTROLLERS"]

BENCHMARK_CONTROLLERS = ("arc", "drc", "ac", "nominal", "pid")


class Benchmark(NamedTuple):
    """One uncertain case: the true plant differs from the controller's model."""

    plant: PlantParams
    model: PlantParams
    gains: ARCGains
    pid_gains: PIDGains
    bounds: Bounds
    ref: Sinusoid
    disturbance: SinusoidalDisturbance
    theta_hat0: Any
    t_final: float = 2.0
    dt: float = 2e-5  # the fixed step when solver="rk4"
    t_settle: float = 1.0


def default_benchmark() -> Benchmark:
    """The design notes' benchmark with parametric uncertainty and an uncertain nonlinearity.

    True plant: m = 60 kg (model 40 kg), beta_e = 3e8 Pa (model 2e8 Pa),
    Stribeck friction (the scenarios' default); d = d_n + 1.4 sin(7 t) with
    d_n = 5 m/s^2, so |d~| <= 1.4 + F_brk/m = 1.6 < delta_d = 2; theta_hat(0)
    = the model's (1/40, 0, 4e12); reference 0.05 sin(2 pi t) m; 2 s, metrics
    after 1 s; dt = 2e-5 s is the step of ``solver="rk4"``.
    """
    model = PlantParams()
    return Benchmark(
        plant=replace(model, m=60.0, beta_e=3e8), model=model, gains=ARCGains(), pid_gains=PIDGains(),
        bounds=Bounds(), ref=sinusoid(0.05, 1.0), disturbance=SinusoidalDisturbance(5.0, 1.4, 7.0, 0.0),
        theta_hat0=theta_from_plant(model))


def benchmark_metrics(sol: Solution) -> dict[str, Any]:
    """rms_e and max_e [m] after the run's t_settle, max_u [A] and status: the run's exact metrics
    (``sol.metrics``); max_e1 [m], max |x_L - x1d| over the run, from the saved points.
    """
    m = sol.metrics
    return {"rms_e": m.rms_e, "max_e": m.max_e, "max_e1": jnp.max(jnp.abs(sol.e1)), "max_u": m.max_u,
            "n_steps": m.n_steps, "status": sol.status}


def compare_controllers(bench: Benchmark | None = None, controllers=BENCHMARK_CONTROLLERS, *,
                        t_final: float | None = None, solver=DEFAULT_SOLVER, rtol: float = DEFAULT_RTOL,
                        atol: float = DEFAULT_ATOL, dt: float | None = None, plant_friction: str = "stribeck",
                        save_dt: float = 1e-3, progress=None):
    """Simulate each controller on the benchmark.

    Returns {name: (Solution, metrics)} with metrics of :func:`benchmark_metrics`;
    the numerics are :func:`~ehs_jax.simulate`'s ("rk4" without dt takes the
    benchmark's dt); trajectories are saved every ``save_dt`` seconds.
    ``progress`` wraps the controller iterable (e.g. ``tqdm``).
    """
    bench = default_benchmark() if bench is None else bench
    t_final = bench.t_final if t_final is None else t_final
    t_settle = min(bench.t_settle, t_final / 2)
    dt = fixed_step_dt(solver, dt, bench.dt)
    out = {}
    names = controllers if progress is None else progress(controllers)
    for name in names:
        law, _ = resolve_controller(name)
        sol = simulate(bench.plant, bench.model, law.default_gains(bench), bench.bounds if law.uses_bounds else None,
                       bench.ref, t_final=t_final, theta_hat0=bench.theta_hat0,
                       solver=solver, rtol=rtol, atol=atol, dt=dt, disturbance=bench.disturbance, controller=name,
                       plant_friction=plant_friction, t_settle=t_settle, save_dt=save_dt)
        sol = jax.block_until_ready(sol)
        out[name] = (sol, benchmark_metrics(sol))
    return out
