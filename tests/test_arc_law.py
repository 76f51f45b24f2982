"""The ARC law: autodiff partials vs finite differences, and Lemma 3 checked pointwise.

The pointwise checks are the strongest test of the backstepping algebra: at
random states, the exact time derivative of V4 along the true closed-loop
flow (by jvp, independent of the controller's own bookkeeping) must satisfy

* with robust terms off (AC) and d~ = 0:  V4' = -sum w_i k_i z_i^2 + tau4 . theta~_pi
  exactly (Lemma 3 b holds with equality when every alpha_s = 0);
* for the theory-conformant ARC and DRC with any admissible theta and d~:
  V4' <= -lambda_V V4 + eps_V (Lemma 3 a, eq. (51)).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej
from ehs_jax import arc as arc_mod


def _random_point(rng, bounds, near_zero=False):
    x = np.array([rng.normal() * 0.05, rng.normal() * 0.3, rng.normal() * 2e6, rng.normal() * 2e-4])
    th = bounds.theta_min - 2 * bounds.eps_theta + rng.uniform(size=3) * (
        bounds.theta_max - bounds.theta_min + 4 * bounds.eps_theta)
    r = rng.normal(size=5) * np.array([0.05, 0.3, 2.0, 10.0, 80.0])
    return arc_mod._point(x, rng.normal() * 0.01, th, r)


def _law(model, gains, bounds, config=ej.ARC):
    return arc_mod._Law(model, gains, bounds, config)


def _fd(fn, P, tangent, h):
    plus = jax.tree_util.tree_map(lambda p, t: p + h * t, P, tangent)
    minus = jax.tree_util.tree_map(lambda p, t: p - h * t, P, tangent)
    return (fn(plus) - fn(minus)) / (2 * h)


def _unit(P, field, index, scale):
    t = jax.tree_util.tree_map(jnp.zeros_like, P)
    leaves = list(getattr(t, field))
    leaves[index] = jnp.asarray(scale)
    return t._replace(**{field: tuple(leaves)})


def _theta_tangent(P, v):
    t = jax.tree_util.tree_map(jnp.zeros_like, P)
    return t._replace(theta_hat=tuple(jnp.asarray(a) for a in v))


@pytest.mark.parametrize("step", ["alpha2", "alpha3"])
def test_autodiff_partials_match_finite_differences(step, rng, model, gains, bounds):
    law = _law(model, gains, bounds)
    fn = arc_mod._step1 if step == "alpha2" else arc_mod._step2
    value = jax.jit(lambda P: fn(P, law)[0])
    partials = jax.jit(lambda P: arc_mod._partials(fn, P, law)[1])
    theta_derivative = jax.jit(lambda P, v: arc_mod._theta_derivative(fn, P, law, v))
    flow = jax.jit(lambda P: arc_mod._calculable_flow(P, law))
    for _ in range(6):
        P = _random_point(rng, bounds)
        D = partials(P)
        # relative step per coordinate scale; central differences are O(h^2)
        checks = [(D.d_x2, _unit(P, "x", 1, 0.3)), (D.d_x3, _unit(P, "x", 2, 2e6))]
        # theta_hat partials: along each unit direction and one random combination (how the law uses them)
        widths = np.asarray(bounds.theta_max - bounds.theta_min)
        for v in [w * widths for w in list(np.eye(3)) + [rng.normal(size=3)]]:
            # per unit of the tangent's largest entry, as the finite difference below
            checks.append((theta_derivative(P, tuple(jnp.asarray(v))) / np.max(np.abs(v)), _theta_tangent(P, v)))
        for derivative, tangent in checks:
            scale = float(jnp.max(jnp.abs(jnp.stack(tangent.x + tangent.theta_hat))))
            fd = _fd(value, P, tangent, 1e-6) / scale
            np.testing.assert_allclose(derivative, fd, rtol=2e-5, atol=1e-9 * (abs(float(fd)) + abs(float(value(P)))) / scale)
        # the calculable derivative is the directional derivative along the calculable flow
        f = flow(P)
        fd = _fd(value, P, f, 1e-7)
        np.testing.assert_allclose(D.dot_c, fd, rtol=2e-5, atol=1e-9 * abs(float(value(P))))


class _Case(NamedTuple):
    theta: jax.Array
    d_tilde: jax.Array


def _true_flow(P, u, theta_hat_dot, case, model, r5):
    """dP/dt in the matched setting: model structure, true theta, tanh friction, d = theta2 + d~."""
    p, x = model, P.x
    F = ej.friction(x[1], p, "tanh")
    th = case.theta
    dx = jnp.stack([x[1], th[0] * (p.A * x[2] - p.b * x[1] - F) + th[1] + case.d_tilde,
                    th[2] * (-p.A * x[1] - p.Ctm * x[2] + ej.load_flow(x[2], x[3], p)),
                    (-x[3] + p.K * u) / p.tau])
    return arc_mod._Point(tuple(dx), x[0] - P.r[0], tuple(theta_hat_dot), tuple(P.r[1:]) + (r5,))


@pytest.fixture(scope="module")
def lyapunov_check(model, gains, bounds):
    @jax.jit
    def check(P, case, r5, config):
        u, thd, diag = ej.arc_control(P.x, P.xi, P.theta_hat, P.r, model, gains, bounds, config)
        V4 = lambda Q: ej.lyapunov_V4(Q.x, Q.xi, Q.theta_hat, Q.r, model, gains, bounds, config)
        V, V_dot = jax.jvp(V4, (P,), (_true_flow(P, u, thd, case, model, r5),))
        thp = ej.smooth_projection(jnp.stack(P.theta_hat), bounds.theta_min, bounds.theta_max, bounds.eps_theta)
        z = jnp.stack([diag["z2"], diag["z3"], diag["z4"]])
        w = jnp.stack([gains.w2, gains.w3, gains.w4])
        k = jnp.stack([gains.k2, gains.k3, gains.k4])
        identity = -jnp.sum(w * k * z**2) + jnp.dot(diag["tau4"], thp - case.theta)
        return V, V_dot, diag["V4"], identity

    return check


def _near_manifold(P, model, gains, bounds, rng, config):
    """Move x3, x4 so that z3, z4 are small: where the eps_V term of (51) matters."""
    law = _law(model, gains, bounds, config)
    z2_scale = 1e-3 * rng.normal()
    def with_x(P, i, value):
        return P._replace(x=P.x[:i] + (jnp.asarray(value),) + P.x[i + 1:])

    P = with_x(P, 1, P.r[1] - gains.kp * (P.x[0] - P.r[0]) - gains.kI * P.xi + z2_scale)
    alpha2 = arc_mod._step1(P, law)[0]
    P = with_x(P, 2, alpha2 + 1e3 * rng.normal())
    alpha3 = arc_mod._step2(P, law)[0]
    target = alpha3 + 1e-7 * rng.normal()
    lo, hi = -1e-2, 1e-2  # Q_L is increasing in x_v: bisection for Q_L(x_v) = target
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if float(ej.load_flow(P.x[2], mid, model)) < target:
            lo = mid
        else:
            hi = mid
    return with_x(P, 3, 0.5 * (lo + hi))


def test_lemma3b_identity_for_adaptive_backstepping(lyapunov_check, rng, model, gains, bounds):
    for i in range(40):
        P = _random_point(rng, bounds)
        if i % 2:
            P = _near_manifold(P, model, gains, bounds, rng, ej.AC)
        theta = bounds.theta_min + rng.uniform(size=3) * (bounds.theta_max - bounds.theta_min)
        V, V_dot, V_diag, identity = lyapunov_check(P, _Case(jnp.asarray(theta), jnp.asarray(0.0)),
                                                    jnp.asarray(rng.normal() * 500), ej.AC)
        np.testing.assert_allclose(V, V_diag, rtol=1e-12)
        np.testing.assert_allclose(V_dot, identity, rtol=1e-8, atol=1e-9 * abs(float(identity)) + 1e-12)


@pytest.mark.parametrize("config", [ej.ARC, ej.DRC], ids=["ARC", "DRC"])
def test_lemma3a_inequality_with_theory_robust_terms(config, lyapunov_check, rng, model, gains, bounds):
    probed_small = 0
    for i in range(60):
        P = _random_point(rng, bounds)
        if i % 2:
            P = _near_manifold(P, model, gains, bounds, rng, config)
        theta = bounds.theta_min + rng.uniform(size=3) * (bounds.theta_max - bounds.theta_min)
        d_tilde = rng.uniform(-1, 1) * bounds.delta_d
        V, V_dot, _, _ = lyapunov_check(P, _Case(jnp.asarray(theta), jnp.asarray(d_tilde)),
                                        jnp.asarray(rng.normal() * 500), config)
        rhs = -gains.lambda_V * V + gains.eps_V
        assert float(V_dot) <= float(rhs), (i, float(V_dot), float(rhs))
        probed_small += float(V) < float(gains.eps_V / gains.lambda_V)
    # the near-manifold samples probe the regime V4 < eps_V/lambda_V, where the
    # eps_V term of (51) dominates and V4' may be positive
    assert probed_small >= 20


def test_dense_and_sparse_partials_give_the_same_law(rng, model, gains, bounds):
    # two evaluation strategies of the same forward-mode partials (arc._partials)
    law = jax.jit(lambda P, partials: ej.arc_control(P.x, P.xi, P.theta_hat, P.r, model, gains, bounds,
                                                     partials=partials)[:2], static_argnums=1)
    for _ in range(5):
        P = _random_point(rng, bounds)
        (u_s, thd_s), (u_d, thd_d) = law(P, "sparse"), law(P, "dense")
        np.testing.assert_allclose(u_d, u_s, rtol=1e-11)
        np.testing.assert_allclose(thd_d, thd_s, rtol=1e-11)


def test_arc_control_public_signature(model, gains, bounds):
    x = jnp.array([0.01, 0.1, 1e6, 1e-5])
    th = ej.theta_from_plant(model)
    u, thd, diag = ej.arc_control(x, 0.0, th, ej.sinusoid()(0.3), model, gains, bounds)
    assert u.shape == () and thd.shape == (3,)
    for key in ("z2", "z3", "z4", "V4", "alpha2", "alpha3", "u_a", "u_s"):
        assert key in diag and np.isfinite(float(diag[key]))
    np.testing.assert_allclose(u, diag["u_a"] + diag["u_s"], rtol=1e-14)
    # nominal: no robust part, no adaptation
    u0, thd0, diag0 = ej.arc_control(x, 0.0, th, ej.sinusoid()(0.3), model, gains, bounds, ej.NOMINAL)
    assert float(diag0["u_s"]) == 0.0 and np.all(np.asarray(thd0) == 0.0)
