"""An independent, symbolic derivation of the ARC law (test-only oracle).

The production law (:mod:`ehs_jax.controllers._arc`) takes every backstepping partial by
forward-mode autodiff.  This module derives the same law a second way: the
paper's formulas (9)-(47), with the design notes' corrections
(``/work/shared/design-notes.md`` section 1), are written as SymPy expressions
and every partial -- d alpha/d x2, d alpha/d x3, d alpha/d theta_hat (through
the projection), and the calculable time derivatives alpha2c', alpha3c' of
(23), (38) -- is taken by ``sympy.diff``.  Nothing is differentiated by hand
and nothing mirrors arc.py's code structure (no jvp directions, no
"calculable flow" tangent): each equation is transcribed on its own.

The corrections used (design notes section 1):

* dQ_L/dx3 = x4 dg3/dx3 in (36), (41) -- here simply diff(Q_L, x3);
* phi4c = (w3/w4) z3 + [dQ_L/dx3 - d alpha3/dx3] (-A x2 - Ctm x3 + Q_L);
* alpha2c', alpha3c' include d alpha/d xi * e1 (xi = int e1 dt), and
  d alpha/dt = sum_j d alpha/d x1d^(j) x1d^(j+1);
* theory-conformant robust terms: h2, h3, h4 equal the right sides of (15),
  (31), (45), eps split evenly (eps2/3, eps3/4, eps4/4); (15) uses A alpha2a
  and (31) uses alpha3a; theta_iM = theta_imax - theta_imin + eps_theta_i;
  alpha2s = -h2 z2/(4 theta1min A), alpha3s = -h3 z3/(4 theta3min),
  u_s = -tau h4 z4/(4 K g3);
* the configuration weights of ``ehs_jax.ARCConfig``: Gamma is multiplied by
  ``adaptation``, h_i = theory_robust * (theory h_i) + practical_robust * 4 k_is;
* adaptation (47) theta_hat' = -Gamma tau4 on the unprojected estimates.

The smooth projection pi enters as an undefined function pi_i(theta_hat_i)
per component, so ``sympy.diff`` applies the chain rule through it and the
expressions stay compact; before compilation pi_i and its derivatives are
replaced by symbols whose values come from a separate SymPy ``Piecewise``
(five regions: clamped below, lower band, identity, upper band, clamped above)
built from the smoothstep s(r) = 35 r^4 - 84 r^5 + 70 r^6 - 20 r^7 and
differentiated by ``sympy.diff`` too.

Units are SI throughout (x = (x_L [m], v [m/s], P_L [Pa], x_v [m]), u [A]).
SymPy is a test-only dependency.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import sympy as sp

__all__ = ["MIN_DROP_FRACTION", "OUTPUTS", "PARAM_NAMES", "PI_ORDER", "build", "law_at_projection", "params_from",
           "projection_values", "scalar_law", "symbolic_flop_count", "symbolic_law"]

MIN_DROP_FRACTION = 1e-6
"""The controller keeps the orifice pressure drop >= this fraction of Ps (it divides by g3)."""

# the parameters of the law, in the order the compiled function takes them
_PLANT = ("A", "b", "Fc", "v_s", "Ctm", "kq", "Ps", "tau", "K", "min_drop")
_GAINS = ("kp", "kI", "k2", "k3", "k4", "w2", "w3", "w4", "eps2", "eps3", "eps4",
          "gamma1", "gamma2", "gamma3", "k2s", "k3s", "k4s")
_BOUNDS = ("theta1min", "theta2min", "theta3min", "theta1max", "theta2max", "theta3max",
           "eps_theta1", "eps_theta2", "eps_theta3", "delta_d")
_CONFIG = ("adaptation", "theory_robust", "practical_robust")
PARAM_NAMES = _PLANT + _GAINS + _BOUNDS + _CONFIG
"""Keys of the params dict taken by :func:`symbolic_law` (see :func:`params_from`)."""

OUTPUTS = ("u", "u_a", "u_s", "thd1", "thd2", "thd3", "V4", "z2", "z3", "z4")
"""The compiled law's outputs, in order."""

PI_ORDER = 2  # u needs pi'' (d^2 alpha2 / d theta_hat^2 inside d alpha3 / d theta_hat); checked in build()


class Built(NamedTuple):
    """The compiled oracle."""

    law: Callable            # (*states, *r, *pi values, *params) -> list of OUTPUTS, NumPy float64, vectorized
    projection: Callable     # (theta_hat, theta_min, theta_max, eps_theta) -> [pi^(k), k = 0..PI_ORDER]
    law_scalar: Callable     # law on Python floats (math module): ~50x faster per point, for ODE solvers
    projection_scalar: Callable  # projection on Python floats
    replacements: list       # sympy.cse replacements of all outputs
    reduced: list            # the cse-reduced outputs, in OUTPUTS order
    exprs: dict              # the (un-cse'd) SymPy outputs, by name
    pi_order: int            # highest derivative of pi in the law


def _projection_piecewise():
    """pi(t) as a SymPy Piecewise in (t, theta_min, theta_max, eps), Property 1.

    Beyond each bound, pi = bound +- 2 eps E(y) with y the distance past the
    bound in units of 2 eps and E(y) = int_0^min(y,1) (1 - s(r)) dr, s the
    C^3 smoothstep; E(1) = 1/2, so pi is clamped at bound +- eps past the band.
    Returns ((t, lo, hi, eps), pi).
    """
    t, lo, hi, eps, y, rr = sp.symbols("t lo hi eps y rr", real=True)
    smooth = 35 * rr**4 - 84 * rr**5 + 70 * rr**6 - 20 * rr**7
    E = sp.expand(sp.integrate(1 - smooth, (rr, 0, y)))
    # the profile documented in ehs_jax.controllers._projection, derived here from the smoothstep
    assert sp.expand(E - (y - 7 * y**5 + 14 * y**6 - 10 * y**7 + sp.Rational(5, 2) * y**8)) == 0
    assert E.subs(y, 1) == sp.Rational(1, 2)
    width = 2 * eps
    pi = sp.Piecewise(
        (lo - eps, t <= lo - width),
        (lo - width * E.subs(y, (lo - t) / width), t < lo),
        (t, t <= hi),
        (hi + width * E.subs(y, (t - hi) / width), t < hi + width),
        (hi + eps, True),
    )
    return (t, lo, hi, eps), pi


def _factored_bands(pw, t, lo, hi, eps):
    """The same Piecewise with each band piece factored in y (the distance past the bound / 2 eps).

    Near the outer end of a band (y -> 1), pi' = 1 - s(y) ~ 35 (1 - y)^4 and
    pi'' ~ (1 - y)^3: evaluated in the power basis they lose up to ~7 digits
    to cancellation; the factored forms (1 - y)^4 q(y) keep full relative
    accuracy, so the oracle stays accurate where a Horner evaluation is not.
    """
    y = sp.Symbol("y", real=True)
    args = list(pw.args)
    for idx, edge, side in ((1, lo, -1), (3, hi, 1)):
        e, cond = args[idx]
        e_y = sp.factor(sp.expand(e.subs(t, edge + side * 2 * eps * y)))
        args[idx] = (e_y.xreplace({y: side * (t - edge) / (2 * eps)}), cond)
    return sp.Piecewise(*args)


def _derive():
    """The law (10)-(47) as SymPy expressions.

    Returns ((x1, x2, x3, x4, xi), theta_hat symbols (3,), reference symbols
    (5,), the undefined functions pi_i (3,), {name: parameter symbol}, and
    {output name: expression} for :data:`OUTPUTS`, theta_hat entering only
    through pi_i(theta_hat_i) and its derivatives.
    """
    x1, x2, x3, x4 = sp.symbols("x1 x2 x3 x4", real=True)
    xi = sp.Symbol("xi", real=True)
    th = sp.symbols("th1 th2 th3", real=True)
    r = sp.symbols("r0:5", real=True)  # x1d, x1d', ..., x1d''''
    P = {name: sp.Symbol(name, real=True) for name in PARAM_NAMES}
    A, b, Fc, v_s, Ctm, kq, Ps, tau, K, min_drop = (P[n] for n in _PLANT)
    kp, kI, k2, k3, k4, w2, w3, w4, eps2, eps3, eps4 = (P[n] for n in _GAINS[:11])
    k2s, k3s, k4s = P["k2s"], P["k3s"], P["k4s"]
    adaptation, theory, practical = (P[n] for n in _CONFIG)
    gam = [adaptation * P[f"gamma{i}"] for i in (1, 2, 3)]                       # Gamma of (47)
    tmin = [P[f"theta{i}min"] for i in (1, 2, 3)]
    tmax = [P[f"theta{i}max"] for i in (1, 2, 3)]
    thM = [tmax[i] - tmin[i] + P[f"eps_theta{i + 1}"] for i in range(3)]         # theta_iM
    delta_d = P["delta_d"]

    pis = [sp.Function(f"pi{i + 1}") for i in range(3)]
    thp = [pis[i](th[i]) for i in range(3)]                                       # theta_hat_pi

    # d/dt along the calculable part of the motion: the sum over the
    # arguments of alpha of (partial) * (its calculable time derivative)
    F = Fc * sp.tanh(x2 / v_s)                                                    # Remark 4
    # load flow (3), (7): Q_L = g3 x4, g3 = kq sqrt(Ps - sgn(x4) x3), the drop floored at min_drop
    drop = Ps - sp.sign(x4) * x3
    g3 = kq * sp.sqrt(sp.Piecewise((drop, drop > min_drop), (min_drop, True)))
    QL = g3 * x4
    e1 = x1 - r[0]
    x2_hat_dot = thp[0] * (A * x3 - b * x2 - F) + thp[1]                          # (9)
    x3_hat_dot = thp[2] * (-A * x2 - Ctm * x3 + QL)                               # (9)

    def calculable_dot(alpha, with_x3):
        """alpha_c' of (23) / (38): x1, x2 (x3) along (9), t through x1d^(j), and xi through e1."""
        out = sp.diff(alpha, x1) * x2 + sp.diff(alpha, x2) * x2_hat_dot
        if with_x3:
            out += sp.diff(alpha, x3) * x3_hat_dot
        out += sum(sp.diff(alpha, r[j]) * r[j + 1] for j in range(4))         # d alpha / dt
        return out + sp.diff(alpha, xi) * e1

    # ---- Step 1, (10)-(16)
    x2eq = r[1] - (kp * e1 + kI * xi)                                             # (10)
    z2 = x2 - x2eq
    e1_dot = x2 - r[1]
    x2eq_dot = r[2] - (kp * e1_dot + kI * e1)                                     # (11)
    alpha2a = (b * x2 + F + (x2eq_dot - thp[1] - k2 * z2) / thp[0]) / A           # (12)
    h2 = (thM[0]**2 * (A * alpha2a - b * x2 - F)**2 + thM[1]**2 + delta_d**2) / (eps2 / 3)  # (15)
    h2 = theory * h2 + practical * 4 * k2s
    alpha2s = -h2 * z2 / (4 * tmin[0] * A)                                        # (16)
    alpha2 = alpha2a + alpha2s

    # ---- Step 2, (22)-(35)
    da2_dx2 = sp.diff(alpha2, x2)
    da2_dth = [sp.diff(alpha2, th[i]) for i in range(3)]
    assert da2_dth[2] == 0  # alpha2 does not depend on theta3
    alpha2c_dot = calculable_dot(alpha2, with_x3=False)                           # (23)
    z3 = x3 - alpha2
    tau2a = -w2 * z2 * (A * alpha2 - b * x2 - F)                                  # (21)
    tau2b = -w2 * z2
    alpha3e = w2 / w3 * A * z2 * thp[0] + thp[2] * (-A * x2 - Ctm * x3) - alpha2c_dot  # (27)
    phi3a = w2 / w3 * A * z2 - da2_dx2 * (A * x3 - b * x2 - F)                    # (27)
    tau3a = tau2a - w3 * z3 * phi3a                                               # (32)
    tau3b = tau2b + w3 * z3 * da2_dx2
    alpha3a = (-k3 * z3 - alpha3e - da2_dth[0] * gam[0] * tau3a - da2_dth[1] * gam[1] * tau3b) / thp[2]  # (28)
    h3 = (thM[0]**2 * phi3a**2 + thM[1]**2 * da2_dx2**2 + thM[2]**2 * (-A * x2 - Ctm * x3 + alpha3a)**2
          + da2_dx2**2 * delta_d**2) / (eps3 / 4)                                 # (31)
    h3 = theory * h3 + practical * 4 * k3s
    alpha3s = -h3 * z3 / (4 * tmin[2])                                            # (30)
    alpha3 = alpha3a + alpha3s
    tau3c = -w3 * z3 * (-A * x2 - Ctm * x3 + alpha3)                              # (35)
    assert x4 not in alpha3.free_symbols  # Q_L, not x4, is step 2's virtual control

    # ---- Step 3, (36)-(47)
    dQL_dx3 = sp.diff(QL, x3)                                                     # = x4 dg3/dx3, (36)
    da3_dx2 = sp.diff(alpha3, x2)
    da3_dx3 = sp.diff(alpha3, x3)
    da3_dth = [sp.diff(alpha3, th[i]) for i in range(3)]
    alpha3c_dot = calculable_dot(alpha3, with_x3=True)                            # (38)
    z4 = QL - alpha3
    alpha4e = thp[2] * w3 / w4 * z3 - g3 * x4 / tau + dQL_dx3 * x3_hat_dot - alpha3c_dot  # (41)
    phi4a = -da3_dx2 * (A * x3 - b * x2 - F)                                      # (41)
    phi4c = w3 / w4 * z3 + (dQL_dx3 - da3_dx3) * (-A * x2 - Ctm * x3 + QL)        # (41), v read as Q_L
    tau4a = tau3a - w4 * z4 * phi4a                                               # (46)
    tau4b = tau3b + w4 * z4 * da3_dx2
    tau4c = tau3c - w4 * z4 * phi4c
    u_a = tau / (K * g3) * (-k4 * z4 - alpha4e
                            - da3_dth[0] * gam[0] * tau4a - da3_dth[1] * gam[1] * tau4b - da3_dth[2] * gam[2] * tau4c
                            + da2_dth[0] * gam[0] * w3 * z3 * phi4a
                            - da2_dth[1] * gam[1] * w3 * z3 * da3_dx2)            # (42)
    h4 = (thM[0]**2 * phi4a**2 + thM[1]**2 * da3_dx2**2 + thM[2]**2 * phi4c**2
          + da3_dx2**2 * delta_d**2) / (eps4 / 4)                                 # (45)
    h4 = theory * h4 + practical * 4 * k4s
    u_s = -tau * h4 * z4 / (4 * K * g3)                                           # (44)
    V4 = (w2 * z2**2 + w3 * z3**2 + w4 * z4**2) / 2                               # (39)
    outputs = {
        "u": u_a + u_s, "u_a": u_a, "u_s": u_s,
        "thd1": -gam[0] * tau4a, "thd2": -gam[1] * tau4b, "thd3": -gam[2] * tau4c,  # (47)
        "V4": V4, "z2": z2, "z3": z3, "z4": z4,
    }
    return (x1, x2, x3, x4, xi), th, r, pis, P, outputs


@functools.cache
def build() -> Built:
    """Derive, cse and lambdify the law once per process (~7-11 s on one core)."""
    states, th, r, pis, P, outputs = _derive()
    # pi_i^(k)(th_i) -> symbols; xreplace matches whole Derivative nodes before their arguments
    pi_syms = [[sp.Symbol(f"pi{i + 1}_{k}", real=True) for k in range(PI_ORDER + 1)] for i in range(3)]
    found = set()
    for e in outputs.values():
        found |= {d for d in e.atoms(sp.Derivative)}
    mapping = {}
    for i in range(3):
        applied = pis[i](th[i])
        mapping[applied] = pi_syms[i][0]
        for k in range(1, PI_ORDER + 1):
            mapping[sp.Derivative(applied, (th[i], k))] = pi_syms[i][k]
    unknown = found - set(mapping)
    assert not unknown, f"derivatives of pi beyond order {PI_ORDER}: {unknown}"
    exprs = {k: v.xreplace(mapping) for k, v in outputs.items()}
    for e in exprs.values():
        assert not (e.free_symbols & set(th)), "theta_hat must enter only through pi"
    pi_order = max((d.derivative_count for d in found), default=0)

    ordered = [exprs[k] for k in OUTPUTS]
    replacements, reduced = sp.cse(ordered)
    args = list(states) + list(r) + [s for row in pi_syms for s in row] + [P[n] for n in PARAM_NAMES]
    cse = lambda _: (replacements, reduced)
    law = sp.lambdify(args, ordered, modules="numpy", cse=cse)
    law_scalar = sp.lambdify(args, ordered, modules="math", cse=cse)

    (t, lo, hi, eps), pi = _projection_piecewise()
    derivs = [pi]
    for _ in range(PI_ORDER):
        derivs.append(sp.diff(derivs[-1], t))
    derivs = [_factored_bands(d, t, lo, hi, eps) for d in derivs]
    proj_fns = [sp.lambdify((t, lo, hi, eps), d, modules="numpy") for d in derivs]
    projection_scalar = sp.lambdify((t, lo, hi, eps), derivs, modules="math")

    def projection(theta_hat, theta_min, theta_max, eps_theta):
        with np.errstate(all="ignore"):  # np.select evaluates every branch of the Piecewise
            return [np.broadcast_to(np.asarray(f(theta_hat, theta_min, theta_max, eps_theta), float),
                                    np.shape(theta_hat)) for f in proj_fns]

    return Built(law, projection, law_scalar, projection_scalar, replacements, reduced, exprs, pi_order)


def params_from(model, gains, bounds, config) -> dict:
    """The params dict of :func:`symbolic_law` from ehs_jax objects.

    model: ``ej.PlantParams`` (the controller's nominal plant); gains:
    ``ej.ARCGains``; bounds: ``ej.Bounds``; config: ``ej.ARCConfig``.
    Values are float64 scalars (SI).
    """
    f = lambda a: float(np.asarray(a, dtype=float))
    out = {n: f(getattr(model, n)) for n in _PLANT if n != "min_drop"}
    out["min_drop"] = MIN_DROP_FRACTION * out["Ps"]
    out.update({n: f(getattr(gains, n)) for n in _GAINS if not n.startswith("gamma")})
    gamma = np.asarray(gains.gamma, dtype=float)
    out.update({f"gamma{i + 1}": float(gamma[i]) for i in range(3)})
    for i in range(3):
        out[f"theta{i + 1}min"] = f(np.asarray(bounds.theta_min)[i])
        out[f"theta{i + 1}max"] = f(np.asarray(bounds.theta_max)[i])
        out[f"eps_theta{i + 1}"] = f(np.asarray(bounds.eps_theta)[i])
    out["delta_d"] = f(bounds.delta_d)
    out.update({n: f(getattr(config, n)) for n in _CONFIG})
    return out


def projection_values(theta_hat, params: dict) -> np.ndarray:
    """pi_i^(k)(theta_hat_i), shape (..., 3, PI_ORDER + 1): component i, derivative order k.

    theta_hat: (..., 3).  params: as :func:`symbolic_law` (uses the bounds).
    """
    built = build()
    theta_hat = np.asarray(theta_hat, float)
    return np.stack([np.stack(built.projection(theta_hat[..., i], params[f"theta{i + 1}min"],
                                               params[f"theta{i + 1}max"], params[f"eps_theta{i + 1}"]), axis=-1)
                     for i in range(3)], axis=-2)


def law_at_projection(x, xi, r, pi_values, params: dict) -> dict:
    """The law with the projection's values and derivatives given: pi_values (..., 3, PI_ORDER + 1).

    Lets a caller evaluate the law at perturbed projection values (the
    sensitivity of the outputs to the projection's round-off); otherwise as
    :func:`symbolic_law`.
    """
    built = build()
    x, r, pi_values = (np.asarray(a, float) for a in (x, r, pi_values))
    xi = np.asarray(xi, float)
    batch = np.broadcast_shapes(x.shape[:-1], xi.shape, r.shape[:-1], pi_values.shape[:-2],
                                *(np.shape(params[n]) for n in PARAM_NAMES))
    pis = [pi_values[..., i, k] for i in range(3) for k in range(PI_ORDER + 1)]
    args = ([x[..., k] for k in range(4)] + [xi] + [r[..., k] for k in range(5)] + pis
            + [params[n] for n in PARAM_NAMES])
    args = [np.broadcast_to(np.asarray(a, float), batch) for a in args]
    with np.errstate(all="ignore"):  # np.select evaluates every branch of a Piecewise
        vals = dict(zip(OUTPUTS, (np.broadcast_to(np.asarray(v, float), batch) for v in built.law(*args))))
    return {"u": vals["u"], "u_a": vals["u_a"], "u_s": vals["u_s"],
            "theta_hat_dot": np.stack([vals["thd1"], vals["thd2"], vals["thd3"]], axis=-1),
            "V4": vals["V4"], "z2": vals["z2"], "z3": vals["z3"], "z4": vals["z4"]}


def symbolic_law(x, xi, theta_hat, r, params: dict) -> dict:
    """Evaluate the symbolic law on a batch of states (NumPy float64).

    Args:
      x: (..., 4) measured (x_L [m], v [m/s], P_L [Pa], x_v [m]).
      xi: (...) integral of e1 [m s].
      theta_hat: (..., 3) unprojected estimates of (1/m, d_n, 4 beta_e/Vt).
      r: (..., 5) x1d and its first four derivatives [m, m/s, ..., m/s^4].
      params: a dict with the keys :data:`PARAM_NAMES` (:func:`params_from`);
        each value a scalar or an array broadcasting against the batch.
    Returns:
      dict with u, u_a, u_s [A] (...), theta_hat_dot (..., 3), V4, z2 [m/s],
      z3 [Pa], z4 [m^3/s] (...).
    """
    return law_at_projection(x, xi, r, projection_values(theta_hat, params), params)


def scalar_law(params: dict) -> Callable:
    """A fast one-point evaluator: f(x (4,), xi, theta_hat (3,), r (5,)) -> dict as :func:`symbolic_law`.

    Python floats throughout (the math module), for ODE right-hand sides
    that call the law one point at a time.
    """
    built = build()
    p = [float(params[n]) for n in PARAM_NAMES]
    bounds = [(float(params[f"theta{i + 1}min"]), float(params[f"theta{i + 1}max"]),
               float(params[f"eps_theta{i + 1}"])) for i in range(3)]

    def f(x, xi, theta_hat, r):
        pis = []
        for i in range(3):
            pis += built.projection_scalar(float(theta_hat[i]), *bounds[i])
        out = dict(zip(OUTPUTS, built.law_scalar(*(float(v) for v in x), float(xi), *(float(v) for v in r),
                                                   *pis, *p)))
        return {"u": out["u"], "theta_hat_dot": np.array([out["thd1"], out["thd2"], out["thd3"]]),
                "V4": out["V4"], "z2": out["z2"], "z3": out["z3"], "z4": out["z4"]}

    return f


def symbolic_flop_count() -> dict:
    """sympy.count_ops of the cse'd law: {"u": ..., "all": ...} (ints).

    "u" counts the replacements u depends on (transitively) plus u's reduced
    expression; "all" counts every replacement and every output (u, u_a,
    u_s, theta_hat_dot, V4, z2, z3, z4).  The projection's values and
    derivatives are inputs here (9 numbers per state), not counted.
    """
    built = build()
    ops = {sym: int(sp.count_ops(rhs)) for sym, rhs in built.replacements}
    deps = {sym: rhs.free_symbols & ops.keys() for sym, rhs in built.replacements}

    def closure(expr):
        seen, stack = set(), list(expr.free_symbols & ops.keys())
        while stack:
            s = stack.pop()
            if s not in seen:
                seen.add(s)
                stack.extend(deps[s])
        return seen

    u = built.reduced[OUTPUTS.index("u")]
    n_u = sum(ops[s] for s in closure(u)) + int(sp.count_ops(u))
    n_all = sum(ops.values()) + sum(int(sp.count_ops(e)) for e in built.reduced)
    return {"u": n_u, "all": n_all}
