"""The default benchmark of the design notes and a controller comparison on it."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .disturbances import SinusoidalDisturbance
from .metrics import rms
from .params import ARCGains, Bounds, PIDGains, PlantParams, replace, theta_from_plant
from .references import Sinusoid, sinusoid
from .simulate import Solution, simulate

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
    dt: float = 2e-5
    t_settle: float = 1.0


def default_benchmark() -> Benchmark:
    """The design notes' benchmark with parametric uncertainty and an uncertain nonlinearity.

    True plant: m = 60 kg (model 40 kg), beta_e = 3e8 Pa (model 2e8 Pa), Coulomb
    friction; d = d_n + 1.4 sin(7 t) with d_n = 5 m/s^2, so |d~| <= 1.4 + Fc/m
    = 1.57 < delta_d = 2; theta_hat(0) = the model's (1/40, 0, 4e12);
    reference 0.05 sin(2 pi t) m; 2 s at dt = 2e-5 s; metrics after 1 s.
    """
    model = PlantParams()
    return Benchmark(
        plant=replace(model, m=60.0, beta_e=3e8), model=model, gains=ARCGains(), pid_gains=PIDGains(),
        bounds=Bounds(), ref=sinusoid(0.05, 1.0), disturbance=SinusoidalDisturbance(5.0, 1.4, 7.0, 0.0),
        theta_hat0=theta_from_plant(model))


def benchmark_metrics(sol: Solution, t_settle: float) -> dict[str, Any]:
    """rms_e and max_e [m] for t >= t_settle, max_e1 [m] over the run, max_u [A], status."""
    late = sol.t >= t_settle
    return {
        "rms_e": rms(sol.e, sol.t, t_settle),
        "max_e": jnp.max(jnp.where(late, jnp.abs(sol.e), 0.0)),
        "max_e1": jnp.max(jnp.abs(sol.e1)),
        "max_u": jnp.max(jnp.abs(sol.u)),
        "status": sol.status,
    }


def compare_controllers(bench: Benchmark | None = None, controllers=BENCHMARK_CONTROLLERS, *,
                        t_final: float | None = None, save_every: int = 50, progress=None):
    """Simulate each controller on the benchmark.

    Returns {name: (Solution, metrics)}; ``progress`` wraps the controller
    iterable (e.g. ``tqdm``).
    """
    bench = default_benchmark() if bench is None else bench
    t_final = bench.t_final if t_final is None else t_final
    out = {}
    names = controllers if progress is None else progress(controllers)
    for name in names:
        pid = name == "pid"
        sol = simulate(bench.plant, bench.model, bench.pid_gains if pid else bench.gains,
                       None if pid else bench.bounds, bench.ref, t_final=t_final, dt=bench.dt,
                       theta_hat0=bench.theta_hat0, disturbance=bench.disturbance, controller=name,
                       save_every=save_every)
        sol = jax.block_until_ready(sol)
        out[name] = (sol, benchmark_metrics(sol, min(bench.t_settle, t_final / 2)))
    return out
