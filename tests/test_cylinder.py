"""The two-chamber cylinder (ehs_jax.cylinder) against independent references.

* the paper's reduced model (6)-(3) of ehs_jax.plant, which the two-chamber
  plant must reproduce point by point under the reduction's conditions;
* closed forms: the orifice's laminar-turbulent law, the valve's port signs,
  the hydraulic natural frequency sqrt(4 beta_e A^2 / (m Vt)), the
  oil-air mixture's thermodynamics (-v / (dv/dP) by jax.grad);
* a conservation law: with the ports shut and no leakage each chamber's mass
  V_i / specific_volume(P_i) is constant along a SciPy DOP853 trajectory;
* the eigenvalues of the linearization (jax.jacfwd + numpy.linalg.eigvals).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

import ehs_jax as ej

EPS = np.finfo(float).eps
SCALE5 = np.array([1e-2, 1e-1, 1e6, 1e6, 1e-4])  # typical magnitudes of (x_L, v, P1, P2, x_v)


def _reduced_pair(cyl, p=None):
    """The paper's PlantParams that the two-chamber plant reduces to: Ps - P_r, Ctm = C_in + C_ext / 2."""
    p = ej.PlantParams() if p is None else p
    return ej.replace(p, Ps=p.Ps - cyl.P_r, Ctm=cyl.C_in + cyl.C_ext / 2.0)


def _random_states(rng, n, p, cyl, x_v_min=0.0):
    """n random (P_L, v, x_v, x_v', x_v'', u, d) with |P_L| < 0.98 (Ps - P_r), |x_v| in [x_v_min, 5e-4]."""
    Ps_r = p.Ps - cyl.P_r
    P_L = rng.uniform(-0.98, 0.98, n) * Ps_r
    v = rng.uniform(-0.3, 0.3, n)
    x_v = rng.choice([-1.0, 1.0], n) * rng.uniform(x_v_min, 5e-4, n)
    x_v1 = rng.uniform(-0.5, 0.5, n)
    x_v2 = rng.uniform(-2e3, 2e3, n)
    u = rng.uniform(-0.03, 0.03, n)
    d = rng.uniform(-2.0, 2.0, n)
    return P_L, v, x_v, x_v1, x_v2, u, d


# ---------------------------------------------------------------------------------------------------------------------
# 1. pointwise reduction to the paper's model


def test_reduces_pointwise_to_the_papers_model(rng):
    """alpha = 1, centred, V_i = Vt/2, no air, tiny p_cr: (dP1 - dP2) is the paper's dP_L of (6)-(3)."""
    p = ej.PlantParams()
    cyl = ej.CylinderParams(air_fraction=0.0, dp_laminar=1e-3)
    pr = _reduced_pair(cyl, p)
    assert float(cyl.V1_0 + cyl.V2_0) == p.Vt
    n = 64
    P_L, v, x_v, x_v1, x_v2, u, d = _random_states(rng, n, p, cyl)
    P1, P2 = ej.chamber_pressures(jnp.asarray(P_L), p, cyl)
    zeros = jnp.zeros(n)
    x7 = jnp.stack([zeros, jnp.asarray(v), P1, P2, jnp.asarray(x_v), jnp.asarray(x_v1), jnp.asarray(x_v2)], axis=1)
    x6 = jnp.stack([zeros, jnp.asarray(v), jnp.asarray(P_L), jnp.asarray(x_v), jnp.asarray(x_v1),
                    jnp.asarray(x_v2)], axis=1)
    rhs7 = jax.vmap(lambda x, uu, dd: ej.plant_rhs_two_chamber(x, uu, p, cyl, dd, friction_model="tanh"))
    rhs6 = jax.vmap(lambda x, uu, dd: ej.plant_rhs_full(x, uu, pr, dd, friction_model="tanh"))
    f7 = np.asarray(rhs7(x7, jnp.asarray(u), jnp.asarray(d)))
    f6 = np.asarray(rhs6(x6, jnp.asarray(u), jnp.asarray(d)))

    # dP_L: the laminar correction is (1e-3 / 3.4e4)^2 / 4 < 1e-15 here, and the port drops Ps - P1, P2 - P_r
    # carry P1's rounding (~1e-9 Pa) over drops >= 6.8e4 Pa; 1e-12 of the sum of the terms' magnitudes
    # leaves ~100x margin over that round-off and catches any wrong factor.
    QL = np.asarray(ej.load_flow(jnp.asarray(P_L), jnp.asarray(x_v), pr))
    term_scale = pr.theta3 * (np.abs(p.A * v) + pr.Ctm * np.abs(P_L) + np.abs(QL))
    err_PL = np.abs((f7[:, 2] - f7[:, 3]) - f6[:, 2]) / term_scale
    assert np.max(err_PL) < 1e-12, np.max(err_PL)
    # dx_L = v and the valve (4): the same expression of the same numbers, so equal to the last bit
    np.testing.assert_array_equal(f7[:, 0], f6[:, 0])
    np.testing.assert_allclose(f7[:, 4:], f6[:, 3:], rtol=4 * EPS, atol=0)
    # dv: A (P1 - P2) vs A P_L differ by P1's rounding (~1e-9 Pa); relative to the force terms' scale
    force_scale = (p.A * np.abs(P_L) + p.b * np.abs(v) + p.Fc) / p.m + np.abs(d)
    assert np.max(np.abs(f7[:, 1] - f6[:, 1]) / force_scale) < 1e-14

    # the (5,) state with the reduced valve (5) against plant_rhs on (x_L, v, P_L, x_v)
    rhs5 = jax.vmap(lambda x, uu, dd: ej.plant_rhs_two_chamber(x, uu, p, cyl, dd, friction_model="tanh"))
    rhs4 = jax.vmap(lambda x, uu, dd: ej.plant_rhs(x, uu, pr, dd, friction_model="tanh"))
    f5 = np.asarray(rhs5(x7[:, :5], jnp.asarray(u), jnp.asarray(d)))
    f4 = np.asarray(rhs4(x6[:, :4], jnp.asarray(u), jnp.asarray(d)))
    assert np.max(np.abs((f5[:, 2] - f5[:, 3]) - f4[:, 2]) / term_scale) < 1e-12
    np.testing.assert_array_equal(f5[:, 0], f4[:, 0])
    np.testing.assert_array_equal(f5[:, 4], f4[:, 3])        # (-x_v + K u) / tau, same expression
    assert np.max(np.abs(f5[:, 1] - f4[:, 1]) / force_scale) < 1e-14

    # mean pressure: with C_ext = 0 the ports pass equal and opposite flows, A v and C_in cancel, P1 + P2 is
    # constant.  Round-off: P1's rounding over the drop (< 1.4e-14) and the cancellation of the terms, so
    # 1e-13 of beta/V (|Q1| + |A v| + |C_in P_L|), which bounds |dP1|.
    cyl0 = ej.replace(cyl, C_ext=0.0)
    f0 = np.asarray(jax.vmap(lambda x, uu: ej.plant_rhs_two_chamber(x, uu, p, cyl0, friction_model="tanh"))(
        x7, jnp.asarray(u)))
    Q1, _ = ej.port_flows(P1, P2, jnp.asarray(x_v), p, cyl0)
    dP1_scale = p.beta_e / cyl.V1_0 * (np.abs(np.asarray(Q1)) + p.A * np.abs(v) + cyl.C_in * np.abs(P_L))
    assert np.all(np.abs(f0[:, 2]) <= dP1_scale * (1 + 1e-12))
    err_mean = np.abs(f0[:, 2] + f0[:, 3]) / dP1_scale
    assert np.max(err_mean) < 1e-13, np.max(err_mean)
    assert np.median(np.abs(f0[:, 2]) / dP1_scale) > 0.1      # dP1 itself is not ~0: the check is not vacuous


# ---------------------------------------------------------------------------------------------------------------------
# 2. the laminar transition


def test_laminar_transition_error_of_the_reduction_is_the_stated_bound(rng):
    """Default p_cr = 1e4 Pa: dP_L's flow term misses (3) by 1 - (1 + (p_cr/dp)^2)^(-1/4) <= (p_cr/dp)^2 / 4."""
    p = ej.PlantParams()
    cyl = ej.CylinderParams(air_fraction=0.0)                  # dp_laminar = 1e4 (default)
    pr = _reduced_pair(cyl, p)
    n = 64
    P_L, v, x_v, _, _, u, d = _random_states(rng, n, p, cyl, x_v_min=1e-4)  # the flow term dominates round-off
    v = v / 3.0
    P1, P2 = ej.chamber_pressures(jnp.asarray(P_L), p, cyl)
    x5 = jnp.stack([jnp.zeros(n), jnp.asarray(v), P1, P2, jnp.asarray(x_v)], axis=1)
    x4 = jnp.stack([jnp.zeros(n), jnp.asarray(v), jnp.asarray(P_L), jnp.asarray(x_v)], axis=1)
    f5 = np.asarray(jax.vmap(lambda x, uu: ej.plant_rhs_two_chamber(x, uu, p, cyl, friction_model="tanh"))(
        x5, jnp.asarray(u)))
    f4 = np.asarray(jax.vmap(lambda x, uu: ej.plant_rhs(x, uu, pr, friction_model="tanh"))(x4, jnp.asarray(u)))
    QL = np.asarray(ej.load_flow(jnp.asarray(P_L), jnp.asarray(x_v), pr))
    observed = -((f5[:, 2] - f5[:, 3]) - f4[:, 2]) / (pr.theta3 * QL)   # relative shortfall of the flow term
    # The port drop: supply -> the chamber being filled, = (Ps - P_r - sgn(x_v) P_L) / 2 on both ports.
    dp = (p.Ps - cyl.P_r - np.sign(x_v) * P_L) / 2.0
    bound = (cyl.dp_laminar / dp) ** 2 / 4.0
    # Round-off of `observed` is ~1e-15 (|A v| <~ |Q_L| here) against bounds of 5.6e-7 .. 5.4e-3 (dp >= 6.8e4 Pa).
    assert np.all(observed <= 1.01 * bound), np.max(observed / bound)
    assert np.all(observed >= 0.5 * bound), np.min(observed / bound)   # a wrong exponent of p_cr/dp fails
    # ... and it is exactly the closed form (1 - (1 + r^2)^(-1/4)): 1e-6 relative covers the ~1e-15 absolute
    # round-off over the smallest shortfall (~6e-7)
    exact = -np.expm1(-0.25 * np.log1p((cyl.dp_laminar / dp) ** 2))
    np.testing.assert_allclose(observed, exact, rtol=1e-6)


def test_orifice_flow_is_odd_laminar_at_zero_turbulent_far_off_and_c1():
    """orifice_flow against k x sgn(dp) sqrt|dp|, its laminar slope k x / sqrt(p_cr) and its closed-form derivative."""
    k, x, pcr = 5.5e-4, 3e-4, 1e4
    flow = lambda dp: ej.orifice_flow(x, dp, k, pcr)  # noqa: E731
    dp = jnp.concatenate([-jnp.logspace(-2, 8, 101), jnp.zeros(1), jnp.logspace(-2, 8, 101)])
    q = np.asarray(flow(dp))
    np.testing.assert_array_equal(q[:101], -q[102:])       # odd, exactly: dp enters as dp and dp^2
    assert q[101] == 0.0 and np.all(np.sign(q) == np.sign(np.asarray(dp)))
    # laminar: slope at 0 equals k x / sqrt(p_cr) (jax.grad at the point the turbulent law is singular)
    slope0 = float(jax.grad(flow)(0.0))
    assert slope0 == pytest.approx(k * x / np.sqrt(pcr), rel=4 * EPS)
    # turbulent asymptote: the relative shortfall is 1 - (1 + r^2)^(-1/4) in ((r^2/4)(1 - 5 r^2/8), r^2/4]
    big = np.logspace(np.log10(30 * pcr), 8, 50)
    for sgn in (1.0, -1.0):
        qt = np.asarray(flow(jnp.asarray(sgn * big)))
        short = 1.0 - qt / (k * x * sgn * np.sqrt(big))
        r2 = (pcr / big) ** 2
        assert np.all(short <= r2 / 4 * (1 + 1e-6)) and np.all(short >= r2 / 4 * (1 - 5 * r2 / 8) - 4 * EPS)
    # C^1 across 0: jax.grad equals the closed-form derivative k x (dp^2/2 + c^2) / (dp^2 + c^2)^(5/4)
    # (1e-13: a few ulp of each of the two routes), and central differences (h = 1e-3 p_cr: truncation
    # h^2 |f'''| / 6 ~ 1e-7 of the slope, round-off eps q / h ~ 1e-13).
    grid = jnp.asarray(np.arange(-300, 301) * (pcr / 100))  # 100 Pa steps, exactly 0 in the middle
    g = np.asarray(jax.vmap(jax.grad(flow))(grid))
    gd = np.asarray(grid)
    closed = k * x * (gd ** 2 / 2 + pcr ** 2) / (gd ** 2 + pcr ** 2) ** 1.25
    np.testing.assert_allclose(g, closed, rtol=1e-13)
    h = 1e-3 * pcr
    fd = (np.asarray(flow(grid + h)) - np.asarray(flow(grid - h))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    # no kink at 0: the neighbours +-100 Pa have slope0 (1 - 3 r^2 / 4 + O(r^4)), r = 100 / p_cr = 0.01
    np.testing.assert_allclose(g[299:302:2], slope0 * (1 - 0.75 * (100.0 / pcr) ** 2), rtol=1e-7)
    assert gd[300] == 0.0 and g[300] == slope0
    eps_dp = 1e-9 * pcr
    assert float(jax.grad(flow)(eps_dp)) == pytest.approx(slope0, rel=1e-15)
    assert float(jax.grad(flow)(-eps_dp)) == pytest.approx(slope0, rel=1e-15)


# ---------------------------------------------------------------------------------------------------------------------
# 3. port flow signs


def _orifice(x, dp, k, pcr):
    """The port law written out: k x dp / (dp^2 + p_cr^2)^(1/4)."""
    return k * x * dp / (dp * dp + pcr * pcr) ** 0.25


def test_port_flow_signs_of_the_critical_centre_valve():
    """x_v > 0: supply -> 1, 2 -> return; x_v < 0 the reverse; reversed flow above supply; saturation at x_v_max."""
    p, cyl = ej.PlantParams(), ej.CylinderParams()
    k, pcr, Ps, Pr = np.sqrt(2.0) * p.kq, cyl.dp_laminar, p.Ps, cyl.P_r
    P1, P2 = 4.5e6, 2.5e6
    xv = 2e-4
    Q1, Q2 = (float(q) for q in ej.port_flows(P1, P2, xv, p, cyl))
    assert Q1 > 0 and Q2 < 0
    # the written-out law, 1e-14: a few ulp of the same arithmetic in a different order
    assert Q1 == pytest.approx(_orifice(xv, Ps - P1, k, pcr), rel=1e-14)
    assert Q2 == pytest.approx(-_orifice(xv, P2 - Pr, k, pcr), rel=1e-14)
    Q1, Q2 = (float(q) for q in ej.port_flows(P1, P2, -xv, p, cyl))
    assert Q1 < 0 and Q2 > 0
    assert Q1 == pytest.approx(-_orifice(xv, P1 - Pr, k, pcr), rel=1e-14)
    assert Q2 == pytest.approx(_orifice(xv, Ps - P2, k, pcr), rel=1e-14)
    Q1, Q2 = (float(q) for q in ej.port_flows(P1, P2, 0.0, p, cyl))
    assert Q1 == 0.0 and Q2 == 0.0
    # chamber 1 above supply: oil goes back into the supply line (not clipped to 0)
    Q1, _ = (float(q) for q in ej.port_flows(Ps + 1e6, P2, xv, p, cyl))
    assert Q1 < 0 and Q1 == pytest.approx(-_orifice(xv, 1e6, k, pcr), rel=1e-14)
    # chamber 2 below the return line: return -> chamber 2
    _, Q2 = (float(q) for q in ej.port_flows(P1, 1e5, xv, p, cyl))
    assert Q2 > 0 and Q2 == pytest.approx(_orifice(xv, Pr - 1e5, k, pcr), rel=1e-14)
    # spool stroke: beyond x_v_max the openings are those at +-x_v_max, exactly (a clip)
    xm = cyl.x_v_max
    for sgn in (1.0, -1.0):
        at_max = [float(q) for q in ej.port_flows(P1, P2, sgn * xm, p, cyl)]
        for beyond in (1.01 * xm, 2 * xm, 10 * xm):
            assert [float(q) for q in ej.port_flows(P1, P2, sgn * beyond, p, cyl)] == at_max
        inside = [float(q) for q in ej.port_flows(P1, P2, sgn * 0.9 * xm, p, cyl)]
        np.testing.assert_allclose(inside, 0.9 * np.asarray(at_max), rtol=1e-14)  # linear in the opening below


# ---------------------------------------------------------------------------------------------------------------------
# 4. bulk modulus


def test_bulk_modulus_is_the_mixtures_thermodynamic_modulus():
    """bulk_modulus = -v / (dv/dP) of specific_volume by jax.grad; beta_e without air; ~P near vacuum; increasing."""
    p = ej.PlantParams()
    P = jnp.logspace(np.log10(200.0), np.log10(2e7), 400)
    for air in (0.0, 0.005, 0.05, 0.3):
        cyl = ej.CylinderParams(air_fraction=air)
        beta = np.asarray(ej.bulk_modulus(P, p, cyl))
        sv = lambda q: ej.specific_volume(q, p, cyl)  # noqa: E731
        ref = -np.asarray(sv(P)) / np.asarray(jax.vmap(jax.grad(sv))(P))
        # both routes sum positive terms (no cancellation): ~1e-15, so 1e-12 is tight
        np.testing.assert_allclose(beta, ref, rtol=1e-12)
        if air == 0.0:
            # beta_e P P / (P P): beta_e up to the rounding of that quotient (observed 1 ulp)
            np.testing.assert_allclose(beta, p.beta_e, rtol=4 * EPS, atol=0)
        else:
            assert np.all(np.diff(beta) > 0)                       # stiffer as the air is compressed
            assert beta[-1] < p.beta_e and beta[0] < 1.5 * float(P[0])
    # the approach to vacuum: beta / P - 1 = v_liquid / v_gas (leading order; corrections P / beta_e <= 5e-6)
    # -- the isothermal gas alone has beta = P; the liquid's volume adds its share
    for air in (0.005, 0.05):
        cyl = ej.CylinderParams(air_fraction=air)
        Pl = np.array([200.0, 400.0, 800.0])
        v_liq = (1 - air) * np.exp(-(Pl - cyl.p_atm) / p.beta_e)
        v_gas = air * cyl.p_atm / Pl
        got = np.asarray(ej.bulk_modulus(jnp.asarray(Pl), p, cyl)) / Pl - 1.0
        np.testing.assert_allclose(got, v_liq / v_gas, rtol=1e-4)
    # with 5 % air: within 4 % of P at 200 Pa, 0 at vacuum and below; a pure liquid keeps beta_e under tension
    cyl = ej.CylinderParams(air_fraction=0.05)
    assert float(ej.bulk_modulus(200.0, p, cyl)) == pytest.approx(200.0, rel=0.04)
    assert float(ej.bulk_modulus(1.0, p, cyl)) == pytest.approx(1.0, rel=1e-3)
    for below in (0.0, -1e5):
        assert float(ej.bulk_modulus(below, p, cyl)) == 0.0
        assert float(ej.bulk_modulus(below, p, ej.CylinderParams(air_fraction=0.0))) == pytest.approx(p.beta_e,
                                                                                                        rel=1e-15)


# ---------------------------------------------------------------------------------------------------------------------
# 5. mass conservation with the ports shut


@pytest.fixture(scope="module")
def shut_ports():
    """Integrate the shut (x_v = u = 0), leak-free plant by SciPy DOP853 from x0 with a jitted rhs (one compile)."""
    p = ej.PlantParams()
    rhs = jax.jit(lambda x, cyl: ej.plant_rhs_two_chamber(x, 0.0, p, cyl))

    def run(air, alpha, v0, T=0.02):
        cyl = ej.CylinderParams(air_fraction=air, alpha=alpha, C_in=0.0, C_ext=0.0)
        ej.check_cylinder(cyl, p)
        x0 = np.array([0.02, v0, 1e6, 3e5, 0.0])
        sol = solve_ivp(lambda t, x: np.asarray(rhs(jnp.asarray(x), cyl)), (0.0, T), x0, method="DOP853",
                        rtol=1e-12, atol=1e-12 * SCALE5, t_eval=np.linspace(0.0, T, 41))
        assert sol.success
        V1, V2 = (np.asarray(V) for V in ej.chamber_volumes(sol.y[0], p, cyl))
        M1 = V1 / np.asarray(ej.specific_volume(jnp.asarray(sol.y[2]), p, cyl))
        M2 = V2 / np.asarray(ej.specific_volume(jnp.asarray(sol.y[3]), p, cyl))
        return sol, M1, M2

    return run


@pytest.mark.parametrize("alpha", [1.0, 0.6])
@pytest.mark.parametrize("air", [0.0, 0.005, 0.05])
def test_chamber_mass_is_conserved_with_the_ports_shut(shut_ports, air, alpha):
    """d/dt (V_i / specific_volume(P_i)) = 0 with x_v = 0 and no leakage: conservation along DOP853."""
    sol, M1, M2 = shut_ports(air, alpha, 0.3)
    assert np.all(sol.y[4] == 0.0)                              # the valve stayed shut
    # DOP853 at rtol 1e-12 keeps each mass to ~5e-13 (observed); a wrong bulk modulus (e.g. one missing
    # the air term, or beta(P) not the specific volume's modulus) breaks it at O(1e-2) and above
    assert np.max(np.abs(M1 / M1[0] - 1)) < 1e-9
    assert np.max(np.abs(M2 / M2[0] - 1)) < 1e-9
    # not vacuous: each pressure moves by more than 10 %
    for P in (sol.y[2], sol.y[3]):
        assert np.ptp(P) > 0.1 * P[0]
    if air > 0:
        assert min(sol.y[2].min(), sol.y[3].min()) > 0


def test_entrained_air_keeps_a_chamber_pressure_positive(shut_ports):
    """The same hard stroke (v0 = 1 m/s): a pure liquid's P1 goes far below vacuum, the air mixture's stays > 0."""
    sol_liq, M1, _ = shut_ports(0.0, 1.0, 1.0)
    assert sol_liq.y[2].min() < -1e6                           # about -4.8 MPa: the liquid model is unbounded below
    assert np.max(np.abs(M1 / M1[0] - 1)) < 1e-9
    for alpha in (1.0, 0.6):
        sol_air, M1, M2 = shut_ports(0.005, alpha, 1.0)
        lo = min(sol_air.y[2].min(), sol_air.y[3].min())
        # ~1.6e4 Pa: positive, and the mass is still conserved
        assert 0.0 < lo < 1e5
        assert np.max(np.abs(M1 / M1[0] - 1)) < 1e-9 and np.max(np.abs(M2 / M2[0] - 1)) < 1e-9


# ---------------------------------------------------------------------------------------------------------------------
# 6. hydraulic natural frequency


@pytest.fixture(scope="module")
def linearization():
    p = ej.replace(ej.PlantParams(), b=0.0, Fc=0.0, F_brk=0.0)
    jac = jax.jit(jax.jacfwd(lambda x, cyl: ej.plant_rhs_two_chamber(x, 0.0, p, cyl)))
    return p, jac


@pytest.mark.parametrize("air", [0.0, 0.005])
@pytest.mark.parametrize("alpha", [1.0, 0.6])
@pytest.mark.parametrize("x_L", [-0.08, 0.0, 0.05])
def test_natural_frequency_is_the_linearizations_imaginary_pair(linearization, x_L, alpha, air):
    """natural_frequency == |Im| of the complex eigenpair of jax.jacfwd(plant_rhs_two_chamber) at rest, ports shut."""
    p, jac = linearization
    cyl = ej.CylinderParams(alpha=alpha, air_fraction=air, C_in=0.0, C_ext=0.0)
    P1, P2 = ej.chamber_pressures(0.0, p, cyl)
    x = jnp.stack([jnp.asarray(x_L), jnp.asarray(0.0), P1, P2, jnp.asarray(0.0)])
    J = np.asarray(jac(x, cyl))
    # similarity by the state scales: same eigenvalues, entries O(1..1e2), so eig's error ~ eps |J_scaled|
    Js = J * SCALE5[None, :] / SCALE5[:, None]
    lam = np.linalg.eigvals(Js)
    pair = lam[np.abs(lam.imag) > 1.0]
    assert pair.size == 2 and np.all(np.abs(pair.real) < 1e-9 * np.abs(pair.imag))  # undamped (b = 0)
    omega = float(ej.natural_frequency(x, p, cyl))
    np.testing.assert_allclose(np.abs(pair.imag), omega, rtol=1e-9)


def test_natural_frequency_closed_forms():
    """The paper's omega_h = sqrt(4 beta_e A^2 / (m Vt)) at the centre; off-centre by (1/V1 + 1/V2) / (4 / Vt)."""
    p = ej.PlantParams()
    cyl = ej.CylinderParams(air_fraction=0.0)
    P1, P2 = ej.chamber_pressures(0.0, p, cyl)
    state = lambda xl: jnp.stack([jnp.asarray(xl), jnp.asarray(0.0), P1, P2])  # noqa: E731
    w0 = float(ej.natural_frequency(state(0.0), p, cyl))
    # a few ulp of beta_e (observed 1) and of the sqrt: 1e-12 is generous but catches any factor
    assert w0 == pytest.approx(np.sqrt(4 * p.beta_e * p.A ** 2 / (p.m * p.Vt)), rel=1e-12)
    w8 = float(ej.natural_frequency(state(0.08), p, cyl))
    V1, V2 = cyl.V1_0 + p.A * 0.08, cyl.V2_0 - p.A * 0.08
    assert w8 / w0 > 1
    assert (w8 / w0) ** 2 == pytest.approx((1 / V1 + 1 / V2) / (4 / p.Vt), rel=1e-12)


# ---------------------------------------------------------------------------------------------------------------------
# 7. chamber_pressures


@pytest.mark.parametrize("alpha", [1.0, 0.5])
def test_chamber_pressures_give_the_load_and_balanced_port_flows(alpha):
    """load_pressure(chamber_pressures(P_L)) == P_L; at a small opening Q1/A1 == -Q2/A2 (same piston velocity)."""
    p = ej.PlantParams()
    cyl = ej.CylinderParams(alpha=alpha)
    # the loads both chambers can hold between P_r and Ps at the null (single rod: P1 > P_r needs P_L > -0.8 MPa)
    P_L = jnp.linspace(-0.9 * (p.Ps - cyl.P_r), 0.9 * (p.Ps - cyl.P_r), 13) if alpha == 1.0 else jnp.linspace(-7e5, 6e6, 13)
    P1, P2 = ej.chamber_pressures(P_L, p, cyl)
    assert np.all(np.asarray(P1) > cyl.P_r) and np.all(np.asarray(P2) > cyl.P_r)
    assert np.all(np.asarray(P1) < p.Ps) and np.all(np.asarray(P2) < p.Ps)
    # round-off of P1, P2 (~1e-9 Pa each) against the supply's scale
    np.testing.assert_allclose(ej.load_pressure(P1, P2, cyl), P_L, rtol=0, atol=8 * EPS * p.Ps)
    xv = 1e-6
    Q1, Q2 = (np.asarray(q) for q in ej.port_flows(P1, P2, xv, p, cyl))
    v1, v2 = Q1 / p.A, -Q2 / (alpha * p.A)
    assert np.all(v1 > 0)
    # The two ports' drops are dp1 = Ps - P1 and dp2 = P2 - P_r = alpha^2 dp1; the turbulent law balances
    # them exactly, the laminar transition scales each by (1 + (p_cr/dp)^2)^(-1/4), so the two velocities
    # differ by exactly that ratio (1e-12: P1's rounding over the drops, <~1e-15, and the power's ulp)
    dp1, dp2 = p.Ps - np.asarray(P1), np.asarray(P2) - cyl.P_r
    np.testing.assert_allclose(dp2, alpha ** 2 * dp1, rtol=1e-12)
    ratio = ((1 + (cyl.dp_laminar / dp2) ** 2) / (1 + (cyl.dp_laminar / dp1) ** 2)) ** 0.25
    np.testing.assert_allclose(v1 / v2, ratio, rtol=1e-12)
    # ... bounded by the larger port's laminar error (p_cr / dp2)^2 / 4 (alpha = 1: the drops are equal,
    # so the velocities agree to round-off)
    mismatch = np.abs(v1 / v2 - 1)
    assert np.all(mismatch <= (cyl.dp_laminar / dp2) ** 2 / 4 * 1.01)
    if alpha == 1.0:
        assert np.max(mismatch) < 1e-14
    # with a tiny laminar region the balance is the turbulent law's: exact to round-off
    tiny = ej.replace(cyl, dp_laminar=1e-3)
    Q1, Q2 = (np.asarray(q) for q in ej.port_flows(P1, P2, xv, p, tiny))
    np.testing.assert_allclose(Q1 / p.A, -Q2 / (alpha * p.A), rtol=1e-12)


# ---------------------------------------------------------------------------------------------------------------------
# 8. validation


@pytest.mark.parametrize("field, value", [("alpha", 0.0), ("alpha", -1.0), ("V1_0", -1e-4), ("air_fraction", 1.0),
                                          ("dp_laminar", 0.0), ("x_v_max", 0.0), ("C_in", -1.0)])
def test_invalid_cylinder_params_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"CylinderParams\.{field}"):
        ej.CylinderParams(**{field: value})


def test_check_cylinder_and_traced_construction():
    """A chamber that empties over the stroke, P_r >= P_s; tracers skip validation; a (6,) state is refused."""
    p = ej.PlantParams()
    ej.check_cylinder(ej.CylinderParams(), p)                  # the defaults fit
    # A1 x stroke = 2e-4 x 0.1 = 2e-5 m^3
    with pytest.raises(ValueError, match=r"V1_0.*empties"):
        ej.check_cylinder(ej.CylinderParams(V1_0=1.5e-5), p)
    with pytest.raises(ValueError, match=r"V2_0.*empties"):
        ej.check_cylinder(ej.CylinderParams(V2_0=1.5e-5), p)
    # A2 = alpha A1: with alpha = 0.5 the rod side sweeps 1e-5 m^3, so 1.5e-5 fits and 0.9e-5 empties
    ej.check_cylinder(ej.CylinderParams(alpha=0.5, V2_0=1.5e-5), p)
    with pytest.raises(ValueError, match=r"V2_0.*empties"):
        ej.check_cylinder(ej.CylinderParams(alpha=0.5, V2_0=0.9e-5), p)
    for Pr in (p.Ps, 1.2 * p.Ps):
        with pytest.raises(ValueError, match=r"P_r"):
            ej.check_cylinder(ej.CylinderParams(P_r=Pr), p)
    with pytest.raises(ValueError, match="CylinderParams"):
        ej.check_cylinder(p, p)

    # traced fields: construction inside jit / vmap does not validate (even an invalid alpha passes)
    x = jnp.array([0.01, 0.1, 2e6, 1e6, 1e-4])
    f = jax.jit(lambda a: ej.plant_rhs_two_chamber(x, 0.01, p, ej.CylinderParams(alpha=a)))
    np.testing.assert_allclose(f(0.6), ej.plant_rhs_two_chamber(x, 0.01, p, ej.CylinderParams(alpha=0.6)),
                               rtol=1e-12)
    assert np.all(np.isfinite(np.asarray(jax.jit(lambda a: ej.CylinderParams(alpha=a).alpha)(-1.0))))
    airs = jnp.array([0.0, 0.005, 0.05])
    got = jax.vmap(lambda a: ej.bulk_modulus(1e5, p, ej.CylinderParams(air_fraction=a)))(airs)
    want = [float(ej.bulk_modulus(1e5, p, ej.CylinderParams(air_fraction=float(a)))) for a in airs]
    np.testing.assert_allclose(got, want, rtol=1e-14)
    ej.check_cylinder(jax.jit(lambda a: ej.CylinderParams(V1_0=a))(1e-4), p)  # concrete output: checked, fits
    with pytest.raises(ValueError, match=r"\(5,\) or \(7,\)"):
        ej.plant_rhs_two_chamber(jnp.zeros(6), 0.0, p, ej.CylinderParams())


def test_a_near_empty_chamber_expanding_29_fold_conserves_mass_down_to_tens_of_pascals():
    """Ports shut, chamber 1 from 1.2e-6 to 3.5e-5 m^3 (x_L -0.099 -> 0.071 m): P1 falls to ~18 Pa, M1 stays.

    The mixture's modulus ~P near vacuum is what keeps P1 > 0; the reference is the mass-conserving P1,
    found from V1 / specific_volume(P1) = M1(0) by root-finding (SciPy brentq), independent of the rhs.
    """
    p = ej.replace(ej.PlantParams(), m=4000.0)
    cyl = ej.CylinderParams(V1_0=2.1e-5, C_in=0.0, C_ext=0.0)
    ej.check_cylinder(cyl, p)
    f = jax.jit(lambda x: ej.plant_rhs_two_chamber(x, 0.0, p, cyl))
    x0 = np.array([-0.099, 1.0, 1e5, 1e5, 0.0])
    sol = solve_ivp(lambda t, x: np.asarray(f(jnp.asarray(x))), (0, 0.19), x0, method="DOP853", rtol=1e-10,
                    atol=1e-10 * np.array([1e-2, 1e-1, 1e6, 1e6, 1e-4]))
    assert sol.status == 0 and sol.y[2].min() > 0
    V1 = np.asarray(ej.chamber_volumes(sol.y[0], p, cyl)[0])
    assert V1[-1] / V1[0] > 25
    M0 = V1[0] / float(ej.specific_volume(1e5, p, cyl))
    exact = brentq(lambda P: V1[-1] / float(ej.specific_volume(P, p, cyl)) - M0, 1e-3, 1e5)
    assert exact < 100.0
    # the solver's tolerance on P1 is 1e-10 of 1 MPa = 1e-4 Pa: far below 1e-6 of ~18 Pa
    assert sol.y[2, -1] == pytest.approx(exact, rel=1e-6)
