"""Plant equations against independent references: SciPy Radau, closed forms, the paper's poles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import ehs_jax as ej

SCALE4 = np.array([1e-2, 1e-1, 1e6, 1e-4])  # typical magnitudes of (x_L, v, P_L, x_v)


def _u(t):
    return 0.004 + 0.003 * jnp.sin(9.0 * t)  # keeps x_v > 0: no kink of sgn(x_v) in the run


@pytest.fixture(scope="module")
def open_loop():
    p = ej.PlantParams()

    def f(t, x):
        return ej.plant_rhs(x, _u(t), p, 0.3 * jnp.cos(5.0 * t), friction_model="tanh")

    def rk4(x0, t_final, n):
        dt = t_final / n

        def body(x, k):
            return ej.rk4_step(f, k.astype(x.dtype) * dt, x, dt), None

        return jax.lax.scan(body, x0, jnp.arange(n))[0]

    return p, jax.jit(f), jax.jit(rk4, static_argnums=(1, 2))


def test_rk4_is_fourth_order_on_the_reduced_plant_against_radau(open_loop):
    """An integrator test, not an equation test: RK4 and SciPy's Radau integrate the same ``ej.plant_rhs``.

    Catches a wrong RK4 stage or weight (the order drops from 4); a wrong plant
    equation moves both alike, which the closed-form test below and the
    independent loop (tests/oracle_loop.py) catch instead.
    """
    p, f, rk4 = open_loop
    x0 = jnp.array([0.0, 0.0, 0.0, 1e-4])
    T = 0.2
    ref = solve_ivp(lambda t, x: np.asarray(f(t, jnp.asarray(x))), (0.0, T), np.asarray(x0), method="Radau",
                    rtol=1e-12, atol=1e-14 * SCALE4, jac=lambda t, x: np.asarray(jax.jacfwd(f, 1)(t, jnp.asarray(x))))
    assert ref.success
    x_ref = ref.y[:, -1]
    errors = []
    for n in (400, 800, 1600):
        errors.append(np.max(np.abs(np.asarray(rk4(x0, T, n)) - x_ref) / SCALE4))
    assert errors[-1] < 1e-8
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    np.testing.assert_allclose(orders, 4.0, atol=0.3)


def test_plant_rhs_closed_form_terms():
    p = ej.PlantParams()
    x = jnp.array([0.01, 0.2, 1.5e6, 3e-5])
    dx = ej.plant_rhs(x, 0.005, p, d=0.7)
    QL = p.kq * 3e-5 * np.sqrt(p.Ps - 1.5e6)
    np.testing.assert_allclose(dx, [0.2, (p.A * 1.5e6 - p.b * 0.2 - p.Fc) / p.m + 0.7,
                                    4 * p.beta_e / p.Vt * (-p.A * 0.2 - p.Ctm * 1.5e6 + QL),
                                    (-3e-5 + p.K * 0.005) / p.tau], rtol=1e-14)
    # reversed valve opening: flow sees Ps + P_L
    xr = x.at[3].set(-3e-5)
    np.testing.assert_allclose(ej.load_flow(1.5e6, -3e-5, p), -p.kq * 3e-5 * np.sqrt(p.Ps + 1.5e6), rtol=1e-14)
    assert float(ej.plant_rhs(xr, 0.0, p)[1]) == pytest.approx(float(dx[1]) - 0.7)


def test_friction_models():
    p = ej.PlantParams()
    v = jnp.array([-1.0, -1e-3, 0.0, 1e-3, 1.0])
    np.testing.assert_allclose(ej.friction(v, p, "coulomb"), [-10, -10, 0, 10, 10])
    np.testing.assert_allclose(ej.friction(v, p, "tanh"), 10 * np.tanh(v / 0.01), rtol=1e-14)
    gap = np.max(np.abs(ej.friction(v, p, "coulomb") - ej.friction(v, p, "tanh")))
    assert gap <= p.Fc  # the Coulomb-vs-tanh gap is bounded by Fc (Fc/m in d~)
    with pytest.raises(ValueError, match="friction"):
        ej.friction(v, p, "viscous")


def test_stribeck_friction_is_simscapes_translational_friction():
    p = ej.PlantParams()
    v = np.concatenate([-np.logspace(-6, 0, 200)[::-1], [0.0], np.logspace(-6, 0, 200)])
    # Simscape's law written out independently: v_St = sqrt(2) v_brk, v_Coul = v_brk / 10
    v_st, v_coul = np.sqrt(2.0) * p.v_brk, p.v_brk / 10.0
    want = (np.sqrt(2 * np.e) * (p.F_brk - p.Fc) * np.exp(-((v / v_st) ** 2)) * v / v_st
            + p.Fc * np.tanh(v / v_coul))
    got = np.asarray(ej.friction(jnp.asarray(v), p, "stribeck"))
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    assert np.array_equal(got, -got[::-1])                    # odd in v
    # the breakaway peak: F_brk at v_brk (tanh(10) = 1 - 4e-9), Fc beyond the hump
    assert float(ej.friction(p.v_brk, p)) == pytest.approx(p.F_brk, rel=1e-7)
    fine = np.linspace(0.0, 0.01, 100001)
    peak = np.asarray(ej.friction(jnp.asarray(fine), p))
    assert fine[np.argmax(peak)] == pytest.approx(p.v_brk, rel=2e-3) and peak.max() <= p.F_brk
    assert float(ej.friction(0.05, p)) == pytest.approx(p.Fc, rel=1e-12)
    # smooth through v = 0 (what an error-controlled solver needs): the slope there in closed form
    slope = float(jax.grad(lambda s: ej.friction(s, p))(0.0))
    assert slope == pytest.approx(np.sqrt(2 * np.e) * (p.F_brk - p.Fc) / v_st + p.Fc / v_coul, rel=1e-12)
    # every law stays within friction_bound of the controller's tanh model (it enters d~ / m)
    for law in ("stribeck", "coulomb", "tanh"):
        gap = np.max(np.abs(np.asarray(ej.friction(jnp.asarray(v), p, law)) - np.asarray(ej.friction(jnp.asarray(v), p, "tanh"))))
        assert gap <= float(p.friction_bound), law
    with pytest.raises(ValueError, match="F_brk"):
        ej.PlantParams(F_brk=5.0)                             # breakaway below Coulomb
    with pytest.raises(ValueError, match="v_brk"):
        ej.PlantParams(v_brk=0.0)


def test_pressure_beyond_supply_gives_zero_flow_not_nan():
    p = ej.PlantParams()
    assert float(ej.load_flow(8e6, 1e-4, p)) == 0.0
    assert np.all(np.isfinite(np.asarray(ej.plant_rhs(jnp.array([0.0, 0.0, 8e6, 1e-4]), 0.0, p))))
    # and its derivative is zero there, not NaN: a run that reaches the force limit keeps a gradient
    for P_L in (8e6, float(p.Ps)):
        x = jnp.array([0.0, 0.1, P_L, 1e-4])
        _, tangent = jax.jvp(lambda x: ej.plant_rhs(x, 0.0, p), (x,), (jnp.ones(4),))
        assert np.all(np.isfinite(np.asarray(tangent))), P_L
        assert float(jax.grad(ej.load_flow)(P_L, 1e-4, p)) == 0.0
    # below supply the slope is the closed form d/dP_L kq sqrt(Ps - P_L) x_v
    P_L, x_v = 3e6, 1e-4
    slope = -float(p.kq) * x_v / (2.0 * np.sqrt(float(p.Ps) - P_L))
    assert float(jax.grad(ej.load_flow)(P_L, x_v, p)) == pytest.approx(slope, rel=1e-12)


def test_full_valve_matches_the_papers_transfer_function():
    p = ej.PlantParams()
    # valve block of the Jacobian: companion matrix of s^3 + 4092 s^2 + 2.62e7 s + 4.03e9
    jac = jax.jacfwd(lambda x: ej.plant_rhs_full(x, 0.0, p))(jnp.zeros(6))
    poles = np.sort_complex(np.linalg.eigvals(np.asarray(jac[3:, 3:])))
    # the paper: complex pair at -1761.6 +- 4740.7j, real pole at -157.3
    np.testing.assert_allclose(poles, np.sort_complex(np.roots([1.0, p.valve_a2, p.valve_a1, p.valve_a0])),
                               rtol=1e-9)
    # The paper quotes -157.3 and -1761.6 +- 4740.7j; its rounded coefficients
    # give -157.5 and -1967.2 +- 4659.4j.  The real pole, which the reduced
    # model (5) keeps, agrees to 0.2 %; the fast pair is neglected by design.
    real = poles[np.abs(poles.imag) < 1e-6].real
    assert real == pytest.approx(-157.3, rel=2e-3)
    assert 1.0 / p.tau == pytest.approx(157.3, rel=2e-3)
    assert np.min(np.abs(poles[np.abs(poles.imag) >= 1e-6])) > 10 * abs(real[0])
    # DC gain 1.31e8 / 4.03e9 equals the reduced model's K to 0.4 %
    assert p.valve_b0 / p.valve_a0 == pytest.approx(p.K, rel=4e-3)


def test_full_valve_step_response_matches_closed_form():
    p = ej.PlantParams()
    f = jax.jit(lambda t, x: ej.plant_rhs_full(x, 0.01, p))
    sol = solve_ivp(lambda t, xv: np.asarray(f(t, jnp.asarray(np.r_[0.0, 0.0, 0.0, xv])))[3:], (0, 0.05), np.zeros(3), method="Radau", rtol=1e-11, atol=1e-16, dense_output=True)
    # partial fractions of b0 u / (s (s^3 + a2 s^2 + a1 s + a0))
    den = np.array([1.0, p.valve_a2, p.valve_a1, p.valve_a0])
    roots = np.roots(den)
    t = np.linspace(0.0, 0.05, 11)
    xv = p.valve_b0 * 0.01 / p.valve_a0 * np.ones_like(t)
    for rt in roots:
        residue = p.valve_b0 * 0.01 / (rt * np.polyval(np.polyder(den), rt))
        xv = xv + (residue * np.exp(rt * t)).real
    np.testing.assert_allclose(sol.sol(t)[0], xv, rtol=1e-7, atol=1e-13)


def test_coulomb_plant_through_velocity_and_spool_reversals_matches_scipy_with_events():
    # sgn(v) and sgn(x_v) both switch in this run; SciPy restarts Radau at every switch (events),
    # each piece with the signs frozen, so its reference is smooth on every piece.  RK4 steps
    # across the switches (first order there).
    p = ej.PlantParams()
    u = lambda t: 0.006 * jnp.sin(2 * jnp.pi * 6.0 * t)
    x0, T = np.array([0.0, 0.05, 1e6, 1e-5]), 0.2
    f = jax.jit(lambda t, x: ej.plant_rhs(x, u(t), p, 0.0, friction_model="coulomb"))

    @jax.jit
    def frozen(t, x, sv, sx):
        """The plant with sgn(v) = sv and sgn(x_v) = sx held (F_c sgn(v) and the orifice's sign)."""
        F = p.Fc * sv
        dP = p.theta3 * (-p.A * x[1] - p.Ctm * x[2] + p.kq * x[3] * jnp.sqrt(jnp.maximum(p.Ps - sx * x[2], 0.0)))
        return jnp.stack([x[1], (p.A * x[2] - p.b * x[1] - F) / p.m, dP, (-x[3] + p.K * u(t)) / p.tau])

    def run_rk4(n):
        dt = T / n
        body = lambda x, k: (ej.rk4_step(f, k.astype(x.dtype) * dt, x, dt), None)
        return jax.lax.scan(body, jnp.asarray(x0), jnp.arange(n))[0]

    t, x, signs, switches = 0.0, x0.copy(), np.sign(x0[[1, 3]]), 0
    while t < T and switches < 100:
        sv, sx = signs
        events = [lambda t, x: x[1], lambda t, x: x[3]]
        for ev, sign in zip(events, signs):
            ev.terminal, ev.direction = True, -sign  # leaving the current sign only: no re-trigger at t0
        sol = solve_ivp(lambda t, y: np.asarray(frozen(t, jnp.asarray(y), sv, sx)), (t, T), x, method="Radau",
                        rtol=1e-11, atol=1e-13 * SCALE4, events=events)
        assert sol.status in (0, 1)
        t, x = sol.t[-1], sol.y[:, -1].copy()
        for i, hit in enumerate(sol.t_events):
            if hit.size:  # a transversal crossing: flip that sign and go on from the root
                signs[i] = -signs[i]
                switches += 1
    assert t == T and switches >= 4, (t, switches, x)  # both v and x_v reverse, more than once
    # the frozen-sign rhs is the plant's own wherever the signs are those of the state
    y = jnp.asarray([0.0, -0.02, 5e5, 2e-5])
    np.testing.assert_allclose(frozen(0.1, y, -1.0, 1.0), f(0.1, y), rtol=1e-14)
    errors = [np.max(np.abs(np.asarray(run_rk4(n)) - x) / SCALE4) for n in (20_000, 80_000)]
    # converges to the event-located reference across the 4 switches (observed 5.0e-6, then 7.1e-7)
    assert errors[1] < 2e-6 and errors[1] < errors[0] / 2, errors
