"""Closed-loop simulation: exactness, Theorem 1 A and B, SciPy cross-check, status, transforms."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej

REF = ej.sinusoid(0.05, 1.0)


def _admissible_cases(key, n, bounds, model):
    """theta in Omega; d = d_n + a sin(w t + phi) with a + Fc theta1max <= delta_d."""
    k = jax.random.split(key, 7)
    lo, hi = jnp.asarray(bounds.theta_min), jnp.asarray(bounds.theta_max)
    theta = lo + jax.random.uniform(k[0], (n, 3)) * (hi - lo)
    theta_hat0 = lo + jax.random.uniform(k[1], (n, 3)) * (hi - lo)
    friction_gap = model.friction_bound * hi[0]  # |F_plant - Fc tanh| / m <= max(F_brk, Fc) theta1max
    a = jax.random.uniform(k[2], (n,)) * (bounds.delta_d - friction_gap)
    omega = jax.random.uniform(k[3], (n,), minval=2.0, maxval=20.0)
    phase = jax.random.uniform(k[4], (n,), maxval=2 * jnp.pi)
    x0 = jnp.stack([0.01 * jax.random.normal(k[5], (n,)), jnp.zeros(n),
                    1e5 * jax.random.normal(k[6], (n,)), jnp.zeros(n)], axis=1)
    return theta, theta_hat0, ej.SinusoidalDisturbance(theta[:, 1], a, omega, phase), x0


def _plant_from_theta(model, theta):
    return ej.replace(model, m=1.0 / theta[0], beta_e=theta[2] * model.Vt / 4.0)


@pytest.fixture(scope="module")
def batch_sim(model, gains, bounds):
    """jit(vmap(simulate)) over true theta, estimates, disturbance and x0; compiled once per option set."""
    cache = {}

    def get(t_final, dt, save_every, controller_static="arc", **options):
        key = (t_final, dt, save_every, controller_static, tuple(sorted(options.items())))
        if key not in cache:
            def one(theta, theta_hat0, dist, x0, config, g):
                plant = _plant_from_theta(model, theta)
                return ej.simulate(plant, model, g, bounds, REF, t_final=t_final, solver="rk4", dt=dt, theta_hat0=theta_hat0,
                                   disturbance=dist, x0=x0, controller=config, save_every=save_every, **options)
            cache[key] = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None, None)))
        return cache[key]

    return get


def test_nominal_backstepping_with_exact_model_tracks_to_round_off(model, gains, bounds):
    d_n = 3.0
    theta = ej.theta_from_plant(model, d_n)
    sol = ej.simulate(model, model, gains, bounds, REF, t_final=2.0, solver="rk4", dt=1e-4, theta_hat0=theta,
                      disturbance=ej.ConstantDisturbance(d_n), controller="nominal", plant_friction="tanh",
                      save_every=10)
    assert int(sol.status) == 0
    assert float(jnp.max(jnp.abs(sol.e1))) < 1e-13          # e1 = x_L - x1d: round-off
    assert float(jnp.max(sol.V4)) < 1e-20
    # e = x_L - x_Ld carries only the initialization filter's own decaying transient
    ed = sol.e - sol.e1
    assert float(jnp.max(jnp.abs(ed))) > 1e-3 and float(jnp.max(jnp.abs(ed[sol.t > 1.0]))) < 1e-12


def test_theorem1a_bound_holds_at_every_step(batch_sim, model, gains, bounds):
    theta, theta_hat0, dist, x0 = _admissible_cases(jax.random.key(1), 16, bounds, model)
    # dt = 1e-5: the theory-conformant robust gains grow with |z| and make some
    # admissible cases too stiff for 2e-5 (flagged DIVERGED there, see design notes)
    sol = batch_sim(0.3, 1e-5, 1)(theta, theta_hat0, dist, x0, ej.ARC, gains)
    assert np.all(np.asarray(sol.status) == 0)
    V4, bound = np.asarray(sol.V4), np.asarray(sol.V4_bound)
    assert np.all(V4[:, 0] <= 1e-12 * bound[0, -1])          # V4(0) = 0 by trajectory initialization
    ratio = V4[:, 1:] / bound[:, 1:]                         # every step after t = 0
    assert np.all(ratio <= 1.0), float(np.max(ratio))
    # the bound is not vacuous here: V4 reaches a visible fraction of it
    assert float(np.max(ratio)) > 1e-4


def test_theorem1a_without_trajectory_initialization_uses_48(model, bounds, tuned_gains):
    # x0 off the reference and no trajectory initialization: V4(0) > 0, so the bound is (48), not (54)
    theta, theta_hat0, dist, _ = _admissible_cases(jax.random.key(3), 8, bounds, model)
    x0 = jnp.tile(jnp.array([0.002, 0.25, 1e5, 2e-5]), (8, 1))

    def one(theta, theta_hat0, dist, x0):
        return ej.simulate(_plant_from_theta(model, theta), model, tuned_gains, bounds, REF, t_final=0.3,
                           theta_hat0=theta_hat0, disturbance=dist, x0=x0, init_trajectory=False,
                           ts=np.concatenate([[0.0, 1e-5], np.linspace(1e-3, 0.3, 300)]))

    sol = jax.jit(jax.vmap(one))(theta, theta_hat0, dist, x0)
    assert np.all(np.asarray(sol.status) == 0)
    V4, bound, V4_0 = np.asarray(sol.V4), np.asarray(sol.V4_bound), np.asarray(sol.metrics.V4_0)
    np.testing.assert_allclose(V4_0, V4[:, 0], rtol=1e-12)         # the metric is V4 at t = 0
    np.testing.assert_allclose(bound, tuned_gains.theorem_bound(np.asarray(sol.t), V4_0[:, None]), rtol=1e-14)
    assert np.all(V4 <= bound * (1 + 1e-9)) and np.all(np.asarray(sol.metrics.max_V4_ratio) <= 1.0)
    # (54) alone would be broken at once: at t = 1e-5 s it is eps_V t ~ 1.6e-3, V4 still ~V4(0) ~ 1
    assert np.all(V4[:, 1] > 10 * np.asarray(tuned_gains.theorem_bound(np.asarray(sol.t)[:, 1])))


@pytest.fixture(scope="module")
def default_engine_metrics(model, bounds):
    """jit(vmap(simulate)) on the default engine over 0.5 s -> CaseMetrics per case; the law's variant and
    gains are traced arguments (float64), so every variant and gain set shares one compilation."""
    def one(theta, theta_hat0, dist, x0, config, g):
        return ej.simulate(_plant_from_theta(model, theta), model, g, bounds, REF, t_final=0.5,
                           theta_hat0=theta_hat0, disturbance=dist, x0=x0, controller=config, ts=[0.5]).metrics

    run = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None, None)))
    as_f64 = functools.partial(jax.tree_util.tree_map, lambda a: jnp.asarray(a, jnp.float64))
    return lambda *cases, config, gains: run(*cases, as_f64(config), as_f64(gains))


@pytest.mark.parametrize("config", [ej.ARC, ej.DRC], ids=["ARC", "DRC"])
def test_theorem1a_bound_holds_on_the_default_engine(config, gain_set, model, bounds, default_engine_metrics):
    # the default engine (Tsit5, error control) at the default and the tuned (kI = 96) gains, 0.5 s:
    # max_V4_ratio is V4 / bound at every accepted step, the exact maxima of the engine's metrics
    theta, theta_hat0, dist, x0 = _admissible_cases(jax.random.key(4), 32, bounds, model)
    m = default_engine_metrics(theta, theta_hat0, dist, x0, config=config, gains=gain_set)
    assert np.all(np.asarray(m.status) == 0) and np.all(np.asarray(m.V4_0) == 0.0)
    ratio = np.asarray(m.max_V4_ratio)
    assert np.all(ratio <= 1.0), ratio.max()
    # not vacuous: observed 0.045 (default gains) and 0.11 (tuned) at the worst of 32 cases
    assert ratio.max() > 0.02, ratio.max()


def test_theorem1b_arc_plateaus_far_below_drc_at_the_default_gamma(model, gains, bounds):
    # d~ = 0 (constant disturbance, the model's tanh friction), default Gamma, 4 s.  The plants carry
    # a real model error: |d_n| in [3, 10] m/s^2 and m at least 15 kg from the model's 40 kg, while
    # both controllers start from the nominal estimates (DRC keeps them).  ARC's error decays slowly
    # (the adaptation rate is Gamma tau, tau ~ z ~ micrometres), so the check is a plateau: no
    # growth from window to window after the transient, and far below DRC's periodic error.
    rng = np.random.default_rng(7)
    n, t_final = 8, 4.0
    m = np.where(rng.uniform(size=n) < 0.5, rng.uniform(20.0, 25.0, n), rng.uniform(55.0, 80.0, n))
    d_n = rng.choice([-1.0, 1.0], n) * rng.uniform(3.0, 10.0, n)
    beta_e = rng.uniform(2e12, 8e12, n) * float(model.Vt) / 4.0
    theta_hat0 = jnp.tile(ej.theta_from_plant(model), (n, 1))

    @jax.jit
    @functools.partial(jax.vmap, in_axes=(0, 0, 0, 0, None))
    def run(m, d_n, beta_e, theta_hat0, config):
        return ej.simulate(ej.replace(model, m=m, beta_e=beta_e), model, gains, bounds, REF, t_final=t_final,
                           theta_hat0=theta_hat0, disturbance=ej.ConstantDisturbance(d_n), controller=config,
                           plant_friction="tanh", save_dt=1e-3)

    def windows(sol):
        """rms e over [k, k + 1] s, k = 0..3: (n, 4) [m]."""
        e, t = np.asarray(sol.e), np.asarray(sol.t)[0]
        return np.stack([np.sqrt(np.mean(e[:, (t > k) & (t <= k + 1)] ** 2, axis=1)) for k in range(4)], axis=1)

    arc, drc = run(m, d_n, beta_e, theta_hat0, ej.ARC), run(m, d_n, beta_e, theta_hat0, ej.DRC)
    status = np.asarray(arc.status) | np.asarray(drc.status)
    assert not np.any(arc.metrics.failed | drc.metrics.failed)
    inside = (status & int(ej.Status.PRESSURE_LIMIT)) == 0  # |P_L| < Ps: the model (7) holds
    assert inside.sum() >= 6
    w_arc, w_drc = windows(arc)[inside], windows(drc)[inside]
    # observed: at most +1.7 % from [2, 3] to [3, 4] s (and at most +6.6 % from [1, 2] to [2, 3] s)
    assert np.all(w_arc[:, 3] <= 1.05 * w_arc[:, 2]), w_arc
    # observed DRC / ARC over [3, 4] s: 3.0 to 13, median 9.7
    ratio = w_drc[:, 3] / w_arc[:, 3]
    assert np.all(ratio >= 2.5) and np.median(ratio) >= 5.0, ratio

def test_reduced_valve_coordinates_keep_x_v_past_the_pressure_limit(model, gains, bounds):
    # the loop integrates q = Q_L (drop floored) in place of x_v: invertible on both sides of |P_L| = Ps
    from ehs_jax.simulation._loop import bind
    from ehs_jax.simulation._problem import prepare

    static, init_trajectory, traced = prepare(model, model, gains, bounds, REF, t_final=0.1, theta_hat0=ej.theta_from_plant(model))
    loop, _ = bind(static, traced, init_trajectory)
    Ps = float(model.Ps)
    for x in ([0.01, 0.2, 0.3 * Ps, 4e-5], [0.0, -0.1, 1.2 * Ps, 3e-5], [0.0, 0.1, -1.5 * Ps, -2e-5],
              [0.0, 0.0, 2.0 * Ps, -1e-5]):
        x = jnp.asarray(x)
        np.testing.assert_allclose(loop.to_physical(loop.from_physical(x)), x, rtol=1e-14)
        # the coordinates' rhs is the physical rhs seen through them; past the limit x_v' = (K u - x_v)/tau
        u = jnp.asarray(0.004)
        xs = loop.from_physical(x)
        _, dx = jax.jvp(loop.to_physical, (xs,), (loop.plant_rhs(0.0, xs, u),))
        np.testing.assert_allclose(dx, ej.plant_rhs(x, u, model, 0.0, "stribeck"), rtol=1e-12, atol=1e-20)


def test_pid_run_through_the_pressure_limit_matches_scipy_in_physical_coordinates(model):
    # PID (u continuous, so x_v' is too) with kp x 10 drives |P_L| to ~2 Ps: the plant's flow is 0
    # past the limit while the spool keeps moving.  SciPy integrates (x_L, v, P_L, x_v, xi) directly.
    from scipy.integrate import solve_ivp

    g = ej.PIDGains(kp=1.0, ki=3.7, kd=0.002, kff=0.006)
    ts = np.linspace(0.0, 0.5, 51)
    # the orifice's sqrt(drop) is not Lipschitz where the drop reaches 0: both integrators need
    # 1e-12 to agree to ~1e-7 of the state scales (at 1e-10 they differ by 2e-5 on x_v, converging)
    sol = ej.simulate(model, model, g, None, REF, t_final=0.5, theta_hat0=ej.theta_from_plant(model),
                      controller="pid", plant_friction="tanh", rtol=1e-12, atol=1e-12, ts=ts, max_steps=100_000)
    assert int(sol.status) == int(ej.Status.PRESSURE_LIMIT) and float(sol.metrics.max_pressure) > 1.5

    @jax.jit
    def rhs(t, y):
        r = REF(t)
        u = ej.pid_control(y[:4], y[4], r, g)
        return jnp.append(ej.plant_rhs(y[:4], u, model, 0.0, "tanh"), y[0] - r[0])

    ref = solve_ivp(lambda t, y: np.asarray(rhs(t, y)), (0.0, 0.5), np.zeros(5), method="DOP853", rtol=1e-12,
                    atol=1e-12 * np.array([1e-2, 1e-1, 1e6, 1e-5, 1e-3]), t_eval=ts)
    assert ref.status == 0
    scale = np.array([1e-2, 1e-1, 1e6, 1e-5])  # x_L 1 cm, v 0.1 m/s, P_L 1 MPa, x_v 10 um
    err = np.max(np.abs(np.asarray(sol.x) - ref.y[:4].T) / scale, axis=0)
    # observed <= 3.3e-7 (x_v); a loop that loses x_v past the limit is off by O(1) here
    assert np.all(err < 3e-6), err
