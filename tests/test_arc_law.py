"""The ARC law: autodiff partials vs finite differences, and Lemma 3 checked pointwise.

The pointwise checks are the strongest test of the backstepping algebra: at
random states, the exact time derivative of V4 along the true closed-loop
flow (by jvp, independent of the controller's own bookkeeping) must satisfy

* with robust terms off (AC) and d~ = 0:  V4' = -sum w_i k_i z_i^2 + tau4 . theta~_pi
  exactly (Lemma 3 b holds with equality when every alpha_s = 0);
* for the theory-conformant ARC and DRC with any admissible theta and d~:
  V4' <= -lambda_V V4 + eps_V (Lemma 3 a, eq. (51)).
"""

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej
from ehs_jax.controllers import _arc as arc_mod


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
def test_autodiff_partials_match_finite_differences(step, rng, model, gain_set, bounds):
    law = _law(model, gain_set, bounds)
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


def _make_lyapunov_check(model, bounds):
    """(V4, V4' along the true flow, V4 from the law's diag, Lemma 3 b's right side) at one state.

    Gains and configuration are traced arguments: one compile serves every gain set and config."""
    def check(P, case, r5, config, g):
        u, thd, diag = ej.arc_control(P.x, P.xi, P.theta_hat, P.r, model, g, bounds, config)
        V4 = lambda Q: ej.lyapunov_V4(Q.x, Q.xi, Q.theta_hat, Q.r, model, g, bounds, config)
        V, V_dot = jax.jvp(V4, (P,), (_true_flow(P, u, thd, case, model, r5),))
        thp = ej.smooth_projection(jnp.stack(P.theta_hat), bounds.theta_min, bounds.theta_max, bounds.eps_theta)
        z = jnp.stack([diag["z2"], diag["z3"], diag["z4"]])
        w = jnp.stack([g.w2, g.w3, g.w4])
        k = jnp.stack([g.k2, g.k3, g.k4])
        terms = jnp.concatenate([-w * k * z**2, diag["tau4"] * (thp - case.theta)])
        # V4' is a difference of these terms: their sizes set the round-off of any evaluation
        return V, V_dot, diag["V4"], jnp.sum(terms), jnp.sum(jnp.abs(terms))

    return jax.jit(check)


@pytest.fixture(scope="module")
def lyapunov_check(model, bounds):
    return _make_lyapunov_check(model, bounds)


@pytest.fixture(scope="module")
def lyapunov_at_vertices(lyapunov_check):
    """V4' at the 16 vertices of the (theta1, theta2, theta3, d~) box, all at one state."""
    return jax.jit(jax.vmap(lyapunov_check, in_axes=(None, 0, None, None, None)))


def _vertices(bounds):
    """The 16 corners of Omega_theta x [-delta_d, delta_d] as a batched _Case."""
    lo = np.append(np.asarray(bounds.theta_min), -float(bounds.delta_d))
    hi = np.append(np.asarray(bounds.theta_max), float(bounds.delta_d))
    corners = lo + np.array(list(itertools.product([0.0, 1.0], repeat=4))) * (hi - lo)
    return _Case(jnp.asarray(corners[:, :3]), jnp.asarray(corners[:, 3]))


@jax.jit
def _alphas(P, model, gains, bounds, config):
    """(alpha2, alpha3, Q_L at x_v = -1e-2 and +1e-2) at P."""
    law = _law(model, gains, bounds, config)
    q = [ej.load_flow(P.x[2], jnp.asarray(v), model) for v in (-1e-2, 1e-2)]
    return arc_mod._step1(P, law)[0], arc_mod._step2(P, law)[0], q[0], q[1]


def _near_manifold(P, model, gains, bounds, rng, config, z2=None):
    """Move x2, x3, x4 so that z3, z4 are small and z2 is as given (default ~1e-3 m/s):
    where the eps_V term of (51) matters."""
    def with_x(P, i, value):
        return P._replace(x=P.x[:i] + (jnp.asarray(value),) + P.x[i + 1:])

    P = with_x(P, 1, P.r[1] - gains.kp * (P.x[0] - P.r[0]) - gains.kI * P.xi + (1e-3 * rng.normal() if z2 is None else z2))
    alpha2 = _alphas(P, model, gains, bounds, config)[0]
    z3, noise = 1e3 * rng.normal(), 1e-7 * rng.normal()
    for _ in range(12):
        P = with_x(P, 2, alpha2 + z3)
        _, alpha3, lo_q, hi_q = _alphas(P, model, gains, bounds, config)
        target = float(alpha3) + noise
        # h3 grows with z3^2: with stiff gains alpha3 can leave the valve's range; move closer
        if float(lo_q) < target < float(hi_q):
            break
        z3 /= 10.0
    lo, hi = -1e-2, 1e-2  # Q_L is increasing in x_v: bisection for Q_L(x_v) = target
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if float(ej.load_flow(P.x[2], mid, model)) < target:
            lo = mid
        else:
            hi = mid
    return with_x(P, 3, 0.5 * (lo + hi))


def test_lemma3b_identity_for_adaptive_backstepping(lyapunov_check, rng, model, gain_set, bounds):
    # with kI > 0 the flow's xi component (xi' = e1) enters V4' through z2 and the calculable
    # derivatives: a law that drops d alpha/d xi . e1 from them breaks this identity
    worst = 0.0
    for i in range(40):
        P = _random_point(rng, bounds)
        if i % 2:
            P = _near_manifold(P, model, gain_set, bounds, rng, ej.AC)
        theta = bounds.theta_min + rng.uniform(size=3) * (bounds.theta_max - bounds.theta_min)
        V, V_dot, V_diag, identity, scale = lyapunov_check(P, _Case(jnp.asarray(theta), jnp.asarray(0.0)),
                                                           jnp.asarray(rng.normal() * 500), ej.AC, gain_set)
        np.testing.assert_allclose(V, V_diag, rtol=1e-12)
        worst = max(worst, abs(float(V_dot - identity)) / float(scale))
    # relative to the identity's largest terms: V4' itself is a near-cancelling sum near the manifold
    assert worst < 1e-11, worst


def _lemma3a_margin(config, lyapunov_at_vertices, P, r5, g, bounds, rng):
    """(max over the 16 vertices of V4' - (-lambda_V V4 + eps_V)) / eps_V at P, and V4."""
    V, V_dot, *_ = lyapunov_at_vertices(P, _vertices(bounds), r5, config, g)
    # V4' is affine in (theta, d~): an interior point never exceeds the worst vertex
    theta = bounds.theta_min + rng.uniform(size=3) * (bounds.theta_max - bounds.theta_min)
    inner = lyapunov_at_vertices(P, _Case(jnp.asarray(theta)[None], jnp.asarray([rng.uniform(-1, 1) * bounds.delta_d])),
                                 r5, config, g)[1][0]
    assert float(inner) <= float(jnp.max(V_dot)) + 1e-12 * float(jnp.max(jnp.abs(V_dot)))
    return float((jnp.max(V_dot) - (-g.lambda_V * V[0] + g.eps_V)) / g.eps_V), float(V[0])


@pytest.mark.parametrize("config", [ej.ARC, ej.DRC], ids=["ARC", "DRC"])
def test_lemma3a_inequality_at_the_worst_vertex(config, lyapunov_at_vertices, rng, model, gain_set, bounds):
    probed_small = 0
    for i in range(60):
        P = _random_point(rng, bounds)
        if i % 2:
            P = _near_manifold(P, model, gain_set, bounds, rng, config)
        margin, V = _lemma3a_margin(config, lyapunov_at_vertices, P, jnp.asarray(rng.normal() * 500), gain_set, bounds, rng)
        assert margin <= 0.0, (i, margin)
        probed_small += V < float(gain_set.eps_V / gain_set.lambda_V)
    # the near-manifold samples probe the regime V4 < eps_V/lambda_V, where the
    # eps_V term of (51) dominates and V4' may be positive
    assert probed_small >= 15


def _step1_critical_margins(config, lyapunov_at_vertices, rng, model, bounds, n=60):
    """Lemma 3 a margins where step 1's robust term alone must carry the worst case.

    Each state has z3 = z4 = 0 exactly, |z2| log-uniform in [1e-2, 3] m/s and every
    estimate beyond a corner of Omega_theta (so theta~_pi reaches theta_M at the opposite
    vertex).  With eps3, eps4 / 100, eps_V is mostly w2 eps2: the check is sharp for h2.
    States with |P_L| > 0.9 Ps (outside the model (7)) are redrawn."""
    g0 = ej.ARCGains()
    g = ej.replace(g0, eps3=g0.eps3 / 100, eps4=g0.eps4 / 100)

    def with_x(P, i, value):
        return P._replace(x=P.x[:i] + (jnp.asarray(value),) + P.x[i + 1:])

    margins = []
    while len(margins) < n:
        P = _random_point(rng, bounds)
        corner = np.where(rng.integers(0, 2, size=3), bounds.theta_max + 2 * bounds.eps_theta,
                          bounds.theta_min - 2 * bounds.eps_theta)
        P = P._replace(theta_hat=tuple(jnp.asarray(c) for c in corner))
        z2 = rng.choice([-1.0, 1.0]) * 10 ** rng.uniform(-2, 0.5)
        P = with_x(P, 1, P.r[1] - g.kp * (P.x[0] - P.r[0]) - g.kI * P.xi + z2)
        P = with_x(P, 2, _alphas(P, model, g, bounds, config)[0])
        if abs(float(P.x[2])) > 0.9 * model.Ps:
            continue
        Q = float(_alphas(P, model, g, bounds, config)[1])  # Q_L = alpha3, inverted in closed form
        P = with_x(P, 3, Q / (model.kq * np.sqrt(model.Ps - np.sign(Q) * float(P.x[2]))))
        margins.append(_lemma3a_margin(config, lyapunov_at_vertices, P, jnp.asarray(rng.normal() * 500), g, bounds, rng)[0])
    return np.asarray(margins)


@pytest.mark.parametrize("adaptation", [1.0, 0.0], ids=["ARC", "DRC"])
def test_lemma3a_where_the_robust_term_is_critical(adaptation, lyapunov_at_vertices, rng, model, bounds):
    margins = _step1_critical_margins(ej.ARCConfig(adaptation, 1.0, 0.0), lyapunov_at_vertices, rng, model, bounds)
    assert np.all(margins <= 0.0), margins.max()
    # negative control, same states: h_i / 5 leaves the worst case uncovered, and the check sees it
    weak = _step1_critical_margins(ej.ARCConfig(adaptation, 0.2, 0.0), lyapunov_at_vertices,
                                   np.random.default_rng(20261212), model, bounds)
    assert np.sum(weak > 0.0) >= 1 and weak.max() > 0.3, weak.max()


def test_dense_and_sparse_partials_give_the_same_law(rng, model, gains, bounds):
    # two evaluation strategies of the same forward-mode partials (arc._partials)
    law = jax.jit(lambda P, partials: ej.arc_control(P.x, P.xi, P.theta_hat, P.r, model, gains, bounds,
                                                     partials=partials)[:2], static_argnums=1)
    for _ in range(5):
        P = _random_point(rng, bounds)
        (u_s, thd_s), (u_d, thd_d) = law(P, "sparse"), law(P, "dense")
        np.testing.assert_allclose(u_d, u_s, rtol=1e-11)
        np.testing.assert_allclose(thd_d, thd_s, rtol=1e-11)


def test_the_laws_expansion_of_the_projection_is_the_projection(rng, model, gains, bounds):
    # arc_control expands the projection to second order at its point (arc._bind); with the
    # projection itself in every nested jvp (no anchor) the law is the same to round-off: its
    # outputs and their first and second derivatives along a random theta_hat direction (as a
    # gradient through a simulation takes them; the second reaches pi's third derivative through
    # the expansion's coefficients), inside Omega_theta and in both margins
    def outputs(theta_hat, P, anchored):
        Q = P._replace(theta_hat=tuple(theta_hat[i] for i in range(3)))
        law = arc_mod._bind(Q, model, gains, bounds, ej.ARC) if anchored else _law(model, gains, bounds)
        u, thd, diag = arc_mod._step3(Q, law)
        return jnp.concatenate([u[None], thd, jnp.stack([diag[k] for k in ("V4", "alpha3", "u_s")])])

    def derivatives(theta_hat, v, P, anchored):
        first = lambda th: jax.jvp(lambda t: outputs(t, P, anchored), (th,), (v,))  # noqa: E731
        (value, d1), (_, d2) = jax.jvp(first, (theta_hat,), (v,))
        return value, d1, d2

    derivatives = jax.jit(derivatives, static_argnums=3)
    margins = 0
    for _ in range(4):
        P = _random_point(rng, bounds)
        th = jnp.stack(P.theta_hat)
        margins += int(np.sum((np.asarray(th) < bounds.theta_min) | (np.asarray(th) > bounds.theta_max)))
        v = jnp.asarray(rng.standard_normal(3)) * (bounds.theta_max - bounds.theta_min)
        for a, b in zip(derivatives(th, v, P, True), derivatives(th, v, P, False)):
            a, b = np.asarray(a), np.asarray(b)
            assert np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(b)), np.max(np.abs(a - b)) / np.max(np.abs(b))
    assert margins >= 3  # the expansion's second-order term is exercised, not only the identity inside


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
