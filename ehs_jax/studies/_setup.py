"""The problem a study solves: the controller's model, the reference, the horizon and the current it counts against."""

from __future__ import annotations

from typing import NamedTuple

from jax.typing import ArrayLike

from ..disturbances import SinusoidalDisturbance
from ..params import VALVE_CURRENT_LIMIT, ARCGains, Bounds, PIDGains, PlantParams, replace, theta_from_plant
from ..references import Sinusoid, sinusoid

__all__ = ["Setup", "default_setup"]


class Setup(NamedTuple):
    """A problem setup: one uncertain case and what a study of it measures.

    plant, model: the true plant and the controller's nominal model (:class:`~ehs_jax.PlantParams`).
    gains, pid_gains: the default gains of the ARC family and of PID.
    bounds: the uncertainty :class:`~ehs_jax.Bounds` the ARC family is designed for.
    ref: the reference (a callable pytree t -> (5,)).  disturbance: d(t, x) [m/s^2].
    theta_hat0: (3,) initial estimates of (1/m, d_n, 4 beta_e/Vt).
    t_final: the horizon [s].  t_settle: the start of the error metrics [s].
    dt: the fixed step of ``solver="rk4"`` [s].
    u_limit: the valve current [A] a study counts against (``sat_frac``,
      ``u_excess``, the tuning loss' current terms, the validation of tuned
      gains), unless the scenario clips at its own u_max
      (:func:`~ehs_jax.counted_current`).  Default the valve's rating,
      :data:`~ehs_jax.VALVE_CURRENT_LIMIT`.

    Batch studies replace plant, disturbance and theta_hat0 by each case's.
    """

    plant: PlantParams
    model: PlantParams
    gains: ARCGains
    pid_gains: PIDGains
    bounds: Bounds
    ref: Sinusoid
    disturbance: SinusoidalDisturbance
    theta_hat0: ArrayLike
    t_final: float = 2.0
    dt: float = 2e-5  # the fixed step when solver="rk4"
    t_settle: float = 1.0
    u_limit: float = VALVE_CURRENT_LIMIT


def default_setup() -> Setup:
    """The design notes' benchmark with parametric uncertainty and an uncertain nonlinearity.

    True plant: m = 60 kg (model 40 kg), beta_e = 3e8 Pa (model 2e8 Pa),
    Stribeck friction (the scenarios' default); d = d_n + 1.4 sin(7 t) with
    d_n = 5 m/s^2, so |d~| <= 1.4 + F_brk/m = 1.6 < delta_d = 2; theta_hat(0)
    = the model's (1/40, 0, 4e12); reference 0.05 sin(2 pi t) m; 2 s, metrics
    after 1 s; dt = 2e-5 s is the step of ``solver="rk4"``.
    """
    model = PlantParams()
    return Setup(
        plant=replace(model, m=60.0, beta_e=3e8), model=model, gains=ARCGains(), pid_gains=PIDGains(),
        bounds=Bounds(), ref=sinusoid(0.05, 1.0), disturbance=SinusoidalDisturbance(5.0, 1.4, 7.0, 0.0),
        theta_hat0=theta_from_plant(model))


