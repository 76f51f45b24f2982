"""The two-chamber cylinder: a higher-fidelity true plant (Merritt; Jelali & Kroll).

The paper's model (6) describes the actuator by its load pressure alone, with
the orifice law (3), which holds only while |P_L| < P_s.  This module keeps
both chamber pressures and each valve port's signed flow, so that pressures
stay physical by construction:

* chamber volumes V1 = V1_0 + A x_L and V2 = V2_0 - alpha A x_L (alpha =
  A2/A1: 1 for the paper's double rod, else a single-rod cylinder);
* dP_i/dt = beta(P_i)/V_i (Q_i -+ A_i v -+ C_in (P1 - P2) - C_ext (P_i - p_atm));
* a critical-centre four-way valve: x_v > 0 opens supply -> 1 and 2 -> return,
  x_v < 0 supply -> 2 and 1 -> return; each port passes the turbulent orifice
  flow k x sgn(dP) sqrt(|dP|), made C-infinity near dP = 0 by Simscape's
  laminar transition, k x dP / (dP^2 + p_cr^2)^(1/4).  A chamber above supply
  pushes oil back into the supply line: the flow reverses, it is not clipped;
* the spool's stroke saturates the port openings at x_v_max (the spool's own
  dynamics are the reduced (5) or full (4) valve of :mod:`ehs_jax.plant`);
* an isothermal mixture of oil and entrained air: the effective bulk modulus
  falls to ~P near vacuum, so a chamber's pressure approaches 0 but does not
  cross it (:func:`bulk_modulus`; a pure liquid, air_fraction = 0, takes tension).

Pressures here are **absolute** [Pa]; P_s (:attr:`PlantParams.Ps`) is read as
the absolute supply pressure.  The load pressure is the net hydraulic force
over A1, P_L = P1 - alpha P2 - (1 - alpha) p_atm (ambient acts on a single
rod's end).  The plant takes m, A (= A1), b, friction, the liquid's bulk
modulus beta_e, kq (k = sqrt(2) kq per port), Ps and the valve from
:class:`~ehs_jax.PlantParams`; Vt and Ctm, the reduced model's lumped values,
are replaced by V1_0, V2_0, C_in and C_ext.

The reduction: with alpha = 1, a centred piston, V1_0 = V2_0 = Vt/2, no air,
P1 + P2 = P_s + P_r and |P_L| < P_s - P_r, P_L follows the paper's (6)-(3)
with kq = k / sqrt(2), P_s - P_r in place of P_s, and Ctm = C_in + C_ext/2
(up to the laminar transition's relative (p_cr / dP)^2 / 4).
"""

from __future__ import annotations


import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from . import _validation as v
from .params import PlantParams, _pytree
from .plant import FrictionModel, load_acceleration, valve_rhs

__all__ = ["CylinderParams", "plant_rhs_two_chamber", "bulk_modulus", "orifice_flow", "port_flows",
           "chamber_volumes", "load_pressure", "chamber_pressures", "natural_frequency", "check_cylinder",
           "specific_volume"]

@_pytree
class CylinderParams:
    """The two-chamber cylinder's own parameters (SI; pressures absolute).

    Fields:
      alpha: area ratio A2/A1 (1: double rod, the paper's; < 1: single rod,
        rod in chamber 2).
      V1_0, V2_0 [m^3]: chamber 1 and 2 volumes, lines included, at x_L = 0.
      stroke [m]: the piston's half-travel, |x_L| <= stroke; neither chamber
        may empty over it (checked against A by :func:`check_cylinder`).
      C_in [m^3/(s Pa)]: internal (cross-piston) leakage, chamber 1 -> 2.
      C_ext [m^3/(s Pa)]: external leakage of each chamber to ambient.
      P_r [Pa]: return (tank) pressure, absolute.
      p_atm [Pa]: ambient pressure, where air_fraction is given.
      air_fraction: entrained air's volume fraction at p_atm (0: pure liquid,
        constant bulk modulus, pressures unbounded below).
      dp_laminar [Pa]: the orifices' laminar-turbulent transition pressure p_cr.
      x_v_max [m]: spool stroke; the port openings saturate at +-x_v_max.
    Any field may carry leading batch axes (one value per case).

    Defaults: a laboratory actuator matching the design notes' set (A = 2e-4
    m^2, Vt = 2e-4 m^3 split evenly, Ctm = C_in + C_ext/2 = 5e-12), a
    +-0.1 m stroke (0.2 m swept, 2e-5 m^3 per side), a 0.2 MPa return line,
    Simscape's default entrained-air ratio 0.005, and a 1 mm spool stroke
    (the valve's gain K = 0.0324 m/A opens it fully at 31 mA, just above the
    30 mA current limit).  docs/two_chamber.md gives the reasons.
    """

    alpha: ArrayLike = 1.0
    V1_0: ArrayLike = 1e-4
    V2_0: ArrayLike = 1e-4
    stroke: ArrayLike = 0.1
    C_in: ArrayLike = 4e-12
    C_ext: ArrayLike = 2e-12
    P_r: ArrayLike = 2e5
    p_atm: ArrayLike = 101325.0
    air_fraction: ArrayLike = 0.005
    dp_laminar: ArrayLike = 1e4
    x_v_max: ArrayLike = 1e-3

    def __post_init__(self):
        for name in ("alpha", "V1_0", "V2_0", "stroke", "p_atm", "dp_laminar", "x_v_max"):
            v.positive(f"CylinderParams.{name}", getattr(self, name))
        for name in ("C_in", "C_ext", "P_r"):
            v.nonnegative(f"CylinderParams.{name}", getattr(self, name))
        v.check("CylinderParams.air_fraction", self.air_fraction, lambda a: (a >= 0) & (a < 1), "in [0, 1)")


def check_cylinder(cyl: CylinderParams, p: PlantParams) -> None:
    """ValueError unless the cylinder fits the plant: no chamber empties over the stroke, P_r < P_s.

    Checks concrete values only (batched fields: every case); traced values pass.
    """
    if not isinstance(cyl, CylinderParams):
        raise ValueError(f"cylinder must be an ehs_jax.CylinderParams, got {type(cyl).__name__}")
    A, stroke, alpha = v.concrete(p.A), v.concrete(cyl.stroke), v.concrete(cyl.alpha)
    for name, V0, area in (("V1_0", v.concrete(cyl.V1_0), A), ("V2_0", v.concrete(cyl.V2_0),
                                                               None if A is None or alpha is None else alpha * A)):
        if V0 is None or area is None or stroke is None:
            continue
        if not np.all(V0 > area * stroke):
            raise ValueError(f"CylinderParams.{name} = {np.min(V0):.4g} m^3 empties over the stroke: the piston "
                             f"sweeps {np.max(area * stroke):.4g} m^3 from the centre to an end "
                             f"(A{'2' if name == 'V2_0' else '1'} x stroke); enlarge {name} or shorten the stroke")
    Ps, Pr = v.concrete(p.Ps), v.concrete(cyl.P_r)
    if Ps is not None and Pr is not None and not np.all(Pr < Ps):
        raise ValueError(f"CylinderParams.P_r = {np.max(Pr):.4g} Pa must be below the supply Ps = {np.min(Ps):.4g} Pa")


def chamber_volumes(x_L: ArrayLike, p: PlantParams, cyl: CylinderParams) -> tuple[Array, Array]:
    """(V1, V2) [m^3] at piston position x_L [m]."""
    return cyl.V1_0 + p.A * x_L, cyl.V2_0 - cyl.alpha * p.A * x_L


def specific_volume(P: ArrayLike, p: PlantParams, cyl: CylinderParams) -> Array:
    """Volume of the oil-air mixture per unit of its volume at p_atm, at absolute pressure P [Pa].

    Liquid of constant bulk modulus beta_e, (1 - a) exp(-(P - p_atm)/beta_e),
    plus isothermal air, a p_atm / P (a = air_fraction).  The mass in a chamber,
    V_i / specific_volume(P_i), is what the plant conserves with the ports shut.
    """
    a = cyl.air_fraction
    return (1.0 - a) * jnp.exp(-(P - cyl.p_atm) / p.beta_e) + a * cyl.p_atm / P


def bulk_modulus(P: ArrayLike, p: PlantParams, cyl: CylinderParams) -> Array:
    """Effective bulk modulus [Pa] of the oil-air mixture at absolute pressure P [Pa].

    beta = -v / (dv/dP) of :func:`specific_volume`:
    beta_e (P^2 + c E P) / (P^2 + c E beta_e), c = a p_atm / (1 - a),
    E = exp((P - p_atm)/beta_e).  It is beta_e with no air (at any P: a pure
    liquid takes tension), and with air it falls to ~P near vacuum and to 0
    at P <= 0, so dP/dt ~ P: a chamber's pressure decays towards 0 and does
    not cross it.
    """
    a = cyl.air_fraction
    cE = a * cyl.p_atm / (1.0 - a) * jnp.exp((P - cyl.p_atm) / p.beta_e)
    P = jnp.where(cE > 0, jnp.maximum(P, 0.0), P)
    num, den = P * P + cE * P, P * P + cE * p.beta_e
    positive = den > 0
    return p.beta_e * jnp.where(positive, num / jnp.where(positive, den, 1.0), 1.0)


def orifice_flow(opening: ArrayLike, dp: ArrayLike, k: ArrayLike, dp_laminar: ArrayLike) -> Array:
    """Flow [m^3/s] through a port of opening [m] under pressure drop dp [Pa], signed like dp.

    k opening dp / (dp^2 + p_cr^2)^(1/4): the turbulent k x sgn(dp) sqrt|dp|
    for |dp| >> p_cr (relative error (p_cr/dp)^2 / 4), linear (laminar)
    through dp = 0, smooth everywhere (Simscape's orifice).
    """
    return k * opening * dp / (dp * dp + dp_laminar * dp_laminar) ** 0.25


def port_flows(P1: ArrayLike, P2: ArrayLike, x_v: ArrayLike, p: PlantParams, cyl: CylinderParams) -> tuple[Array, Array]:
    """(Q1, Q2) [m^3/s]: the valve's flows into chambers 1 and 2 at spool position x_v [m]."""
    k = np.sqrt(2.0) * p.kq
    x = jnp.clip(x_v, -cyl.x_v_max, cyl.x_v_max)
    pos, neg = jnp.maximum(x, 0.0), jnp.maximum(-x, 0.0)
    flow = lambda opening, dp: orifice_flow(opening, dp, k, cyl.dp_laminar)  # noqa: E731
    Q1 = flow(pos, p.Ps - P1) - flow(neg, P1 - cyl.P_r)
    Q2 = flow(neg, p.Ps - P2) - flow(pos, P2 - cyl.P_r)
    return Q1, Q2


def load_pressure(P1: ArrayLike, P2: ArrayLike, cyl: CylinderParams) -> Array:
    """P_L = (A1 P1 - A2 P2 - (A1 - A2) p_atm) / A1 [Pa]: the net hydraulic force over A."""
    return P1 - cyl.alpha * P2 - (1.0 - cyl.alpha) * cyl.p_atm


def chamber_pressures(P_L: ArrayLike, p: PlantParams, cyl: CylinderParams) -> tuple[Array, Array]:
    """(P1, P2) [Pa] of load pressure P_L at the valve's null: the flows of a slowly moving piston balance.

    Both ports pass A_i v at the same opening: P2 - P_r = alpha^2 (P_s - P1)
    (for alpha = 1: P1 + P2 = P_s + P_r), with load_pressure(P1, P2) = P_L.
    """
    a = cyl.alpha
    net = P_L + (1.0 - a) * cyl.p_atm
    P1 = (net + a * cyl.P_r + a ** 3 * p.Ps) / (1.0 + a ** 3)
    return P1, (P1 - net) / a


def natural_frequency(x: ArrayLike, p: PlantParams, cyl: CylinderParams) -> Array:
    """Hydraulic natural frequency omega_h [rad/s] at state x (x_L, v, P1, P2, ...), ports shut.

    omega_h^2 = (A^2/m) (beta(P1)/V1 + alpha^2 beta(P2)/V2); at the centre of a
    double rod without air it is the paper's sqrt(4 beta_e A^2 / (m Vt)), and
    it grows as the piston moves off-centre.
    """
    V1, V2 = chamber_volumes(x[0], p, cyl)
    stiff = bulk_modulus(x[2], p, cyl) / V1 + cyl.alpha ** 2 * bulk_modulus(x[3], p, cyl) / V2
    return jnp.sqrt(p.A ** 2 / p.m * stiff)


def _chambers(x: ArrayLike, p: PlantParams, cyl: CylinderParams, d: ArrayLike,
              friction_model: FrictionModel) -> tuple[Array, Array, Array, Array]:
    x_L, vel, P1, P2, x_v = x[0], x[1], x[2], x[3], x[4]
    dv = load_acceleration(p.A * load_pressure(P1, P2, cyl), vel, p, d, friction_model)
    V1, V2 = chamber_volumes(x_L, p, cyl)
    Q1, Q2 = port_flows(P1, P2, x_v, p, cyl)
    leak = cyl.C_in * (P1 - P2)
    ambient = cyl.p_atm  # external leakage flows to ambient
    net1 = Q1 - p.A * vel - leak - cyl.C_ext * (P1 - ambient)
    net2 = Q2 + cyl.alpha * p.A * vel + leak - cyl.C_ext * (P2 - ambient)
    return vel, dv, _compress(P1, net1, p, cyl) / V1, _compress(P2, net2, p, cyl) / V2


def _compress(P: ArrayLike, net_flow: ArrayLike, p: PlantParams, cyl: CylinderParams) -> Array:
    """beta(P) net_flow [Pa m^3/s]: a chamber's pressure rise times its volume.

    With air, P > 0 along exact solutions; a trial step of a solver can still
    overshoot below 0, where beta(P) = 0 would freeze the pressure there.  So
    below 0 an inflow sees beta(|P|) and brings P back, while an outflow sees 0.
    For P > 0 this is beta(P) net_flow itself.
    """
    back = (P < 0) & (net_flow > 0)
    return bulk_modulus(jnp.where(back, -P, P), p, cyl) * net_flow


def plant_rhs_two_chamber(x: ArrayLike, u: ArrayLike, p: PlantParams, cyl: CylinderParams, d: ArrayLike = 0.0, *,
                          friction_model: FrictionModel = "stribeck") -> Array:
    """Time derivative of the two-chamber plant.

    Args:
      x: (7,) state (x_L [m], v [m/s], P1 [Pa], P2 [Pa], x_v [m], x_v' [m/s],
        x_v'' [m/s^2]) with the full third-order valve (4), or (5,)
        (x_L, v, P1, P2, x_v) with the reduced first-order valve (5).
        Pressures absolute.
      u: valve current [A], scalar.
      p: the plant's :class:`~ehs_jax.PlantParams` (mass, area, friction,
        liquid bulk modulus, kq, Ps, valve).  cyl: :class:`CylinderParams`.
      d: disturbance acceleration [m/s^2] added to dv.
      friction_model: as :func:`ehs_jax.plant_rhs`.
    Returns:
      dx/dt, the shape of x.
    """
    n = x.shape[0]
    if n not in (5, 7):
        raise ValueError(f"the two-chamber state is (x_L, v, P1, P2, x_v[, x_v', x_v'']): shape (5,) or (7,), "
                         f"got {x.shape}")
    return jnp.concatenate([jnp.stack(_chambers(x, p, cyl, d, friction_model)), valve_rhs(x[4:], u, p)])
