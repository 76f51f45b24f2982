"""The adaptive robust control law of the paper, eq. (10)-(47).

The law is written exactly as published (with the design notes' corrections)
as three nested functions of the measured "point"
P = (x, xi, theta_hat, r):

* :func:`_step1` -- z2 (10) and the virtual control alpha2 for x3 (12), (16);
* :func:`_step2` -- z3, the virtual control alpha3 for the load flow Q_L
  (27)-(32): Q_L, not x_v, is the virtual control, which side-steps the
  non-smooth sgn(x_v) of (3);
* :func:`_step3` -- z4, the actual control u (41)-(46) and the adaptation law (47).

Every partial derivative of alpha2 and alpha3 -- with respect to x2, x3 and
theta_hat, and the calculable time derivatives alpha2c', alpha3c' of (23),
(38) -- comes from forward-mode autodiff (:func:`_partials`,
:func:`_theta_derivative`); nothing is derived by hand.  The theta_hat
partials enter (28) and (42) only contracted with Gamma tau, so each such
contraction is one jvp rather than three.  A calculable derivative is a
single directional derivative along the *calculable flow*
(:func:`_calculable_flow`):
(x2, x2_hat', x3_hat', ., e1, 0, x1d' ... x1d'''').  The smooth projection
enters as its second-order expansion at the point (:class:`_Anchor`): the
nested jvps never move theta_hat further than that.

The comparison controllers are configurations of this one law
(:class:`ARCConfig`): DRC turns adaptation off, AC turns the robust terms off,
nominal backstepping turns both off.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ..params import ARCGains, Bounds, PlantParams
from ..plant import MIN_DROP_FRACTION, friction, load_flow, load_flow_gain
from ._projection import smooth_projection

__all__ = ["ARCConfig", "ARC", "DRC", "AC", "NOMINAL", "ARC_PRACTICAL", "arc_control", "lyapunov_V4"]

# The controller divides by g3: keep its pressure drop at least this fraction of Ps.
_MIN_DROP_FRACTION = MIN_DROP_FRACTION


class ARCConfig(NamedTuple):
    """Which parts of the ARC law are active; numbers, so they can be traced.

    adaptation: multiplies Gamma (1 = adaptive, 0 = fixed estimates).
    theory_robust: weight of the theory-conformant h_i = right sides of (15), (31), (45).
    practical_robust: weight of the constant robust gains, h_i = 4 k_is.
    """

    adaptation: Array = 1.0
    theory_robust: Array = 1.0
    practical_robust: Array = 0.0


ARC = ARCConfig(1.0, 1.0, 0.0)
"""Adaptive robust control, theory-conformant robust terms (the paper)."""
DRC = ARCConfig(0.0, 1.0, 0.0)
"""Deterministic robust control: the same law with adaptation off."""
AC = ARCConfig(1.0, 0.0, 0.0)
"""Adaptive backstepping without robust terms."""
NOMINAL = ARCConfig(0.0, 0.0, 0.0)
"""Nominal backstepping: no adaptation, no robust terms."""
ARC_PRACTICAL = ARCConfig(1.0, 0.0, 1.0)
"""ARC with constant robust gains k2s, k3s, k4s (Remark 1 leaves the choice free)."""


class _Point(NamedTuple):
    """The measured point as scalar leaves, so that forward-mode derivatives
    along one coordinate skip every operation that does not depend on it
    (JAX propagates symbolic zero tangents per leaf)."""

    x: tuple          # 4 scalars: x_L, v, P_L, x_v
    xi: Array         # () integral of e1
    theta_hat: tuple  # 3 scalars: unprojected estimates
    r: tuple          # 5 scalars: x1d and its first four derivatives


def _point(x: ArrayLike, xi: ArrayLike, theta_hat: ArrayLike, r: ArrayLike) -> _Point:
    """Build a :class:`_Point` from arrays x (4,), xi (), theta_hat (3,), r (5,)."""
    dtype = jnp.result_type(float)
    x, theta_hat, r = (jnp.asarray(a, dtype) for a in (x, theta_hat, r))
    return _Point(tuple(x[i] for i in range(4)), jnp.asarray(xi, dtype),
                  tuple(theta_hat[i] for i in range(3)), tuple(r[i] for i in range(5)))


# leaf indices of a flattened _Point
_X2, _X3, _XI, _THETA, _R = 1, 2, 4, 5, 8


class _Anchor(NamedTuple):
    """The projection's second-order Taylor expansion at the law's own estimates.

    The law evaluates the projection only at its point's theta_hat, moved
    by its nested jvps: the theta_hat derivatives of (28), (42) take it to
    second order (d^2 alpha2 / d theta_hat^2), and no deeper.  So inside the
    law pi(theta) = pi0 + d (pi1 + d pi2/2), d = theta - theta_hat, is the
    projection: the same value and the same first two derivatives, each
    computed once per law evaluation rather than at every order of every
    nested direction.  Derivatives taken from outside the law (gradients
    through a simulation) reach pi0, pi1, pi2 through the projection itself.
    """

    theta_hat: tuple  # 3 scalars: the point's estimates (the very leaves of its _Point)
    coef: tuple       # 3 (pi, pi', pi''/2) at theta_hat


class _Law(NamedTuple):
    model: PlantParams  # the controller's nominal model
    gains: ARCGains
    bounds: Bounds
    config: ARCConfig
    partials: str = "sparse"  # how _partials linearizes (static): "sparse" or "dense"
    anchor: _Anchor | None = None  # the projection's expansion at the point (_bind); None: the projection itself


class _Partials(NamedTuple):
    d_x2: Array     # d alpha / d x2
    d_x3: Array     # d alpha / d x3
    dot_c: Array    # calculable time derivative (23)/(38)


def _project(th: ArrayLike, bounds: Bounds, i: int) -> Array:
    """Component i of the smooth projection (Property 1)."""
    return smooth_projection(th, bounds.theta_min[i], bounds.theta_max[i], bounds.eps_theta[i])


def _theta_pi(th: tuple, law: _Law) -> tuple:
    """Projected estimates, one component at a time (keeps their tangents separate)."""
    if law.anchor is None:
        return tuple(_project(th[i], law.bounds, i) for i in range(3))
    out = []
    for leaf, at, (pi0, pi1, pi2_half) in zip(th, law.anchor.theta_hat, law.anchor.coef):
        if leaf is at:  # not moved by any of the law's own jvps
            out.append(pi0)
        else:
            d = leaf - at
            out.append(pi0 + d * (pi1 + d * pi2_half))
    return tuple(out)


def _bind(P: _Point, model: PlantParams, g: ARCGains, b: Bounds, config: ARCConfig, partials: str = "sparse") -> _Law:
    """The law at point P, the projection expanded there (:class:`_Anchor`)."""
    coef = []
    for i, th in enumerate(P.theta_hat):
        first = lambda t: jax.jvp(lambda s: _project(s, b, i), (t,), (jnp.ones_like(t),))  # noqa: E731
        (pi0, pi1), (_, pi2) = jax.jvp(first, (th,), (jnp.ones_like(th),))
        coef.append((pi0, pi1, 0.5 * pi2))
    return _Law(model, g, b, config, partials, _Anchor(P.theta_hat, tuple(coef)))


def _model_friction(x2: ArrayLike, law: _Law) -> Array:
    return friction(x2, law.model, "tanh")


def _flow_terms(P: _Point, law: _Law) -> tuple[Array, Array]:
    """(A x3 - b x2 - F_fc, -A x2 - Ctm x3): the regressors of x2' and x3' in (7)."""
    x2, x3 = P.x[1], P.x[2]
    p = law.model
    return p.A * x3 - p.b * x2 - _model_friction(x2, law), -p.A * x2 - p.Ctm * x3


def _load_flow(P: _Point, law: _Law) -> Array:
    return load_flow(P.x[2], P.x[3], law.model, _MIN_DROP_FRACTION * law.model.Ps)


def _calculable_flow_nonzero(P: _Point, law: _Law) -> dict:
    """The calculable part of dP/dt (9) as {leaf index: component}.  The
    x_v, theta_hat and x1d^(4) components are zero and left out."""
    thp = _theta_pi(P.theta_hat, law)
    f2, f3 = _flow_terms(P, law)
    x2_dot = thp[0] * f2 + thp[1]
    x3_dot = thp[2] * (f3 + _load_flow(P, law))
    flow = {0: P.x[1], _X2: x2_dot, _X3: x3_dot, _XI: P.x[0] - P.r[0]}
    flow.update({_R + j: P.r[j + 1] for j in range(4)})
    return flow


def _calculable_flow(P: _Point, law: _Law) -> _Point:
    """The calculable part of dP/dt (9): a tangent vector at P."""
    leaves, treedef = jax.tree_util.tree_flatten(P)
    flow = _calculable_flow_nonzero(P, law)
    return jax.tree_util.tree_unflatten(treedef, [flow.get(i, jnp.zeros_like(a)) for i, a in enumerate(leaves)])


def _directional(fn, P: _Point, law: _Law, tangent: dict):
    """jvp of fn(P, law) -> (value, aux) along a tangent given on a few leaves only."""
    leaves, treedef = jax.tree_util.tree_flatten(P)
    active = sorted(tangent)

    def along(*values):
        moved = list(leaves)
        for i, v in zip(active, values):
            moved[i] = v
        return fn(jax.tree_util.tree_unflatten(treedef, moved), law)

    return jax.jvp(along, tuple(leaves[i] for i in active), tuple(tangent[i] for i in active), has_aux=True)


def _partials(fn, P: _Point, law: _Law):
    """Value, aux and the x2, x3 and calculable-flow partials, by forward mode.

    ``fn(P, law) -> (value, aux)``.  The three directions are e_x2, e_x3 and
    the calculable flow at P.  Two evaluation strategies give the same
    numbers (to round-off):

    * "sparse": one jvp per direction over only the leaves it moves, so a
      unit direction costs only the operations that depend on its
      coordinate (XLA merges the repeated primal work).  Fewest flops, and
      the cheaper one to differentiate as well: the default of simulation
      and of tuning's forward and reverse modes.
    * "dense": one jvp vmapped over the stacked directions.  A smaller
      program with more flops; an independent evaluation of the same
      partials, and the choice when a program's size matters more than its
      run time.

    The theta_hat partials are not here: the law uses them only in fixed
    combinations (d alpha/d theta_hat) . v, one jvp each (:func:`_theta_derivative`).
    """
    one = jnp.ones_like(P.xi)
    directions = [{_X2: one}, {_X3: one}, _calculable_flow_nonzero(P, law)]
    if law.partials == "sparse":
        results = [_directional(fn, P, law, t) for t in directions]
        value, _, aux = results[0]
        return value, _Partials(*(r[1] for r in results)), aux
    leaves, treedef = jax.tree_util.tree_flatten(P)
    rows = [[t.get(i, jnp.zeros_like(a)) for i, a in enumerate(leaves)] for t in directions]
    tangents = jax.tree_util.tree_unflatten(treedef, [jnp.stack(col) for col in zip(*rows)])
    value, d, aux = jax.vmap(lambda t: jax.jvp(lambda q: fn(q, law), (P,), (t,), has_aux=True),
                             out_axes=(None, 0, None))(tangents)
    return value, _Partials(*d), aux


def _theta_derivative(fn, P: _Point, law: _Law, v: tuple) -> Array:
    """(d alpha / d theta_hat) . v (through the projection): one jvp along v (3 scalars).

    The law needs the theta_hat partials of alpha2 and alpha3 only contracted
    with adaptation directions (Gamma tau in (28), (42)), so one directional
    derivative replaces three unit ones -- and, nested in step 3's partials of
    alpha3, removes two of its directions and one of every inner alpha2 pass.
    """
    return _directional(fn, P, law, {_THETA + i: v[i] for i in range(3)})[1]


def _robust_gain(theory_h: ArrayLike, k_s: ArrayLike, law: _Law) -> Array:
    """h_i of the configured robust form: theory (15)/(31)/(45), practical 4 k_is, or none."""
    return law.config.theory_robust * theory_h + law.config.practical_robust * 4.0 * k_s


def _gamma(law: _Law) -> Array:
    return law.config.adaptation * jnp.asarray(law.gains.gamma)


class _Step1(NamedTuple):
    z2: Array
    alpha2a: Array
    alpha2s: Array
    h2: Array


def _step1(P: _Point, law: _Law):
    """alpha2 = alpha2a + alpha2s, eq. (10)-(16).  Returns (alpha2, _Step1)."""
    p, g, bounds = law.model, law.gains, law.bounds  # p.b is the model's viscous damping
    x1, x2 = P.x[0], P.x[1]
    thp = _theta_pi(P.theta_hat, law)
    e1, e1_dot = x1 - P.r[0], x2 - P.r[1]
    z2 = x2 - (P.r[1] - g.kp * e1 - g.kI * P.xi)
    x2eq_dot = P.r[2] - g.kp * e1_dot - g.kI * e1
    F = _model_friction(x2, law)
    alpha2a = (p.b * x2 + F + (x2eq_dot - thp[1] - g.k2 * z2) / thp[0]) / p.A
    thM = bounds.theta_M
    eps = g.eps2 / 3.0
    h2 = (thM[0] ** 2 * (p.A * alpha2a - p.b * x2 - F) ** 2 + thM[1] ** 2 + bounds.delta_d ** 2) / eps
    h2 = _robust_gain(h2, g.k2s, law)
    alpha2s = -h2 * z2 / (4.0 * bounds.theta_min[0] * p.A)
    return alpha2a + alpha2s, _Step1(z2, alpha2a, alpha2s, h2)


class _Step2(NamedTuple):
    s1: _Step1
    alpha2: Array
    z3: Array
    alpha3a: Array
    alpha3s: Array
    h3: Array
    tau3: Array  # (3,) tau3a, tau3b, tau3c


def _step2(P: _Point, law: _Law):
    """alpha3 = alpha3a + alpha3s for the load flow Q_L, eq. (22)-(35).  Returns (alpha3, _Step2)."""
    p, g, bounds = law.model, law.gains, law.bounds  # p.b is the model's viscous damping
    alpha2, D2, s1 = _partials(_step1, P, law)
    thp = _theta_pi(P.theta_hat, law)
    gam = _gamma(law)
    x3 = P.x[2]
    f2, f3 = _flow_terms(P, law)
    z2 = s1.z2
    z3 = x3 - alpha2
    r23 = g.w2 / g.w3
    alpha3e = r23 * p.A * z2 * thp[0] + thp[2] * f3 - D2.dot_c
    phi3a = r23 * p.A * z2 - D2.d_x2 * f2
    tau2a = -g.w2 * z2 * (f2 - p.A * z3)  # (21): A alpha2 - b x2 - F_fc = f2 - A z3
    tau2b = -g.w2 * z2
    tau3a = tau2a - g.w3 * z3 * phi3a      # (32)
    tau3b = tau2b + g.w3 * z3 * D2.d_x2
    # d alpha2/d theta_hat . Gamma tau3 (alpha2 does not depend on theta3)
    adapt2 = _theta_derivative(_step1, P, law, (gam[0] * tau3a, gam[1] * tau3b, jnp.zeros_like(tau3a)))
    alpha3a = (-g.k3 * z3 - alpha3e - adapt2) / thp[2]
    thM = bounds.theta_M
    eps = g.eps3 / 4.0
    h3 = (thM[0] ** 2 * phi3a ** 2 + thM[1] ** 2 * D2.d_x2 ** 2 + thM[2] ** 2 * (f3 + alpha3a) ** 2
          + D2.d_x2 ** 2 * bounds.delta_d ** 2) / eps
    h3 = _robust_gain(h3, g.k3s, law)
    alpha3s = -h3 * z3 / (4.0 * bounds.theta_min[2])
    alpha3 = alpha3a + alpha3s
    tau3c = -g.w3 * z3 * (f3 + alpha3)
    tau3 = jnp.stack([tau3a, tau3b, tau3c])
    return alpha3, _Step2(s1, alpha2, z3, alpha3a, alpha3s, h3, tau3)


def _step3(P: _Point, law: _Law):
    """Control u = u_a + u_s and adaptation law, eq. (36)-(47)."""
    p, g, bounds = law.model, law.gains, law.bounds  # p.b is the model's viscous damping
    alpha3, D3, s2 = _partials(_step2, P, law)
    z2, z3 = s2.s1.z2, s2.z3
    thp = _theta_pi(P.theta_hat, law)
    gam = _gamma(law)
    x3, x4 = P.x[2], P.x[3]
    f2, f3 = _flow_terms(P, law)
    min_drop = _MIN_DROP_FRACTION * p.Ps
    QL = _load_flow(P, law)
    g3 = load_flow_gain(x3, x4, p, min_drop)
    dQL_dx3 = jax.grad(load_flow)(x3, x4, p, min_drop)  # = x4 dg3/dx3, the "dg3/dx3" of (36), (41)
    x3_hat_dot = thp[2] * (f3 + QL)
    z4 = QL - alpha3
    r34 = g.w3 / g.w4
    alpha4e = thp[2] * r34 * z3 - g3 * x4 / p.tau + dQL_dx3 * x3_hat_dot - D3.dot_c
    phi4a = -D3.d_x2 * f2
    phi4c = r34 * z3 + (dQL_dx3 - D3.d_x3) * (f3 + QL)
    tau4 = s2.tau3 - g.w4 * z4 * jnp.stack([phi4a, -D3.d_x2, phi4c])
    adapt3 = _theta_derivative(_step2, P, law, tuple(gam * tau4))  # d alpha3/d theta_hat . Gamma tau4
    # d alpha2/d theta_hat . Gamma (w3 z3 phi4a, -w3 z3 d alpha3/dx2, .): the z3 terms of (42)
    adapt2 = _theta_derivative(_step1, P, law, (gam[0] * g.w3 * z3 * phi4a, -gam[1] * g.w3 * z3 * D3.d_x2,
                                                jnp.zeros_like(z3)))
    u_a = p.tau / (p.K * g3) * (-g.k4 * z4 - alpha4e - adapt3 + adapt2)
    thM = bounds.theta_M
    eps = g.eps4 / 4.0
    h4 = (thM[0] ** 2 * phi4a ** 2 + thM[1] ** 2 * D3.d_x2 ** 2 + thM[2] ** 2 * phi4c ** 2
          + D3.d_x2 ** 2 * bounds.delta_d ** 2) / eps
    h4 = _robust_gain(h4, g.k4s, law)
    u_s = -p.tau * h4 * z4 / (4.0 * p.K * g3)
    theta_hat_dot = -gam * tau4
    V4 = 0.5 * (g.w2 * z2 ** 2 + g.w3 * z3 ** 2 + g.w4 * z4 ** 2)
    diag = {
        "z2": z2, "z3": z3, "z4": z4, "V4": V4,
        "alpha2": s2.alpha2, "alpha3": alpha3, "u_a": u_a, "u_s": u_s,
        "h2": s2.s1.h2, "h3": s2.h3, "h4": h4, "Q_L": QL, "e1": P.x[0] - P.r[0], "tau4": tau4,
    }
    return u_a + u_s, theta_hat_dot, diag


def arc_control(x: ArrayLike, xi: ArrayLike, theta_hat: ArrayLike, r: ArrayLike, p_model: PlantParams,
                g: ARCGains, b: Bounds, config: ARCConfig = ARC, partials: str = "sparse"):
    """Evaluate the ARC law at one measured state.

    Args:
      x: (4,) measured (x_L [m], v [m/s], P_L [Pa], x_v [m]).
      xi: integral of e1 = x_L - x1d [m s].
      theta_hat: (3,) unprojected estimates of (1/m, d_n, 4 beta_e/Vt).
      r: (5,) x1d and its first four derivatives [m, m/s, ..., m/s^4].
      p_model: the controller's nominal plant (m, beta_e and Vt are unused:
        theta_hat replaces them; friction is modelled as Fc tanh(v/v_s)).
      g: gains.  b: uncertainty bounds.
      config: which terms are active (default: the paper's ARC with the
        theory-conformant robust terms).
      partials: "sparse" (fewest flops, differentiated or not; default) or
        "dense" (a smaller program); the same law either way (:func:`_partials`).
    Returns:
      u [A], theta_hat_dot (3,), diag: dict with z2, z3, z4, V4, alpha2,
      alpha3, u_a, u_s, h2, h3, h4, Q_L, e1, tau4 (3,).
    """
    if partials not in ("sparse", "dense"):
        raise ValueError(f"partials must be 'sparse' or 'dense', got {partials!r}")
    P = _point(x, xi, theta_hat, r)
    return _step3(P, _bind(P, p_model, g, b, config, partials))


def lyapunov_V4(x, xi, theta_hat, r, p_model, g, b, config: ARCConfig = ARC) -> Array:
    """V4 = (w2 z2^2 + w3 z3^2 + w4 z4^2)/2 (39) at one state, as a differentiable function."""
    P = _point(x, xi, theta_hat, r)
    law = _bind(P, p_model, g, b, config)
    alpha3, s2 = _step2(P, law)
    z4 = _load_flow(P, law) - alpha3
    return 0.5 * (g.w2 * s2.s1.z2 ** 2 + g.w3 * s2.z3 ** 2 + g.w4 * z4 ** 2)
