"""Electro-hydraulic plant, eq. (1)-(6) of the paper.

State of the reduced-valve plant (6): x = (x_L [m], v [m/s], P_L [Pa], x_v [m]).
State of the full-valve plant: x = (x_L, v, P_L, x_v, x_v' [m/s], x_v'' [m/s^2]),
with the paper's third-order servovalve (4) as unmodeled dynamics.

The load flow (3) is evaluated with the pressure drop clipped at zero, so that
|P_L| >= P_s gives zero flow instead of a NaN; the simulator reports that event
in its per-case status (:data:`ehs_jax.Status.PRESSURE_LIMIT`).

Friction (:func:`friction`) has three laws.  The controller models
Fc tanh(v/v_s) (Remark 4).  The true plant's default is Simscape's
Translational Friction law ("stribeck"): a breakaway peak F_brk at v_brk,
Coulomb friction Fc regularized over v_brk/10, smooth everywhere, so an
error-controlled integrator follows it through velocity reversals.  Fc sgn(v)
("coulomb") is kept for the fixed-step RK4 engine, where the jump at v = 0
costs one step's accuracy; an adaptive solver would chatter there.
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from .params import PlantParams

__all__ = ["friction", "load_flow", "load_flow_gain", "plant_rhs", "plant_rhs_full", "FrictionModel",
           "FRICTION_MODELS"]

FrictionModel = Literal["stribeck", "coulomb", "tanh"]
FRICTION_MODELS = ("stribeck", "coulomb", "tanh")
"""The friction laws of :func:`friction`; "coulomb" is discontinuous (fixed-step engine only)."""

_SQRT_2E = float(np.sqrt(2.0 * np.e))


def friction(v: ArrayLike, p: PlantParams, model: FrictionModel = "stribeck") -> Array:
    """Friction force [N] at velocity v [m/s], viscous part b v excluded (the plant adds it).

    * "stribeck" (the true plant's default; Simscape Translational Friction):
      sqrt(2e) (F_brk - Fc) exp(-(v/v_St)^2) v/v_St + Fc tanh(v/v_Coul), with
      v_St = sqrt(2) v_brk and v_Coul = v_brk/10: the force peaks at F_brk
      near v = v_brk and falls to Fc beyond (the Stribeck hump).
    * "coulomb": Fc sgn(v).
    * "tanh": Fc tanh(v/v_s), the controller's model (Remark 4).
    """
    if model == "stribeck":
        v_st = np.sqrt(2.0) * p.v_brk
        hump = _SQRT_2E * (p.F_brk - p.Fc) * jnp.exp(-((v / v_st) ** 2)) * (v / v_st)
        return hump + p.Fc * jnp.tanh(v / (0.1 * p.v_brk))
    if model == "coulomb":
        return p.Fc * jnp.sign(v)
    if model == "tanh":
        return p.Fc * jnp.tanh(v / p.v_s)
    raise ValueError(f"friction model must be one of {FRICTION_MODELS}, got {model!r}")


MIN_DROP_FRACTION = 1e-6
"""The controller floors the orifice's pressure drop at this fraction of P_s (it divides by g3)."""
PRESSURE_LIMIT_FRACTION = 1.0 - MIN_DROP_FRACTION
"""|P_L| / P_s from which a run is flagged PRESSURE_LIMIT: there (3) ends and the floor takes over."""


def load_flow_gain(P_L: ArrayLike, x_v: ArrayLike, p: PlantParams, min_drop: ArrayLike = 0.0) -> Array:
    """g3(x3, x4) = kq sqrt(Ps - sgn(x_v) P_L) [m^2/s], the static valve gain of (7).

    The pressure drop is clipped at ``min_drop`` [Pa] (0 for the plant:
    no flow is forced across a port whose pressure exceeds supply, and the
    simulator flags it; a small positive floor for the controller, which
    divides by g3).
    """
    drop = jnp.maximum(p.Ps - jnp.sign(x_v) * P_L, min_drop)
    # a drop clipped at 0 gives a gain flat in P_L: sqrt's infinite slope at 0 times the clip's zero
    # tangent would be NaN, and would poison the gradient of any run that reaches the force limit
    open_ = drop > 0
    return p.kq * jnp.where(open_, jnp.sqrt(jnp.where(open_, drop, 1.0)), 0.0)


def load_flow(P_L: ArrayLike, x_v: ArrayLike, p: PlantParams, min_drop: ArrayLike = 0.0) -> Array:
    """Q_L = g3(P_L, x_v) x_v [m^3/s], eq. (3)."""
    return load_flow_gain(P_L, x_v, p, min_drop) * x_v


def _mechanics(x: ArrayLike, p: PlantParams, d: ArrayLike, friction_model: FrictionModel) -> tuple[Array, Array, Array]:
    v, P_L, x_v = x[1], x[2], x[3]
    dx_L = v
    dv = load_acceleration(p.A * P_L, v, p, d, friction_model)
    dP_L = p.theta3 * (-p.A * v - p.Ctm * P_L + load_flow(P_L, x_v, p))
    return dx_L, dv, dP_L


def load_acceleration(force: ArrayLike, v: ArrayLike, p: PlantParams, d: ArrayLike, friction_model: FrictionModel) -> Array:
    """dv/dt [m/s^2] of the load under the hydraulic force [N], viscous damping, friction and d."""
    return (force - p.b * v - friction(v, p, friction_model)) / p.m + d


def valve_rhs(xv: ArrayLike, u: ArrayLike, p: PlantParams) -> Array:
    """d/dt of the spool state: (1,) x_v of the reduced valve (5), or (3,) (x_v, x_v', x_v'') of the full (4)."""
    if xv.shape[0] == 1:
        return ((-xv[0] + p.K * u) / p.tau)[None]
    x_v, x_v1, x_v2 = xv[0], xv[1], xv[2]
    x_v3 = p.valve_b0 * u - p.valve_a2 * x_v2 - p.valve_a1 * x_v1 - p.valve_a0 * x_v
    return jnp.stack([x_v1, x_v2, x_v3])


def plant_rhs(x: ArrayLike, u: ArrayLike, p: PlantParams, d: ArrayLike = 0.0,
              friction_model: FrictionModel = "stribeck") -> Array:
    """Time derivative of the reduced-valve plant (6).

    Args:
      x: (4,) state (x_L, v, P_L, x_v).
      u: valve current [A], scalar.
      p: true plant parameters.
      d: disturbance acceleration [m/s^2] added to dv (the paper's d(t, x1, x2)).
      friction_model: "stribeck" (true plant, default), "coulomb" or "tanh" (:func:`friction`).
    Returns:
      (4,) dx/dt.
    """
    dx_L, dv, dP_L = _mechanics(x, p, d, friction_model)
    return jnp.concatenate([jnp.stack([dx_L, dv, dP_L]), valve_rhs(x[3:], u, p)])


def plant_rhs_full(x: ArrayLike, u: ArrayLike, p: PlantParams, d: ArrayLike = 0.0,
                   friction_model: FrictionModel = "stribeck") -> Array:
    """Time derivative of the plant with the full third-order servovalve (4).

    Args:
      x: (6,) state (x_L, v, P_L, x_v, x_v', x_v'').
      u, p, d, friction_model: as :func:`plant_rhs`.
    Returns:
      (6,) dx/dt.
    """
    dx_L, dv, dP_L = _mechanics(x, p, d, friction_model)
    return jnp.concatenate([jnp.stack([dx_L, dv, dP_L]), valve_rhs(x[3:], u, p)])
