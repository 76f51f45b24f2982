"""simulate: transforms (jit/vmap/grad, no recompiles), options, status codes, bad input, SciPy cross-check."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import ehs_jax as ej

REF = ej.sinusoid(0.05, 1.0)
# the fixed-step engine: these tests are about the loop, not the integrator (see test_engine)
SHORT = dict(t_final=0.02, solver="rk4", dt=2e-5)


def _sim(model, gains, bounds, plant=None, **kw):
    opts = {**SHORT, **kw}
    return ej.simulate(model if plant is None else plant, model, gains, bounds, REF,
                       theta_hat0=ej.theta_from_plant(model), **opts)


def test_solution_shapes_and_fields(model, gains, bounds):
    sol = _sim(model, gains, bounds, save_every=10)
    n = 1000 // 10 + 1
    assert sol.t.shape == (n,) and sol.x.shape == (n, 4) and sol.theta_hat.shape == (n, 3) and sol.z.shape == (n, 3)
    for name in ("u", "e", "e1", "x_ref", "V4", "V4_bound", "u_a", "u_s"):
        assert getattr(sol, name).shape == (n,)
    assert sol.status.shape == () and bool(sol.ok)
    np.testing.assert_allclose(sol.t[-1], 0.02)
    # the saved fields sit in their own slots (the law returns u = u_a + u_s, so a swapped or shifted
    # field breaks the sum); the law itself is the symbolic oracle's to check
    np.testing.assert_allclose(sol.u, sol.u_a + sol.u_s, rtol=1e-12, atol=1e-15)


def test_jit_vmap_grad_and_no_recompilation(model, gains, bounds):
    traces = []

    def final_error(m, k2):
        traces.append(1)  # runs only while tracing
        plant = ej.replace(model, m=m)
        g = ej.replace(gains, k2=k2)
        sol = ej.simulate(plant, model, g, bounds, REF, theta_hat0=ej.theta_from_plant(model), **SHORT)
        return jnp.sum(sol.e1 ** 2)

    batched = jax.jit(jax.vmap(final_error, in_axes=(0, None)))
    a = batched(jnp.array([30.0, 40.0, 70.0]), 50.0)
    b = batched(jnp.array([35.0, 45.0, 75.0]), 60.0)
    assert len(traces) == 1 and a.shape == b.shape == (3,)
    assert np.all(np.isfinite(np.asarray(a)))
    # the batched result equals single runs
    np.testing.assert_allclose(a[1], final_error(40.0, 50.0), rtol=1e-10)
    # the derivative through the whole simulation matches central finite differences (forward
    # mode: at two parameters it compiles in a fraction of reverse mode's time; checkpointed
    # reverse mode is checked against forward mode in test_tuning)
    grad = jax.jit(jax.jacfwd(final_error, argnums=(0, 1)))
    dm, dk2 = grad(60.0, 50.0)
    h_m, h_k = 1e-4 * 60.0, 1e-4 * 50.0
    fd_m = (final_error(60.0 + h_m, 50.0) - final_error(60.0 - h_m, 50.0)) / (2 * h_m)
    fd_k = (final_error(60.0, 50.0 + h_k) - final_error(60.0, 50.0 - h_k)) / (2 * h_k)
    np.testing.assert_allclose(dm, fd_m, rtol=1e-5)
    np.testing.assert_allclose(dk2, fd_k, rtol=1e-5)


def test_both_engines_integrate_closed_loop_ode_as_dop853_does(model, gains, bounds):
    """An integrator test, not an equation test: SciPy's DOP853 integrates ``ej.closed_loop_ode``'s own rhs.

    Catches an engine that integrates the loop it assembles wrongly (a stage,
    the mapping between the integrated and physical states, the engines'
    accuracy at dt = 1e-5 and rtol = 1e-10); the law and plant are checked
    against code that shares nothing with ehs_jax in tests/test_oracle_loop.py.
    """
    plant = ej.replace(model, m=55.0, beta_e=2.5e8)
    kw = dict(theta_hat0=ej.theta_from_plant(model), plant_friction="tanh",
              disturbance=ej.SinusoidalDisturbance(2.0, 1.0, 9.0, 0.3))
    ode = ej.closed_loop_ode(plant, model, gains, bounds, REF, **kw)
    rhs = jax.jit(ode.rhs)
    T = 0.05
    ref = solve_ivp(lambda t, y: np.asarray(rhs(t, jnp.asarray(y))), (0.0, T), np.asarray(ode.y0),
                    method="DOP853", rtol=1e-11, atol=1e-14 * (np.abs(np.asarray(ode.y0)) + 1e-3), max_step=1e-4)
    assert ref.success
    x_ref = np.asarray(ode.physical(jnp.asarray(ref.y[:, -1])))
    scale = np.array([1e-2, 1e-1, 1e6, 1e-4])
    fixed = ej.simulate(plant, model, gains, bounds, REF, t_final=T, solver="rk4", dt=1e-5, save_every=5000, **kw)
    np.testing.assert_allclose(np.asarray(fixed.x[-1]) / scale, x_ref / scale, rtol=0, atol=1e-7)
    # the adaptive engine, tight (its default tolerance is test_engine's)
    sol = ej.simulate(plant, model, gains, bounds, REF, t_final=T, ts=[T], rtol=1e-10, atol=1e-10, **kw)
    np.testing.assert_allclose(np.asarray(sol.x[-1]) / scale, x_ref / scale, rtol=0, atol=1e-8)


def test_sampled_data_converges_to_continuous_and_noise_saturation(model, gains, bounds):
    plant = ej.replace(model, m=50.0)
    base = _sim(model, gains, bounds, plant=plant, t_final=0.1, save_every=50)
    errs, runs = [], []
    # (the theory-conformant gains are too stiff for a 2 kHz ZOH loop: docs/history.md, the first version's
    # robustness study, "Realistic")
    for rate in (5000.0, 25000.0):
        s = _sim(model, gains, bounds, plant=plant, t_final=0.1, control_dt=1.0 / rate, save_every=25 if rate > 5000 else 5)
        assert bool(s.ok)
        np.testing.assert_allclose(s.t, base.t)
        errs.append(float(jnp.max(jnp.abs(s.e1 - base.e1))))
        runs.append(s)
    assert errs[1] < errs[0] / 3            # ZOH error shrinks with the sampling period
    key = jax.random.key(0)
    noisy = [_sim(model, gains, bounds, plant=plant, noise_std=[1e-6, 0.0, 7e3, 0.0], noise_key=key, control_dt=2e-4,
                  t_final=0.1, save_every=5) for _ in range(2)]
    np.testing.assert_array_equal(noisy[0].e, noisy[1].e)                  # reproducible from the key
    # against the same 5 kHz loop without noise: 1 um / 0.1 % Ps noise moves x_L by ~1e-8 m or more
    assert float(jnp.max(jnp.abs(noisy[0].e - runs[0].e))) > 1e-9 and bool(noisy[0].ok)
    sat = _sim(model, gains, bounds, plant=plant, u_max=0.005, t_final=0.1, save_every=50)
    assert float(jnp.max(jnp.abs(sat.u))) <= 0.005 + 1e-15
    with pytest.raises(ValueError, match="noise_key"):
        _sim(model, gains, bounds, noise_std=[1e-6, 0, 0, 0])


def test_full_valve_and_pid(model, gains, bounds):
    # the practical robust form tolerates the unmodeled valve dynamics (4) ...
    full = _sim(model, gains, bounds, valve="full", controller="arc-practical", t_final=0.1, save_every=50)
    assert full.x.shape[1] == 6 and bool(full.ok)
    reduced = _sim(model, gains, bounds, controller="arc-practical", t_final=0.1, save_every=50)
    assert float(jnp.max(jnp.abs(full.e1 - reduced.e1))) < 1e-4
    # ... while the theory-conformant gains excite them: the loop diverges (docs/history.md, the first
    # version's robustness study:
    # "without the clip ... diverge"), reported as such, never as NaN
    theory = _sim(model, gains, bounds, valve="full", t_final=0.1, save_every=50)
    assert int(theory.status) & int(ej.Status.DIVERGED) and np.all(np.isfinite(np.asarray(theory.x)))
    # the default engine: the valve mode runs away at ~10 ms, long before x_L leaves the reference;
    # it is DIVERGED (the state left any physical range), not an exhausted step budget
    adaptive = ej.simulate(model, model, gains, bounds, REF, theta_hat0=ej.theta_from_plant(model), valve="full",
                           t_final=0.5, ts=[0.5])
    assert int(adaptive.status) == int(ej.Status.DIVERGED) and float(adaptive.metrics.t_end) < 0.05
    pid = ej.simulate(model, model, ej.PIDGains(), None, REF, theta_hat0=ej.theta_from_plant(model),
                      controller="pid", t_final=0.1, solver="rk4", dt=2e-5, save_every=50)
    assert bool(pid.ok) and bool(jnp.all(jnp.isnan(pid.V4)))
    np.testing.assert_allclose(pid.e, pid.e1)  # PID tracks x_Ld directly


def test_divergence_and_pressure_limit_are_flagged_per_case(model, gains, bounds):
    # eps/10 is too stiff for RK4 at 2e-5 (design notes): flagged, never NaN
    stiff = ej.replace(gains, eps2=1.0, eps3=1e16, eps4=1e-6)

    def run(eps4):
        return ej.simulate(model, model, ej.replace(stiff, eps4=eps4), bounds, REF, t_final=0.05, solver="rk4", dt=2e-5,
                           theta_hat0=ej.theta_from_plant(model), x0=jnp.array([0.01, 0.0, 1e5, 0.0]),
                           save_every=25).status

    status = jax.vmap(run)(jnp.array([1e-6, 1e-3]))
    assert int(status[0]) & ej.Status.DIVERGED and int(status[1]) == 0
    kw = dict(t_final=0.05, solver="rk4", dt=2e-5, theta_hat0=ej.theta_from_plant(model), x0=jnp.array([0.01, 0.0, 1e5, 0.0]),
              save_every=25)
    with pytest.raises(ValueError, match="too large for RK4"):  # concrete inputs: caught before running
        ej.simulate(model, model, stiff, bounds, REF, **kw)
    sol = ej.simulate(model, model, stiff, bounds, REF, check_dt=False, **kw)
    assert not bool(sol.ok) and np.all(np.isfinite(np.asarray(sol.x)))  # last good state is held
    over = _sim(model, gains, bounds, x0=jnp.array([0.0, 0.0, 7.5e6, 0.0]), check_dt=False, save_every=10)
    assert int(over.status) & ej.Status.PRESSURE_LIMIT


def test_bad_configuration_raises(model, gains, bounds):
    th = ej.theta_from_plant(model)
    with pytest.raises(ValueError, match="too large for RK4"):
        ej.simulate(model, model, gains, bounds, REF, t_final=1.0, solver="rk4", dt=0.05, theta_hat0=th)
    with pytest.raises(ValueError, match="multiple of dt"):
        ej.simulate(model, model, gains, bounds, REF, t_final=0.0101, solver="rk4", dt=2e-5 * 7, theta_hat0=th)
    with pytest.raises(ValueError, match="dt"):
        ej.simulate(model, model, gains, bounds, REF, t_final=1.0, dt=-1e-5, theta_hat0=th)
    with pytest.raises(ValueError, match="controller"):
        _sim(model, gains, bounds, controller="lqr")
    with pytest.raises(ValueError, match="PIDGains"):
        _sim(model, gains, bounds, controller="pid")
    with pytest.raises(ValueError, match="theta_hat0"):
        ej.simulate(model, model, gains, bounds, REF, t_final=0.02, dt=2e-5, theta_hat0=th[:2])
    with pytest.raises(ValueError, match="x0"):
        _sim(model, gains, bounds, x0=jnp.zeros(5))
    with pytest.raises(ValueError, match="valve"):
        _sim(model, gains, bounds, valve="second-order")
    with pytest.raises(ValueError, match="save_every"):
        _sim(model, gains, bounds, save_every=7)
    with pytest.raises(ValueError, match="stages"):
        _sim(model, gains, bounds, stages="fused")


def test_arc_beats_the_comparison_controllers_on_the_default_benchmark():
    res = ej.compare_controllers(t_final=1.0)
    m = {k: {a: float(b) for a, b in v[1].items()} for k, v in res.items()}
    assert all(v["status"] == 0 for v in m.values())
    for other in ("drc", "nominal", "pid"):
        assert m["arc"]["rms_e"] < m[other]["rms_e"] and m["arc"]["max_e"] < m[other]["max_e"], other
    # Theorem 1 A's guarantee is on the transient: ARC has the smallest max |e1| of all
    for other in ("drc", "ac", "nominal", "pid"):
        assert m["arc"]["max_e1"] < m[other]["max_e1"], other


def test_numerics_as_one_object_equal_the_keywords_and_refuse_both():
    assert ej.resolve_solver(ej.Adaptive("dopri5", rtol=1e-7, atol=1e-8), t_final=2.0) == \
        ej.resolve_solver("dopri5", rtol=1e-7, atol=1e-8, t_final=2.0)
    assert ej.resolve_solver(ej.FixedStep(2e-5, "unrolled"), t_final=2.0) == \
        ej.resolve_solver("rk4", dt=2e-5, stages="unrolled", t_final=2.0)
    # the object's own fields are checked as the keywords are
    with pytest.raises(ValueError, match="rtol"):
        ej.resolve_solver(ej.Adaptive(rtol=-1.0), t_final=2.0)
    with pytest.raises(ValueError, match="max_steps"):
        ej.resolve_solver(ej.Adaptive(dt0=1e-5, max_steps=10), t_final=2.0)
    for given in (dict(rtol=1e-3), dict(dt=1e-5), dict(max_steps=5)):
        with pytest.raises(ValueError, match="carries its own numerics"):
            ej.resolve_solver(ej.FixedStep(2e-5), t_final=2.0, **given)


def test_a_fixed_step_object_runs_as_rk4_does(model, gains, bounds):
    pid = ej.PIDGains()
    by_name = _sim(model, pid, None, controller="pid")
    by_object = _sim(model, pid, None, controller="pid", solver=ej.FixedStep(2e-5), dt=None)
    np.testing.assert_array_equal(by_name.x, by_object.x)
    np.testing.assert_array_equal(by_name.metrics.rms_e, by_object.metrics.rms_e)


def test_compare_controllers_runs_the_given_gains_and_refuses_strangers():
    stiff = ej.replace(ej.PIDGains(), kp=2 * ej.PIDGains().kp)
    runs = ej.compare_controllers(controllers=("pid",), t_final=0.05, solver="rk4")
    tuned = ej.compare_controllers(controllers=("pid",), gains={"pid": stiff}, t_final=0.05, solver="rk4")
    direct = ej.simulate(*(lambda s: (s.plant, s.model))(ej.default_setup()), stiff, None, ej.default_setup().ref,
                         t_final=0.05, solver="rk4", dt=ej.default_setup().dt, controller="pid",
                         theta_hat0=ej.default_setup().theta_hat0, disturbance=ej.default_setup().disturbance,
                         t_settle=0.025, save_dt=1e-3)
    assert float(tuned["pid"][1]["rms_e"]) == float(direct.metrics.rms_e)
    assert float(tuned["pid"][1]["rms_e"]) != float(runs["pid"][1]["rms_e"])
    with pytest.raises(ValueError, match="not among the compared"):
        ej.compare_controllers(controllers=("pid",), gains={"arc": ej.ARCGains()}, t_final=0.05)
