"""The autodiff ARC law against an independent symbolic derivation (tests/symbolic_law.py).

* Pointwise: ``ej.arc_control`` (jit + vmap) and the SymPy-derived law agree on
  u, theta_hat_dot and V4 at 4 x 1024 random states -- random gains around the
  defaults in log space with kI > 0, estimates inside Omega_theta, inside the
  projection's band and past it, both signs of x_v (and x_v = 0, and the
  pressure-drop floor), for each of ARC, DRC, AC and ARC_PRACTICAL.
* Closed loop: SciPy's DOP853 on the symbolic law plus the plant equations
  reproduces ``ej.simulate(..., solver="dopri8")`` in the matched setting.
* The symbolic law's operation count (sympy.count_ops after cse) is reported.

Tolerances.  Each quantity q must satisfy
    |q_autodiff - q_symbolic| <= 1e-10 |q_symbolic| + allowance(q),
where the allowance is the first-order effect on q of the round-off in
arc.py's evaluation of the projection's derivatives (see
:func:`_projection_roundoff`).  Why it is needed: near the outer end of the
projection band (y -> 1) pi' = 1 - s(y) ~ 35 (1 - y)^4 and pi'' ~ (1 - y)^3,
and ehs_jax.projection evaluates them in the power basis (Horner), which
carries an absolute error ~1e-14 -- up to ~1e-7 relative where pi' ~ 1e-7.
With 60-digit mpmath evaluation of the symbolic expressions (during
development) the oracle, which evaluates the factored forms (1 - y)^4 q(y),
was within 4e-12 of the exact law at every such state, while arc.py was up
to 1.2e-10 off: the gap is arc.py's projection round-off, not a discrepancy
in the law.  Outside the band (identity or clamped: pi', pi'' exact in both)
the allowance is exactly zero and the raw 1e-10 relative bound applies; it
is also checked on its own below.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import symbolic_law as sl  # tests/symbolic_law.py: pytest puts tests/ on sys.path
from scipy.integrate import solve_ivp

import ehs_jax as ej

RTOL = 1e-10
N_STATES = 1024  # per configuration
CONFIGS = {"ARC": ej.ARC, "DRC": ej.DRC, "AC": ej.AC, "ARC_PRACTICAL": ej.ARC_PRACTICAL}
SEEDS = {"ARC": 1, "DRC": 2, "AC": 3, "ARC_PRACTICAL": 4}
REF = ej.sinusoid(0.05, 1.0)


@pytest.fixture(scope="module")
def oracle():
    t0 = time.perf_counter()
    built = sl.build()
    print(f"\nsymbolic law: derived, cse'd and lambdified in {time.perf_counter() - t0:.1f} s")
    return built


# ---------------------------------------------------------------- sampling

def _random_gains(rng, n: int) -> dict:
    """Per-state gains: the defaults times log-normal factors (kI > 0 always)."""
    d = ej.ARCGains()
    lognormal = lambda s, size=n: np.exp(s * rng.normal(size=size))
    g = {name: float(getattr(d, name)) * lognormal(0.5) for name in ("kp", "k2", "k3", "k4", "k2s", "k3s", "k4s")}
    g["kI"] = 100.0 * lognormal(0.5)  # the default kI is 0: the xi terms need kI > 0
    g.update({name: float(getattr(d, name)) * lognormal(1.0) for name in ("w2", "w3", "w4", "eps2", "eps3", "eps4")})
    g["gamma"] = np.asarray(d.gamma) * lognormal(1.0, (n, 3))
    g["filter_pole"] = np.full(n, float(d.filter_pole))
    return g


def _random_theta_hat(rng, n: int, bounds) -> np.ndarray:
    """(n, 3): each component inside Omega_theta, in a band of the projection, or past it.

    The band is (theta_min - 2 eps, theta_min) and (theta_max, theta_max + 2 eps)
    (pi saturates at theta_min - eps and theta_max + eps); "past" reaches 2 eps beyond it.
    """
    lo, hi, eps = (np.asarray(a, float) for a in (bounds.theta_min, bounds.theta_max, bounds.eps_theta))
    region = rng.choice(5, size=(n, 3), p=[0.3, 0.175, 0.175, 0.175, 0.175])
    u = rng.uniform(size=(n, 3))
    width = 2 * eps
    choices = [lo + u * (hi - lo), lo - u * width, hi + u * width, lo - width - u * width, hi + width + u * width]
    return np.select([region == k for k in range(5)], choices)


def _random_states(rng, n: int, model, bounds):
    """(x (n, 4), xi (n,), theta_hat (n, 3), r (n, 5)) covering the law's branches."""
    Ps = float(model.Ps)
    x4 = 2e-4 * rng.normal(size=n)
    x4[:8] = 0.0                                    # sgn(0) = 0: the drop is Ps
    x3 = rng.uniform(-0.9, 0.9, size=n) * Ps
    floor = slice(8, 8 + n // 32)                   # sgn(x4) x3 > Ps: g3 on the controller's drop floor
    x3[floor] = np.sign(x4[floor]) * Ps * rng.uniform(1.0, 1.2, size=x3[floor].shape)
    x = np.column_stack([0.05 * rng.normal(size=n), 0.3 * rng.normal(size=n), x3, x4])
    xi = 0.01 * rng.normal(size=n)
    r = rng.normal(size=(n, 5)) * np.array([0.05, 0.3, 2.0, 10.0, 80.0])
    return x, xi, _random_theta_hat(rng, n, bounds), r


# ---------------------------------------------------------------- the autodiff side

def _production_law(x, xi, theta_hat, r, model, gains, bounds, config):
    u, thd, diag = ej.arc_control(x, xi, theta_hat, r, model, gains, bounds, config)
    return u, thd, diag["V4"]


@functools.cache
def batched(law):
    """jit(vmap(law)) over states and per-state gains; config is traced (one compile for all)."""
    def one(x, xi, th, r, g, model, bounds, config):
        return law(x, xi, th, r, model, ej.ARCGains(**g), bounds, config)

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, None, None, None)))


# ---------------------------------------------------------------- the tolerance

_E = np.polynomial.Polynomial([0.0, 1.0, 0.0, 0.0, 0.0, -7.0, 14.0, -10.0, 2.5])  # ehs_jax.projection's profile


def _projection_roundoff(theta_hat, bounds) -> np.ndarray:
    """(n, 3, PI_ORDER + 1) bound on the absolute error of arc.py's pi^(k) values.

    ehs_jax.projection evaluates pi = edge +- 2 eps E(y), pi' = E'(y) and
    pi'' = +-E''(y)/(2 eps) by Horner's rule in the power basis.  Horner's
    error is at most gamma_{2 deg} S(y) ~ 16 u S(y), S(y) = sum_j |c_j| y^j
    (Higham, Accuracy and Stability, eq. (5.3)); the rounding of y (2 u
    relative) moves E^(k)(y) by at most 2 u y |E^(k+1)(y)| <= 5 u S(y), and
    the final products and sums add a few u more: 32 u S(y) covers all
    (test_projection_matches_and_roundoff_bound_holds checks it against
    arc.py's actual errors).  Zero outside the band, where both
    implementations are exact (pi' = 1, pi'' = 0 inside Omega_theta; 0 and 0
    when clamped).
    """
    lo, hi, eps = (np.asarray(a, float) for a in (bounds.theta_min, bounds.theta_max, bounds.eps_theta))
    width = 2 * eps
    below = (theta_hat > lo - width) & (theta_hat < lo)
    above = (theta_hat < hi + width) & (theta_hat > hi)
    y = np.where(below, (lo - theta_hat) / width, np.where(above, (theta_hat - hi) / width, 0.0))
    u = 32 * np.finfo(float).eps / 2  # 32 unit roundoffs
    out = np.zeros(theta_hat.shape + (sl.PI_ORDER + 1,))
    for k in range(sl.PI_ORDER + 1):
        bound = np.polynomial.Polynomial(np.abs(_E.deriv(k).coef))(y) * width ** (1 - k)
        if k == 0:
            bound = bound + np.abs(np.where(below, lo, hi))
        out[..., k] = np.where(below | above, u * bound, 0.0)
    return out


def _oracle_outputs(o: dict) -> dict:
    return {"u": o["u"], "theta_hat_dot": o["theta_hat_dot"], "V4": o["V4"]}


def compare_with_oracle(law, config, model, bounds, seed: int, n: int = N_STATES) -> dict:
    """Max discrepancies of ``law`` (as :func:`_production_law`) against the oracle at n random states.

    Returns {quantity: {"rel": max raw relative error, "rel_outside_band": the
    same over states with no estimate in a projection band, "ratio": max of
    error / tolerance, "outside_count": how many such states, "allowance_q90",
    "allowance_max": quantiles of allowance / |q|}} for u, theta_hat_dot (per
    component, maximum taken) and V4.
    """
    rng = np.random.default_rng(seed)
    x, xi, th, r = _random_states(rng, n, model, bounds)
    g = _random_gains(rng, n)
    u, thd, V4 = batched(law)(x, xi, th, r, g, model, bounds, config)
    got = {"u": np.asarray(u), "theta_hat_dot": np.asarray(thd), "V4": np.asarray(V4)}

    params = sl.params_from(model, ej.ARCGains(), bounds, config)
    params.update({k: v for k, v in g.items() if k not in ("gamma", "filter_pole")})
    params.update({f"gamma{i + 1}": g["gamma"][:, i] for i in range(3)})
    pi = sl.projection_values(th, params)
    want = _oracle_outputs(sl.law_at_projection(x, xi, r, pi, params))

    # first-order effect of each pi_i^(k) round-off (central difference at the bound itself)
    delta = _projection_roundoff(th, bounds)
    allowance = {k: np.zeros_like(v) for k, v in want.items()}
    for i in range(3):
        for k in range(sl.PI_ORDER + 1):
            if not np.any(delta[:, i, k]):
                continue
            step = np.zeros_like(pi)
            step[:, i, k] = delta[:, i, k]
            plus = _oracle_outputs(sl.law_at_projection(x, xi, r, pi + step, params))
            minus = _oracle_outputs(sl.law_at_projection(x, xi, r, pi - step, params))
            for q in allowance:
                allowance[q] += 0.5 * np.abs(plus[q] - minus[q])
    outside = ~np.any(delta > 0, axis=(1, 2))
    stats = {}
    for q in want:
        assert np.all(np.isfinite(want[q])) and np.all(np.isfinite(got[q])), q
        err, scale = np.abs(got[q] - want[q]), np.abs(want[q])
        rel = np.where(err > 0, err / np.where(scale > 0, scale, 1.0), 0.0)
        tol = RTOL * scale + allowance[q]
        ratio = np.where(err > 0, err / np.where(tol > 0, tol, 1e-300), 0.0)
        pick = (lambda a: a) if rel.ndim == 1 else (lambda a: a.max(axis=-1))
        loose = allowance[q] / np.where(scale > 0, scale, np.inf)
        stats[q] = {"rel": float(rel.max()), "rel_outside_band": float(pick(rel)[outside].max()),
                    "ratio": float(ratio.max()), "outside_count": int(outside.sum()),
                    "allowance_q90": float(np.quantile(pick(loose), 0.9)), "allowance_max": float(loose.max())}
    return stats


# ---------------------------------------------------------------- tests

def test_projection_matches_and_roundoff_bound_holds(oracle, bounds, rng):
    """The oracle's Piecewise pi, pi', pi'' against ehs_jax.smooth_projection and its jax derivatives.

    Also checks the round-off model of the law comparison: |arc.py - oracle| <= that bound.
    """
    th = _random_theta_hat(rng, 4096, bounds)
    lo, hi, eps = (jnp.asarray(a) for a in (bounds.theta_min, bounds.theta_max, bounds.eps_theta))

    @jax.jit
    @jax.vmap
    def jax_projection(t):  # (3,) -> (3, 3): component, derivative order
        rows = []
        for i in range(3):
            pi = lambda s, i=i: ej.smooth_projection(s, lo[i], hi[i], eps[i])
            d1 = jax.grad(pi)
            rows.append(jnp.stack([pi(t[i]), d1(t[i]), jax.grad(d1)(t[i])]))
        return jnp.stack(rows)

    jax_vals = np.asarray(jax_projection(jnp.asarray(th)))
    params = sl.params_from(ej.PlantParams(), ej.ARCGains(), bounds, ej.ARC)
    mine = sl.projection_values(th, params)
    err = np.abs(jax_vals - mine)
    bound = _projection_roundoff(th, bounds)
    # inside Omega and past the band both are exact up to the value's own rounding
    np.testing.assert_array_less(err, bound + 2 * np.finfo(float).eps * np.abs(mine) + 1e-300)
    assert oracle.pi_order == sl.PI_ORDER == 2  # u contains pi'' (design notes: pi must be at least C^2)
    in_band = bound[..., 1] > 0
    print(f"\nprojection: max |pi' error| in the band {err[..., 1][in_band].max():.2e} "
          f"(max relative {np.max(err[..., 1][in_band] / np.abs(mine[..., 1][in_band])):.2e}); "
          f"max error / round-off bound {np.max(err[bound > 0] / bound[bound > 0]):.3f}")
    # the bound is needed: relative to pi', arc.py's pi' is far off near the band's outer end
    assert np.max(err[..., 1][in_band] / np.abs(mine[..., 1][in_band])) > RTOL


@pytest.mark.parametrize("name", list(CONFIGS))
def test_symbolic_law_matches_autodiff_law(name, oracle, model, bounds):
    stats = compare_with_oracle(_production_law, CONFIGS[name], model, bounds, seed=SEEDS[name])
    print(f"\n{name}: " + "; ".join(f"{q}: rel {s['rel']:.1e}, rel outside band {s['rel_outside_band']:.1e} "
                                   f"({s['outside_count']} states), err/tol {s['ratio']:.3f}, allowance/|q| "
                                   f"q90 {s['allowance_q90']:.1e} max {s['allowance_max']:.1e}"
                                   for q, s in stats.items()))
    for q, s in stats.items():
        assert s["ratio"] <= 1.0, (q, s)
        assert s["rel_outside_band"] <= RTOL, (q, s)  # where the allowance is zero: the raw tolerance
        assert s["outside_count"] >= 200
        assert s["allowance_q90"] <= RTOL, (q, s)     # the allowance is not vacuous: small at 90% of states


def test_lyapunov_V4_function_matches_oracle(oracle, model, bounds, rng):
    """ej.lyapunov_V4 (the differentiable V4 of tuning) equals the oracle's V4 (39)."""
    x, xi, th, r = _random_states(rng, 256, model, bounds)
    inside = np.clip(th, np.asarray(bounds.theta_min), np.asarray(bounds.theta_max))  # no band round-off here
    g = _random_gains(rng, 256)
    V4_fn = lambda x, xi, th, r, m, gg, b, c: (ej.lyapunov_V4(x, xi, th, r, m, gg, b, c),) * 3
    V4 = batched(V4_fn)(x, xi, inside, r, g, model, bounds, ej.ARC)[2]
    params = sl.params_from(model, ej.ARCGains(), bounds, ej.ARC)
    params.update({k: v for k, v in g.items() if k not in ("gamma", "filter_pole")})
    params.update({f"gamma{i + 1}": g["gamma"][:, i] for i in range(3)})
    np.testing.assert_allclose(np.asarray(V4), sl.symbolic_law(x, xi, inside, r, params)["V4"], rtol=RTOL)


def _ode_on_symbolic_law(plant, model, gains, bounds, d: float):
    """The matched closed loop (reduced valve, tanh friction, constant d) on the symbolic law.

    Integrated coordinates y = (x_L, v, P_L, Q_L, xi, theta_hat (3)).  Q_L
    replaces x_v for the same reason as in ehs_jax.loop: u, hence x_v', jumps
    where x_v changes sign (g3 does), while Q_L' = dQ_L/dx3 x3' + g3 x_v' is
    continuous, so DOP853 keeps its order there.  The reference is x_Ld
    itself (simulate with init_trajectory=False starts the filter at e_d = 0,
    where it stays).
    """
    law = sl.scalar_law(sl.params_from(model, gains, bounds, ej.ARC))
    A, b, Fc, v_s, Ctm, kq, Ps, tau, K = (float(getattr(plant, n))
                                          for n in ("A", "b", "Fc", "v_s", "Ctm", "kq", "Ps", "tau", "K"))
    m, theta3 = float(plant.m), float(plant.theta3)
    amp, w = float(REF.amplitude), 2 * np.pi * float(REF.freq_hz)

    def ref(t):
        s, c = np.sin(w * t), np.cos(w * t)
        return np.array([amp * s, amp * w * c, -amp * w**2 * s, -amp * w**3 * c, amp * w**4 * s])

    def g3(x3, xv):  # the true orifice (3): drop clipped at 0 (never reached here, |P_L| << Ps)
        return kq * np.sqrt(max(Ps - np.sign(xv) * x3, 0.0))

    def x_v(y):
        return y[3] / g3(y[2], y[3])  # sgn(Q_L) = sgn(x_v)

    def rhs(t, y):
        x1, x2, x3, QL, xi = y[:5]
        xv = x_v(y)
        r = ref(t)
        out = law((x1, x2, x3, xv), xi, y[5:8], r)
        dx3 = theta3 * (-A * x2 - Ctm * x3 + QL)
        dxv = (-xv + K * out["u"]) / tau
        dQL_dx3 = -xv * kq * np.sign(xv) / (2.0 * np.sqrt(Ps - np.sign(xv) * x3))
        return [x2, (A * x3 - b * x2 - Fc * np.tanh(x2 / v_s)) / m + d, dx3, dQL_dx3 * dx3 + g3(x3, xv) * dxv,
                x1 - r[0], *out["theta_hat_dot"]]

    def y0(x0, theta_hat0):
        return np.array([x0[0], x0[1], x0[2], g3(x0[2], x0[3]) * x0[3], 0.0, *theta_hat0])

    return rhs, y0, x_v


def test_closed_loop_scipy_on_symbolic_law_matches_simulate(oracle, model, bounds):
    # Gamma x 100 (as test_closed_loop's Theorem 1 B test): all three estimates move within 0.2 s
    gains = ej.ARCGains(kI=100.0, gamma=100.0 * np.asarray(ej.ARCGains().gamma))
    plant = ej.replace(model, m=50.0, beta_e=1.6e8)   # true theta = (0.02, 1.5, 3.2e12)
    d = 1.5
    theta_hat0 = np.array([1 / 35.0, 2.0, 5e12])
    x0 = np.array([0.002, 0.25, 1e5, 2e-5])          # off the reference: a real transient (V4(0) > 0)
    ts = np.linspace(0.0, 0.2, 21)
    t0 = time.perf_counter()
    sol = ej.simulate(plant, model, gains, bounds, REF, t_final=0.2, theta_hat0=theta_hat0, solver="dopri8",
                      rtol=1e-10, atol=1e-10, disturbance=ej.ConstantDisturbance(d), x0=x0, controller=ej.ARC,
                      plant_friction="tanh", init_trajectory=False, ts=ts, max_steps=1_000_000)
    x_sim, th_sim = np.asarray(sol.x), np.asarray(sol.theta_hat)
    t1 = time.perf_counter()
    assert int(sol.status) == 0

    rhs, y0, x_v = _ode_on_symbolic_law(plant, model, gains, bounds, d)
    theta_width = np.asarray(bounds.theta_max) - np.asarray(bounds.theta_min)
    y_scale = np.array([1e-2, 1e-1, 1e6, 2e-5, 1e-3, *theta_width])  # ej.STATE_SCALES, Q_L for x_v
    res = solve_ivp(rhs, (0.0, 0.2), y0(x0, theta_hat0), method="DOP853", rtol=1e-10, atol=1e-10 * y_scale,
                    t_eval=ts)
    t2 = time.perf_counter()
    assert res.status == 0, res.message
    x_ref = np.column_stack([res.y[:3].T, [x_v(y) for y in res.y.T]])
    th_ref = res.y[5:8].T

    x_scale = np.array([1e-2, 1e-1, 1e6, 1e-5])  # x_L 1 cm, v 0.1 m/s, P_L 1 MPa, x_v 10 um
    x_err = np.max(np.abs(x_sim - x_ref) / x_scale, axis=0)
    th_err = np.max(np.abs(th_sim - th_ref) / theta_width, axis=0)
    print(f"\nclosed loop: simulate {t1 - t0:.1f} s, SciPy {t2 - t1:.1f} s ({res.nfev} law evaluations); "
          f"max |dx|/scale {x_err}, max |d theta_hat|/width {th_err}")
    # both integrations carry ~1e-9 of their scale (observed <= 5e-9, on x_v); 1e-7 leaves a margin of 20
    assert np.all(x_err <= 1e-7) and np.all(th_err <= 1e-7), (x_err, th_err)
    # the run is not trivial: the estimates moved and the loop tracks
    assert np.all(np.abs(th_sim[-1] - theta_hat0) > 1e-5 * theta_width)
    assert np.all(np.abs(x_sim[-5:, 0] - [REF(t)[0] for t in ts[-5:]]) < 1e-3)


def test_symbolic_flop_count_is_reported(oracle, record_property):
    count = sl.symbolic_flop_count()
    print(f"\nsymbolic law, sympy.count_ops after cse: u {count['u']}, all outputs {count['all']} "
          "(autodiff law: 1606)")
    record_property("symbolic_ops_u", count["u"])
    record_property("symbolic_ops_all", count["all"])
    assert isinstance(count["u"], int) and isinstance(count["all"], int)
    assert 0 < count["u"] <= count["all"]
