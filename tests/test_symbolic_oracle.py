"""The autodiff ARC law against an independent symbolic derivation (tests/symbolic_law.py).

* Pointwise: ``ej.arc_control`` (jit + vmap) and the SymPy-derived law agree on
  u, theta_hat_dot and V4 at 4 x 1024 random states -- random gains around the
  defaults in log space with kI > 0, estimates inside Omega_theta, inside the
  projection's band and past it, both signs of x_v (and x_v = 0, and the
  pressure-drop floor), for each of ARC, DRC, AC and ARC_PRACTICAL.
* Closed loop: SciPy's DOP853 on the symbolic law plus the plant equations
  reproduces ``ej.simulate(..., solver="dopri8")`` in the matched setting.
* The symbolic law's operation count (sympy.count_ops after cse) is reported.

Tolerance.  Each quantity q must satisfy
    |q_autodiff - q_symbolic| <= 1e-10 |q_symbolic|
at every state, inside the projection's bands included: near a band's
outer end (y -> 1) pi' ~ 35 (1 - y)^4 and pi'' ~ (1 - y)^3 are tiny, and
both sides evaluate them to a few ulps relative (ehs_jax.controllers._projection in its
factored forms, the oracle in SymPy's factored ones), which
test_projection_matches_oracle checks directly.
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


def _in_band(theta_hat, bounds) -> np.ndarray:
    """Where an estimate lies strictly inside a projection band (pi' and pi'' not exact there)."""
    lo, hi, eps = (np.asarray(a, float) for a in (bounds.theta_min, bounds.theta_max, bounds.eps_theta))
    return ((theta_hat > lo - 2 * eps) & (theta_hat < lo)) | ((theta_hat > hi) & (theta_hat < hi + 2 * eps))


def _oracle_outputs(o: dict) -> dict:
    return {"u": o["u"], "theta_hat_dot": o["theta_hat_dot"], "V4": o["V4"]}


def compare_with_oracle(law, config, model, bounds, seed: int, n: int = N_STATES) -> dict:
    """Max discrepancies of ``law`` (as :func:`_production_law`) against the oracle at n random states.

    Returns {quantity: {"rel": max relative error, "rel_in_band": the same
    over states with an estimate in a projection band, "in_band_count": how
    many such states}} for u, theta_hat_dot (per component, maximum taken)
    and V4.
    """
    rng = np.random.default_rng(seed)
    x, xi, th, r = _random_states(rng, n, model, bounds)
    g = _random_gains(rng, n)
    u, thd, V4 = batched(law)(x, xi, th, r, g, model, bounds, config)
    got = {"u": np.asarray(u), "theta_hat_dot": np.asarray(thd), "V4": np.asarray(V4)}

    params = sl.params_from(model, ej.ARCGains(), bounds, config)
    params.update({k: v for k, v in g.items() if k not in ("gamma", "filter_pole")})
    params.update({f"gamma{i + 1}": g["gamma"][:, i] for i in range(3)})
    want = _oracle_outputs(sl.law_at_projection(x, xi, r, sl.projection_values(th, params), params))

    in_band = np.any(_in_band(th, bounds), axis=1)
    stats = {}
    for q in want:
        assert np.all(np.isfinite(want[q])) and np.all(np.isfinite(got[q])), q
        err, scale = np.abs(got[q] - want[q]), np.abs(want[q])
        rel = np.where(err > 0, err / np.where(scale > 0, scale, np.finfo(float).tiny), 0.0)
        rel = rel if rel.ndim == 1 else rel.max(axis=-1)
        stats[q] = {"rel": float(rel.max()), "rel_in_band": float(rel[in_band].max()),
                    "in_band_count": int(in_band.sum())}
    return stats


# ---------------------------------------------------------------- tests

def test_projection_matches_oracle(oracle, bounds, rng):
    """The oracle's Piecewise pi, pi', pi'' against ehs_jax.smooth_projection and its jax derivatives.

    Both evaluate pi' and pi'' in factored forms, so they agree to a few ulps
    relative everywhere, the bands' outer ends (pi' ~ 35 (1 - y)^4) included.
    """
    th = _random_theta_hat(rng, 4096, bounds)

    # the bounds are arguments, as in the law: as compile-time constants XLA
    # would turn / (2 eps) into * (1 / (2 eps)), an ulp off in y, and near
    # y = 1 an ulp in y is 4 / (1 - y) ulps in pi' (the oracle divides)
    @jax.jit
    @functools.partial(jax.vmap, in_axes=(0, None, None, None))
    def jax_projection(t, lo, hi, eps):  # (3,) -> (3, 3): component, derivative order
        rows = []
        for i in range(3):
            pi = lambda s, i=i: ej.smooth_projection(s, lo[i], hi[i], eps[i])
            d1 = jax.grad(pi)
            rows.append(jnp.stack([pi(t[i]), d1(t[i]), jax.grad(d1)(t[i])]))
        return jnp.stack(rows)

    jax_vals = np.asarray(jax_projection(jnp.asarray(th), *(jnp.asarray(a) for a in
                                                            (bounds.theta_min, bounds.theta_max, bounds.eps_theta))))
    params = sl.params_from(ej.PlantParams(), ej.ARCGains(), bounds, ej.ARC)
    mine = sl.projection_values(th, params)
    err = np.abs(jax_vals - mine)
    # a few ulps each (the oracle's pi itself is a power-basis sum: up to ~7 eps off, against the
    # exact value at the same theta_hat); exact zeros (pi'' inside Omega_theta, pi' and pi'' past
    # the band) must match exactly
    np.testing.assert_array_less(err, 16 * np.finfo(float).eps * np.abs(mine) + 1e-300)
    assert oracle.pi_order == sl.PI_ORDER == 2  # u contains pi'' (design notes: pi must be at least C^2)
    in_band = _in_band(th, bounds)
    rel = err[in_band] / np.abs(mine[in_band])
    print("\nprojection in the bands: max relative error of pi, pi', pi'' "
          + ", ".join(f"{e:.1e}" for e in rel.max(axis=0))
          + f"; min |pi'| {np.abs(mine[in_band][:, 1]).min():.1e}")


@pytest.mark.parametrize("name", list(CONFIGS))
def test_symbolic_law_matches_autodiff_law(name, oracle, model, bounds):
    stats = compare_with_oracle(_production_law, CONFIGS[name], model, bounds, seed=SEEDS[name])
    print(f"\n{name}: " + "; ".join(f"{q}: rel {s['rel']:.1e} (in a band {s['rel_in_band']:.1e}, "
                                   f"{s['in_band_count']} states)" for q, s in stats.items()))
    for q, s in stats.items():
        assert s["rel"] <= RTOL, (q, s)
        assert s["in_band_count"] >= 200  # the bands, where pi' and pi'' are tiny, are exercised


def test_lyapunov_V4_function_matches_oracle(oracle, model, bounds, rng):
    """ej.lyapunov_V4 (the differentiable V4 of tuning) equals the oracle's V4 (39)."""
    x, xi, th, r = _random_states(rng, 256, model, bounds)  # estimates in the bands and past them too
    g = _random_gains(rng, 256)
    V4_fn = lambda x, xi, th, r, m, gg, b, c: (ej.lyapunov_V4(x, xi, th, r, m, gg, b, c),) * 3
    V4 = batched(V4_fn)(x, xi, th, r, g, model, bounds, ej.ARC)[2]
    params = sl.params_from(model, ej.ARCGains(), bounds, ej.ARC)
    params.update({k: v for k, v in g.items() if k not in ("gamma", "filter_pole")})
    params.update({f"gamma{i + 1}": g["gamma"][:, i] for i in range(3)})
    np.testing.assert_allclose(np.asarray(V4), sl.symbolic_law(x, xi, th, r, params)["V4"], rtol=RTOL)


def _ode_on_symbolic_law(plant, model, gains, bounds, d: float):
    """The matched closed loop (reduced valve, tanh friction, constant d) on the symbolic law.

    Integrated coordinates y = (x_L, v, P_L, Q_L, xi, theta_hat (3)).  Q_L
    replaces x_v for the same reason as in ehs_jax.simulation._loop: u, hence x_v', jumps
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
          "(autodiff law: 1594)")
    record_property("symbolic_ops_u", count["u"])
    record_property("symbolic_ops_all", count["all"])
    assert isinstance(count["u"], int) and isinstance(count["all"], int)
    assert 0 < count["u"] <= count["all"]
