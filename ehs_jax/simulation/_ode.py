"""The continuous-time closed loop as a flat ODE, for other integrators (SciPy, diffrax)."""

from __future__ import annotations

from typing import Callable, NamedTuple

from jax import Array
from jax.flatten_util import ravel_pytree
from jax.typing import ArrayLike

from ..controllers._arc import ARCConfig
from ..controllers._laws import Controller
from ..cylinder import CylinderParams
from ..params import ARCGains, Bounds, PIDGains, PlantParams
from ._loop import bind
from ._problem import prepare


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


def closed_loop_ode(plant: PlantParams, model: PlantParams, gains: ARCGains | PIDGains, bounds: Bounds | None,
                    ref: Callable, *, theta_hat0: ArrayLike, disturbance: Callable | None = None,
                    x0: ArrayLike | None = None, controller: str | ARCConfig | Controller = "arc", valve: str = "reduced",
                    cylinder: CylinderParams | None = None, plant_friction: str = "stribeck", u_max: ArrayLike | None = None, init_trajectory: bool = True,
                    beta_drift: ArrayLike | None = None) -> ClosedLoopODE:
    """The same closed loop that :func:`simulate` integrates, with continuous-time control.

    The options are :func:`simulate`'s of the same names.
    """
    static, init_trajectory, traced = prepare(plant, model, gains, bounds, ref, t_final=1.0, theta_hat0=theta_hat0, solver="rk4", dt=1.0,
                             disturbance=disturbance, x0=x0, controller=controller, valve=valve, cylinder=cylinder,
                             plant_friction=plant_friction, u_max=u_max, init_trajectory=init_trajectory,
                             beta_drift=beta_drift, check_dt=False)
    loop, s0 = bind(static, traced, init_trajectory)
    y0, unravel = ravel_pytree(s0)

    def rhs(t, y):
        return ravel_pytree(loop.rhs(t, unravel(y))[0])[0]

    return ClosedLoopODE(rhs, y0, lambda y: loop.to_physical(unravel(y).x), unravel)
