"""An independent closed-loop oracle: the whole simulated loop in NumPy/SciPy (test-only).

``ehs_jax.simulate`` integrates the closed loop -- true plant, control law,
trajectory-initialization filter, integral state, adaptation, sampled-data
control with a clip -- with diffrax and reports metrics integrated as
quadrature states of its ODE.  This module computes the same run a second
way.  It imports nothing of ``ehs_jax``: parameter *values* arrive as plain
dicts of floats, and every *equation* is transcribed again from the
documentation (the paper ``/work/shared/seed-paper.txt``, the design notes
``/work/shared/design-notes.md`` and the docstrings of the plant, cylinder,
PID, trajectory, loop, metrics and solution modules):

* the control law of the ARC family is the SymPy derivation of
  ``tests/symbolic_law.py`` (eq. (9)-(47) with the design notes'
  corrections, every partial by ``sympy.diff``), re-lambdified here with
  sgn(x_v) as a free argument (see "Valve reversals" below); the variants
  are the documented weights (adaptation, theory_robust, practical_robust):
  ARC (1, 1, 0), DRC (0, 1, 0), AC (1, 0, 0), nominal (0, 0, 0),
  ARC-practical (1, 0, 1);
* PID: u = -(kp e + ki xi + kd e') + kff x_Ld' on the raw reference;
* the paper's plant (6) with the load flow (3) (pressure drop clipped at 0),
  the reduced valve (5) or the full third-order valve (4); the true friction
  "stribeck" (Simscape: sqrt(2e)(F_brk - Fc) exp(-(v/v_St)^2) v/v_St +
  Fc tanh(v/v_Coul), v_St = sqrt(2) v_brk, v_Coul = v_brk/10) or "tanh";
* the two-chamber cylinder (Merritt; Jelali & Kroll): V1 = V1_0 + A x_L,
  V2 = V2_0 - alpha A x_L, P_i' = beta(P_i)/V_i (net flow), a critical-centre
  valve whose ports pass k x dP/(dP^2 + p_cr^2)^(1/4), k = sqrt(2) kq,
  internal leakage C_in (P1 - P2), external leakage C_ext (P_i - p_atm) to
  ambient, and the oil-air bulk modulus beta = -v/(dv/dP) of the specific
  volume v(P) = (1 - a) exp(-(P - p_atm)/beta_e) + a p_atm/P; the controller
  measures P_L = P1 - alpha P2 - (1 - alpha) p_atm, and a 4-vector x0
  starts the chambers at the valve's null, P2 - P_r = alpha^2 (P_s - P1);
* trajectory initialization (52)-(53) with G_d(s) = (s + p)^4, in closed
  form: the planning error e_d = x1d - x_Ld is e^(-p t) times a cubic fixed
  by Lemma 4's e_d(0) (the design notes' reading: x1d''(0) = x2_hat'(0),
  x1d'''(0) = theta1_pi(0) [A x3_hat'(0) - (b + dF/dv(0)) x2_hat'(0)]);
* continuous control: xi' = x_L - x1d, theta_hat' = the law's rate (47);
  sampled-data control (ZOH at control_dt): the law at the instants k Ts,
  u = clip(u_law, +-u_max) held while the plant is integrated over the
  interval, then xi += Ts e1 and theta_hat += Ts theta_hat' (forward Euler)
  and e_d exact (here: the closed form at t_k);
* metrics: rms_e = sqrt(int_{t_settle}^{T} e^2 dt / (T - t_settle)) with
  e = x_L - x_Ld (t_settle default T/2), max_u = max |u applied| (continuous:
  over the whole trajectory, t = 0 included, sampled at every step end and
  refined by bounded Brent on the dense output near the peaks; sampled:
  over the control instants k = 0..N -- the docstrings say "the control
  instants"; ehs_jax's engine also counts the law's current at t_final,
  which is never held, and ``max_u_applied`` leaves that instant out), the
  final theta_hat and the final physical state.

Numerics, also independent of ehs_jax's: SciPy's DOP853 (rtol ~1e-11) on
the *physical* coordinates (x_v, not ehs_jax's Q_L coordinate).  Valve
reversals: the law's g3 = kq sqrt(Ps - sgn(x_v) P_L) and the paper's load
flow jump or kink where x_v changes sign, and the two-chamber ports kink
there.  The oracle integrates between sign changes of x_v with the sign held
fixed (the analytic continuation of each side, so every right-hand side is
smooth on its segment), and a terminal event at x_v = 0 restarts the
integration on the other side.  rms_e is a Gauss-Legendre quadrature of e^2
on each step of the dense output.

What it does not model (an accepted step there raises; a rejected trial stage
there returns NaN, which makes DOP853 shrink the step): the spool's stroke
saturation of the two-chamber ports (|x_v| must stay below x_v_max), the
paper plant's pressure drop reaching zero, a chamber pressure at or below
zero.  Nor measurement noise, beta_e drift, or Coulomb (sgn) friction.
A continuous-time clip is allowed but its kinks are left to the error
control.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import sympy as sp
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar

import symbolic_law as sl

__all__ = ["VARIANTS", "OracleResult", "Sinusoid", "SinusoidalDisturbance", "branch_law", "run_oracle"]

VARIANTS = {"arc": (1.0, 1.0, 0.0), "drc": (0.0, 1.0, 0.0), "ac": (1.0, 0.0, 0.0), "nominal": (0.0, 0.0, 0.0),
            "arc-practical": (1.0, 0.0, 1.0)}
"""(adaptation, theory_robust, practical_robust) of each variant of the ARC law (the design notes, ARCConfig's doc)."""

_SQRT_2E = math.sqrt(2.0 * math.e)
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(8)


# ----------------------------------------------------------------------------- reference, disturbance

@dataclass(frozen=True)
class Sinusoid:
    """x_Ld = offset + amplitude sin(2 pi freq_hz t + phase) and its first four derivatives."""

    amplitude: float = 0.05
    freq_hz: float = 1.0
    phase: float = 0.0
    offset: float = 0.0

    def __call__(self, t: float) -> np.ndarray:
        w = 2.0 * math.pi * self.freq_hz
        s, c = math.sin(w * t + self.phase), math.cos(w * t + self.phase)
        a = self.amplitude
        return np.array([self.offset + a * s, a * w * c, -a * w ** 2 * s, -a * w ** 3 * c, a * w ** 4 * s])

    def position(self, t: np.ndarray) -> np.ndarray:
        return self.offset + self.amplitude * np.sin(2.0 * math.pi * self.freq_hz * np.asarray(t) + self.phase)


@dataclass(frozen=True)
class SinusoidalDisturbance:
    """d = offset + amplitude sin(omega t + phase) [m/s^2] (offset is d_n)."""

    offset: float = 0.0
    amplitude: float = 0.0
    omega: float = 7.0
    phase: float = 0.0

    def __call__(self, t: float, x) -> float:
        return self.offset + self.amplitude * math.sin(self.omega * t + self.phase)


# ----------------------------------------------------------------------------- the control law

class _BranchLaw:
    """The symbolic ARC law with sgn(x_v) a free argument: f(x, xi, theta_hat, r, sgn, params) -> (u, theta_hat')."""

    def __init__(self):
        states, th, r, pis, P, outputs = sl._derive()
        x4 = states[3]
        self.sgn = sp.Symbol("sgn_xv", real=True)
        pi_syms = [[sp.Symbol(f"pi{i + 1}_{k}", real=True) for k in range(sl.PI_ORDER + 1)] for i in range(3)]
        mapping = {}
        for i in range(3):
            applied = pis[i](th[i])
            mapping[applied] = pi_syms[i][0]
            for k in range(1, sl.PI_ORDER + 1):
                mapping[sp.Derivative(applied, (th[i], k))] = pi_syms[i][k]
        names = ("u", "thd1", "thd2", "thd3")
        exprs = []
        for n in names:
            e = outputs[n].xreplace(mapping).xreplace({sp.sign(x4): self.sgn})
            assert not (e.free_symbols & set(th)) and not e.atoms(sp.Derivative) and not e.atoms(sp.sign), n
            exprs.append(e)
        args = list(states) + list(r) + [s for row in pi_syms for s in row] + [self.sgn] + [P[n] for n in sl.PARAM_NAMES]
        self._law = sp.lambdify(args, exprs, modules="math", cse=True)

        (t, lo, hi, eps), pi = sl._projection_piecewise()
        derivs = [pi]
        for _ in range(sl.PI_ORDER):
            derivs.append(sp.diff(derivs[-1], t))
        derivs = [sl._factored_bands(d, t, lo, hi, eps) for d in derivs]
        self._projection = sp.lambdify((t, lo, hi, eps), derivs, modules="math")

    def bind(self, params: dict) -> Callable:
        p = [float(params[n]) for n in sl.PARAM_NAMES]
        bounds = [(float(params[f"theta{i + 1}min"]), float(params[f"theta{i + 1}max"]),
                   float(params[f"eps_theta{i + 1}"])) for i in range(3)]
        law, proj = self._law, self._projection

        def f(x, xi, theta_hat, r, sgn):
            pis = []
            for i in range(3):
                pis += proj(float(theta_hat[i]), *bounds[i])
            try:
                u, t1, t2, t3 = law(float(x[0]), float(x[1]), float(x[2]), float(x[3]), float(xi),
                                    *(float(v) for v in r), *pis, float(sgn), *p)
            except (ValueError, OverflowError, ZeroDivisionError):
                # a rejected trial stage far off (the cse'd law takes sqrt of the drop before its floor):
                # NaN makes the integrator reject the step and shrink it
                return math.nan, (math.nan, math.nan, math.nan)
            return u, (t1, t2, t3)

        return f

    def projection(self, theta_hat, params: dict) -> list:
        """pi_i(theta_hat_i), i = 1..3."""
        return [self._projection(float(theta_hat[i]), float(params[f"theta{i + 1}min"]),
                                 float(params[f"theta{i + 1}max"]), float(params[f"eps_theta{i + 1}"]))[0]
                for i in range(3)]


@functools.cache
def branch_law() -> _BranchLaw:
    """Derive and compile the law once per process (a few seconds)."""
    return _BranchLaw()


def law_params(model: dict, gains: dict, bounds: dict, variant: tuple) -> dict:
    """The symbolic law's parameter dict (keys sl.PARAM_NAMES) from plain dicts of values."""
    out = {n: float(model[n]) for n in ("A", "b", "Fc", "v_s", "Ctm", "kq", "Ps", "tau", "K")}
    out["min_drop"] = sl.MIN_DROP_FRACTION * out["Ps"]
    for n in ("kp", "kI", "k2", "k3", "k4", "w2", "w3", "w4", "eps2", "eps3", "eps4", "k2s", "k3s", "k4s"):
        out[n] = float(gains[n])
    for i in range(3):
        out[f"gamma{i + 1}"] = float(np.asarray(gains["gamma"], float)[i])
        out[f"theta{i + 1}min"] = float(np.asarray(bounds["theta_min"], float)[i])
        out[f"theta{i + 1}max"] = float(np.asarray(bounds["theta_max"], float)[i])
        out[f"eps_theta{i + 1}"] = float(np.asarray(bounds["eps_theta"], float)[i])
    out["delta_d"] = float(bounds["delta_d"])
    out["adaptation"], out["theory_robust"], out["practical_robust"] = (float(v) for v in variant)
    return out


# ----------------------------------------------------------------------------- trajectory initialization

class _PlanningError:
    """e_d(t) = x1d - x_Ld and its derivatives 0..4 for G_d(s) = (s + p)^4: e^(-p t) P(t), P cubic."""

    def __init__(self, ed0, pole: float):
        self.p = float(pole)
        # y^(k)(0) = sum_j C(k, j) (-p)^(k-j) P^(j)(0): solve for P^(j)(0), then P's coefficients
        P_derivs = []
        for k in range(4):
            acc = float(ed0[k])
            for j in range(k):
                acc -= math.comb(k, j) * (-self.p) ** (k - j) * P_derivs[j]
            P_derivs.append(acc)
        poly = np.polynomial.Polynomial([P_derivs[j] / math.factorial(j) for j in range(4)])
        # y^(k) = e^(-p t) (D^k P), D P = P' - p P
        self.polys = [poly]
        for _ in range(4):
            q = self.polys[-1]
            self.polys.append(q.deriv() - self.p * q)

    def __call__(self, t: float) -> np.ndarray:
        decay = math.exp(-self.p * t)
        return np.array([decay * q(t) for q in self.polys])


# ----------------------------------------------------------------------------- plants

def friction(v: float, p: dict, model: str) -> float:
    """Friction force [N] without the viscous part."""
    if model == "stribeck":
        v_st = math.sqrt(2.0) * p["v_brk"]
        return (_SQRT_2E * (p["F_brk"] - p["Fc"]) * math.exp(-(v / v_st) ** 2) * (v / v_st)
                + p["Fc"] * math.tanh(v / (p["v_brk"] / 10.0)))
    if model == "tanh":
        return p["Fc"] * math.tanh(v / p["v_s"])
    raise ValueError(f"friction model {model!r} is not modelled by the oracle (discontinuous or unknown)")


def _air_bulk_modulus(P: float, beta_e: float, a: float, p_atm: float) -> float:
    """beta = -v / (dv/dP) of v(P) = (1 - a) exp(-(P - p_atm)/beta_e) + a p_atm / P."""
    liquid = (1.0 - a) * math.exp(-(P - p_atm) / beta_e)
    v = liquid + a * p_atm / P
    dv = -liquid / beta_e - a * p_atm / P ** 2
    return -v / dv


class _Plant:
    """The true plant's right-hand side on one valve-sign branch, and its measurement."""

    def __init__(self, p: dict, valve: str, cylinder: dict | None, friction_model: str, disturbance):
        self.p, self.valve, self.cyl, self.friction_model = p, valve, cylinder, friction_model
        self.d = disturbance if disturbance is not None else (lambda t, x: 0.0)
        self.two_chamber = cylinder is not None
        self.ixv = 4 if self.two_chamber else 3
        self.nx = (4 if valve == "reduced" else 6) + self.two_chamber
        self.theta3 = 4.0 * p["beta_e"] / p["Vt"]

    def load_pressure(self, x) -> float:
        if not self.two_chamber:
            return x[2]
        c = self.cyl
        return x[2] - c["alpha"] * x[3] - (1.0 - c["alpha"]) * c["p_atm"]

    def measured(self, x) -> tuple:
        return x[0], x[1], self.load_pressure(x), x[self.ixv]

    def physical_x0(self, x0) -> np.ndarray:
        """The full physical state from (4,) (x_L, v, P_L, x_v) or from the whole state."""
        x0 = np.asarray(x0, float)
        if x0.shape[0] == self.nx:
            return x0.copy()
        x_L, v, P_L, x_v = x0
        head = [x_L, v]
        if self.two_chamber:
            c, a = self.cyl, self.cyl["alpha"]
            # P2 - P_r = a^2 (P_s - P1) and P_L = P1 - a P2 - (1 - a) p_atm, solved for P1
            P1 = (P_L + a * c["P_r"] + a ** 3 * self.p["Ps"] + (1.0 - a) * c["p_atm"]) / (1.0 + a ** 3)
            head += [P1, c["P_r"] + a ** 2 * (self.p["Ps"] - P1)]
        else:
            head += [P_L]
        return np.array(head + [x_v] + ([0.0, 0.0] if self.valve == "full" else []))

    def check(self, xs: np.ndarray, sgn: float) -> None:
        """Raise unless the states xs (nx, n) lie where the oracle's plant model holds."""
        if not np.all(np.isfinite(xs)):
            raise RuntimeError("the oracle's integration left the finite numbers")
        if not self.two_chamber:
            if not np.all(self.p["Ps"] - sgn * xs[2] > 0.0):
                raise NotImplementedError("the oracle does not model the pressure limit |P_L| >= Ps")
            return
        if not np.all(np.abs(xs[4]) < self.cyl["x_v_max"]):
            raise NotImplementedError("the oracle does not model the spool's stroke saturation")
        if not np.all((xs[2] > 0.0) & (xs[3] > 0.0)):
            raise NotImplementedError("the oracle does not model chamber pressures at or below 0")

    def _valve(self, xv, u) -> list:
        p = self.p
        if self.valve == "reduced":
            return [(-xv[0] + p["K"] * u) / p["tau"]]
        return [xv[1], xv[2], p["valve_b0"] * u - p["valve_a2"] * xv[2] - p["valve_a1"] * xv[1]
                - p["valve_a0"] * xv[0]]

    def rhs(self, t: float, x, u: float, sgn: float) -> list:
        """dx/dt with sgn(x_v) taken as sgn (the branch's continuation)."""
        p = self.p
        v = x[1]
        P_L = self.load_pressure(x)
        dv = (p["A"] * P_L - p["b"] * v - friction(v, p, self.friction_model)) / p["m"] + self.d(t, x)
        if not self.two_chamber:
            drop = p["Ps"] - sgn * P_L
            if not drop > 0.0:  # a trial stage past the model's range: rejected (accepted states are checked)
                return [math.nan] * self.nx
            Q_L = p["kq"] * math.sqrt(drop) * x[3]
            dP = [self.theta3 * (-p["A"] * v - p["Ctm"] * P_L + Q_L)]
        else:
            dP = self._chambers(x, v, sgn)
        return [v, dv, *dP, *self._valve(x[self.ixv:], u)]

    def _chambers(self, x, v, sgn) -> list:
        p, c = self.p, self.cyl
        x_L, P1, P2, x_v = x[0], x[2], x[3], x[4]
        if not (abs(x_v) < c["x_v_max"] and P1 > 0.0 and P2 > 0.0):  # a trial stage past the model's range
            return [math.nan, math.nan]
        k = math.sqrt(2.0) * p["kq"]
        pcr2 = c["dp_laminar"] ** 2
        flow = lambda opening, dp: k * opening * dp / (dp * dp + pcr2) ** 0.25  # noqa: E731
        # on the branch sgn: the opening x_v feeds supply -> 1, 2 -> return (sgn > 0), or supply -> 2, 1 -> return
        if sgn > 0:
            Q1, Q2 = flow(x_v, p["Ps"] - P1), -flow(x_v, P2 - c["P_r"])
        else:
            Q1, Q2 = -flow(-x_v, P1 - c["P_r"]), flow(-x_v, p["Ps"] - P2)
        leak = c["C_in"] * (P1 - P2)
        net1 = Q1 - p["A"] * v - leak - c["C_ext"] * (P1 - c["p_atm"])
        net2 = Q2 + c["alpha"] * p["A"] * v + leak - c["C_ext"] * (P2 - c["p_atm"])
        V1 = c["V1_0"] + p["A"] * x_L
        V2 = c["V2_0"] - c["alpha"] * p["A"] * x_L
        beta = lambda P: (_air_bulk_modulus(P, p["beta_e"], c["air_fraction"], c["p_atm"])  # noqa: E731
                          if c["air_fraction"] > 0 else p["beta_e"])
        return [beta(P1) * net1 / V1, beta(P2) * net2 / V2]


# ----------------------------------------------------------------------------- the loop

@dataclass
class OracleResult:
    rms_e: float                 # RMS of x_L - x_Ld over [t_settle, t_final] [m]
    max_u: float                 # max |u| applied [A] (sampled: over the instants k = 0..N, t_final included)
    max_u_applied: float         # sampled: over k = 0..N-1 (the currents actually held); continuous: = max_u
    max_u_cmd: float             # max |u| the law commanded before the clip (sampled: over k = 0..N-1)
    theta_hat: np.ndarray        # (3,) final estimates
    x: np.ndarray                # (nx,) final physical state
    xi: float                    # final integral state
    n_rhs: int = 0               # right-hand side evaluations
    n_segments: int = 0          # integration segments (valve reversals and control intervals)
    info: dict = field(default_factory=dict)


def _sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


def run_oracle(*, plant: dict, model: dict, controller: str, gains: dict, bounds: dict | None, ref: Sinusoid,
               t_final: float, theta_hat0, disturbance=None, x0=None, valve: str = "reduced",
               cylinder: dict | None = None, plant_friction: str = "stribeck", u_max: float | None = None,
               control_dt: float | None = None, init_trajectory: bool = True, t_settle: float | None = None,
               rtol: float = 1e-11, atol: float = 1e-11) -> OracleResult:
    """One closed-loop run; the arguments mirror ehs_jax.simulate's (values as plain dicts / floats).

    plant, model: {PlantParams field: value}; gains: ARC gains {kp, kI, k2, ..., gamma (3,), k2s..k4s,
    filter_pole} or PID gains {kp, ki, kd, kff}; bounds: {theta_min, theta_max, eps_theta (3,), delta_d}
    (None for PID); cylinder: {CylinderParams field: value} or None for the paper's plant.
    atol is relative to each state component's typical magnitude.
    """
    plant = {k: float(v) for k, v in plant.items()}
    model = {k: float(v) for k, v in model.items()}
    if cylinder is not None:
        cylinder = {k: float(v) for k, v in cylinder.items()}
    T = float(t_final)
    t_settle = 0.5 * T if t_settle is None else float(t_settle)
    pl = _Plant(plant, valve, cylinder, plant_friction, disturbance)
    nx, ixv = pl.nx, pl.ixv
    theta_hat0 = np.asarray(theta_hat0, float)
    x_init = pl.physical_x0(np.zeros(4) if x0 is None else x0)

    is_pid = controller == "pid"
    if is_pid:
        g = {k: float(gains[k]) for k in ("kp", "ki", "kd", "kff")}

        def law(meas, xi, th, r, sgn):
            e, e_dot = meas[0] - r[0], meas[1] - r[1]
            return -(g["kp"] * e + g["ki"] * xi + g["kd"] * e_dot) + g["kff"] * r[1], (0.0, 0.0, 0.0)

        def reference(t):
            return ref(t)
        width = np.ones(3)
    else:
        params = law_params(model, gains, bounds, VARIANTS[controller])
        built = branch_law()
        law = built.bind(params)
        width = np.asarray(bounds["theta_max"], float) - np.asarray(bounds["theta_min"], float)
        if init_trajectory:
            x1, x2, x3, x4 = pl.measured(x_init)
            thp = built.projection(theta_hat0, params)
            m = model
            F = m["Fc"] * math.tanh(x2 / m["v_s"])
            dF = m["Fc"] / m["v_s"] / math.cosh(x2 / m["v_s"]) ** 2
            Q_L = m["kq"] * math.sqrt(max(m["Ps"] - _sign(x4) * x3, 0.0)) * x4
            x2_hat_dot = thp[0] * (m["A"] * x3 - m["b"] * x2 - F) + thp[1]                       # (9)
            x3_hat_dot = thp[2] * (-m["A"] * x2 - m["Ctm"] * x3 + Q_L)                           # (9)
            x1d_3 = thp[0] * (m["A"] * x3_hat_dot - (m["b"] + dF) * x2_hat_dot)                  # (53)
            ed0 = np.array([x1, x2, x2_hat_dot, x1d_3]) - ref(0.0)[:4]
        else:
            ed0 = np.zeros(4)
        planning = _PlanningError(ed0, float(gains["filter_pole"]))

        def reference(t):
            return ref(t) + planning(t)

    def control(t, x, xi, th, sgn):
        meas = pl.measured(x)
        r = reference(t)
        u, thd = law(meas, xi, th, r, sgn)
        u_applied = u if u_max is None else min(max(u, -u_max), u_max)
        return u_applied, u, np.asarray(thd), meas, r

    scale_x = [1e-2, 1e-1] + [1e6] * (2 if cylinder is not None else 1) + [1e-5] + (
        [1e-2, 1e1] if valve == "full" else [])
    counter = {"rhs": 0, "segments": 0}

    def e2_integral(sol, ts, a, b):
        """int_a^b (x_L - x_Ld)^2 dt over the steps ts of one segment's dense output."""
        total = 0.0
        for lo, hi in zip(ts[:-1], ts[1:]):
            lo, hi = max(lo, a), min(hi, b)
            if hi <= lo:
                continue
            tt = 0.5 * (hi - lo) * _GAUSS_X + 0.5 * (hi + lo)
            e = sol(tt)[0] - ref.position(tt)
            total += 0.5 * (hi - lo) * float(np.dot(_GAUSS_W, e * e))
        return total

    def first_branch(x, u_dir):
        """The side x_v moves to: sgn(x_v), or where x_v = 0 the sign of its first nonzero derivative
        (the full valve's x_v', x_v'', then the current, which drives the next derivative)."""
        for value in [*x[ixv:nx], u_dir]:
            if _sign(value) != 0:
                return _sign(value)
        return 1.0

    def integrate(fun, t0, t1, y0, scale, branch0):
        """Integrate fun(t, y, sgn) over [t0, t1], restarting at each sign change of x_v (y[ixv]).

        Returns (y(t1), segments [(dense output, step times, sgn, states at the steps)]).
        """
        segs = []
        t, y, s = t0, np.array(y0, float), branch0
        while True:
            def event(tt, yy, s=s):
                return yy[ixv]
            event.terminal = True
            event.direction = -s
            counter["segments"] += 1
            res = solve_ivp(lambda tt, yy: fun(tt, yy, s), (t, t1), y, method="DOP853", rtol=rtol,
                            atol=atol * np.asarray(scale), dense_output=True, events=event,
                            first_step=min(1e-7, t1 - t))
            if res.status < 0:
                raise RuntimeError(f"oracle integration failed at t = {t}: {res.message}")
            counter["rhs"] += res.nfev
            pl.check(res.y[:nx], s)
            inner = res.y[ixv, 1:-1]
            if inner.size and not np.all(s * inner >= 0):
                raise RuntimeError("x_v left its branch inside a segment (a tangential reversal?)")
            segs.append((res.sol, res.t, s, res.y))
            if res.status == 1 and res.t_events[0].size:
                t = float(res.t_events[0][0])
                y = np.array(res.y_events[0][0], float)
                y[ixv] = 0.0
                s = -s
                if t >= t1:
                    break
                continue
            return res.y[:, -1].copy(), segs
        return y, segs

    e2, info = 0.0, {}
    if control_dt is None:
        scale = np.concatenate([scale_x, [1e-3], width])

        def fun(t, y, sgn):
            x, xi, th = y[:nx], y[nx], y[nx + 1:nx + 4]
            u, _, thd, meas, r = control(t, x, xi, th, sgn)
            return [*pl.rhs(t, x, u, sgn), meas[0] - r[0], *thd]

        y0 = np.concatenate([x_init, [0.0], theta_hat0])
        u0 = control(0.0, x_init, 0.0, theta_hat0, _sign(x_init[ixv]))[0]
        y_end, segs = integrate(fun, 0.0, T, y0, scale, first_branch(x_init, u0))
        max_u, t_max_u = 0.0, 0.0
        for sol, ts, s, ys in segs:
            e2 += e2_integral(sol, ts, t_settle, T)
            absu = np.array([abs(control(t, ys[:nx, j], ys[nx, j], ys[nx + 1:nx + 4, j], s)[0])
                             for j, t in enumerate(ts)])
            if absu.max() > max_u:
                max_u, t_max_u = float(absu.max()), float(ts[int(np.argmax(absu))])
            # refine the peaks near the segment's largest step-end value on the dense output (bounded Brent)
            for j in range(len(ts)):
                if absu[j] < 0.99 * absu.max():
                    continue
                lo, hi = ts[max(j - 1, 0)], ts[min(j + 1, len(ts) - 1)]
                if hi <= lo:
                    continue
                def neg_abs_u(t, sol=sol, s=s):
                    y = sol(t)
                    return -abs(control(t, y[:nx], y[nx], y[nx + 1:nx + 4], s)[0])
                opt = minimize_scalar(neg_abs_u, bounds=(lo, hi), method="bounded",
                                      options={"xatol": 1e-12 * max(T, 1.0), "maxiter": 200})
                if -float(opt.fun) > max_u:
                    max_u, t_max_u = -float(opt.fun), float(opt.x)
        x_end, xi_end, th_end = y_end[:nx], float(y_end[nx]), y_end[nx + 1:nx + 4]
        max_u_applied = max_u
        max_u_cmd = max_u if u_max is None else math.nan  # (a continuous-time clip's kinks are left to the
        #                                                   error control; its commanded peak is not tracked)
        info["t_max_u"] = t_max_u
        info["segments"] = segs
    else:
        Ts = float(control_dt)
        N = int(round(T / Ts))
        if abs(N * Ts - T) > 1e-9 * T:
            raise ValueError("t_final must be a multiple of control_dt")
        x, xi, th = x_init.copy(), 0.0, theta_hat0.copy()
        max_u_applied = max_u_cmd = 0.0
        for k in range(N):
            t = k * Ts
            u, u_cmd, thd, meas, r = control(t, x, xi, th, _sign(x[ixv]))
            max_u_applied, max_u_cmd = max(max_u_applied, abs(u)), max(max_u_cmd, abs(u_cmd))
            x_new, segs = integrate(lambda tt, yy, sgn, u=u: pl.rhs(tt, yy, u, sgn), t, (k + 1) * Ts, x, scale_x,
                                    first_branch(x, u))
            for sol, ts, _, _ in segs:
                e2 += e2_integral(sol, ts, t_settle, T)
            xi = xi + Ts * (meas[0] - r[0])
            th = th + Ts * thd
            x = x_new
        # ehs_jax also evaluates the law at t_final (its last record) and counts that current in max_u
        u_final = control(N * Ts, x, xi, th, _sign(x[ixv]))[0]
        max_u = max(max_u_applied, abs(u_final))
        x_end, xi_end, th_end = x, xi, th
    return OracleResult(rms_e=math.sqrt(e2 / (T - t_settle)), max_u=max_u, max_u_applied=max_u_applied,
                        max_u_cmd=max_u_cmd,
                        theta_hat=np.asarray(th_end, float), x=np.asarray(x_end, float), xi=xi_end,
                        n_rhs=counter["rhs"], n_segments=counter["segments"], info=info)
