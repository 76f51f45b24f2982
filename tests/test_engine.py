"""The integration engine: adaptive diffrax solves against independent references, exact metrics,
step statistics and statuses, sampled-data control, the fixed-step engine's reproducibility, bad input."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import simpson

import ehs_jax as ej

BENCH = ej.default_setup()
T, SETTLE = 0.02, 0.0123  # t_settle off any grid: it must be a step boundary of its own


def _sim(**kw):
    b = BENCH
    opts = dict(t_final=T, theta_hat0=b.theta_hat0, disturbance=b.disturbance, t_settle=SETTLE, u_limit=0.03)
    return ej.simulate(b.plant, b.model, b.gains, b.bounds, b.ref, **{**opts, **kw})


@pytest.fixture(scope="module")
def dense():
    """The default engine, saved on a dense grid, and a tight Dopri8 reference on the same grid."""
    # a 1 us grid with t_settle on it: [0, t_settle] and [t_settle, T], each an odd count for Simpson
    ts = np.concatenate([np.linspace(0.0, SETTLE, 12301), np.linspace(SETTLE, T, 7701)[1:]])
    return _sim(ts=ts), _sim(ts=ts, solver="dopri8", rtol=1e-11, atol=1e-11), ts


def test_default_engine_matches_a_tight_reference(dense):
    sol, ref, _ = dense
    assert int(sol.status) == 0 and int(ref.status) == 0
    m, r = sol.metrics, ref.metrics
    # the accuracy the defaults are chosen for (experiments/convergence.py measures it on 64 cases)
    for name in ("rms_e", "max_e", "rms_u", "max_u", "final_e"):
        assert abs(float(getattr(m, name)) / float(getattr(r, name)) - 1) < 1e-3, name
    # the state in units of its typical magnitudes (ej.STATE_SCALES): the global error is a few
    # hundred times the local tolerance (measured: 1.6e-4 at rtol = atol = 1e-5, ten times the default)
    scale = np.array([1e-2, 1e-1, 1e6, 2e-5])
    np.testing.assert_allclose(np.asarray(sol.x) / scale, np.asarray(ref.x) / scale, rtol=0, atol=1e-3)
    # step statistics: far fewer steps than the fixed RK4's 1000 over 0.02 s
    assert 0 < int(m.n_steps) < 1000 and int(m.n_rejected) >= 0 and float(m.t_end) == pytest.approx(T)
    assert int(r.n_steps) > int(m.n_steps)


def test_quadrature_metrics_equal_an_independent_reduction_of_the_dense_solution(dense):
    _, ref, ts = dense
    m = ref.metrics
    e, u = np.asarray(ref.e), np.asarray(ref.u)
    late = ts >= SETTLE
    head, tail = slice(0, 12301), slice(12300, None)

    def integral(f, part):
        return simpson(f[part], x=ts[part])

    np.testing.assert_allclose(m.rms_e, np.sqrt(integral(e ** 2, tail) / (T - SETTLE)), rtol=1e-9)
    # u jumps (6.07 -> 4.68 mA within 1 us at t = 6.533 ms) where Q_L changes sign under P_L = -1.8 MPa:
    # the flow gain sqrt(Ps - sgn(Q_L) P_L) that u divides by jumps there.  Simpson across the jump on the 1 us
    # grid is off by up to h d(u^2) / (2 int u^2) = 2.6e-5 in rms_u, and the solver's quadrature by the
    # part of its straddling step past the jump (measured 5e-7 to 8.8e-6 over rtol 3e-12 to 1.25e-11)
    np.testing.assert_allclose(m.rms_u, np.sqrt((integral(u ** 2, head) + integral(u ** 2, tail)) / T), rtol=3e-5)
    # maxima over accepted steps, peaks refined: within the dense grid's own sampling error of its max
    for got, want in ((m.max_u, np.max(np.abs(u))), (m.max_e, np.max(np.abs(e[late])))):
        assert abs(float(got) / want - 1) < 1e-6, (float(got), want)
    # V4 / bound is sampled at the step ends, unrefined: never above the function's values, below its
    # peak by O(h^2) (measured: 6.4e-4 here, at Dopri8's ~30 us steps)
    ratio = np.max(np.asarray(ref.V4)[1:] / np.asarray(ref.V4_bound)[1:])
    assert ratio * (1 - 2e-3) <= float(m.max_V4_ratio) <= ratio * (1 + 1e-9)
    # likewise sampled at step ends (measured: 6.4e-6 below the dense grid's max)
    pressure = np.max(np.abs(np.asarray(ref.x)[:, 2])) / float(BENCH.plant.Ps)
    assert pressure * (1 - 1e-4) <= float(m.max_pressure) <= pressure * (1 + 1e-9)


def test_saturation_time_fraction_is_the_measure_of_the_time_over_the_limit(dense):
    _, ref, ts = dense
    u = np.abs(np.asarray(ref.u))
    limit = 0.5 * float(np.max(u))
    sol = _sim(ts=ts, solver="dopri8", rtol=1e-11, atol=1e-11, u_limit=limit)
    m = sol.metrics
    over = (u >= limit).astype(float)
    assert 0 < over.mean() < 1
    # the indicator is discontinuous: the solver's quadrature of it is exact but for the step that
    # holds a crossing, where it is off by up to that step's length: |error| <= crossings x h / T
    crossings = int(np.sum(np.diff(over) != 0))
    h_max = T / int(m.n_steps) * 4  # a generous bound on the steps near a crossing
    assert 0 < crossings < 50
    assert abs(float(m.sat_frac) - np.trapezoid(over, ts) / T) <= crossings * h_max / T
    np.testing.assert_allclose(m.u_excess, np.sqrt(np.trapezoid(np.maximum(u - limit, 0.0) ** 2, ts) / T), rtol=1e-5)


def test_a_step_budget_is_its_own_status_and_divergence_another():
    short = _sim(max_steps=20, ts=[0.0, T])
    m = short.metrics
    assert int(m.status) == int(ej.Status.MAX_STEPS) and bool(m.failed) and not bool(m.diverged)
    assert 0 < float(m.t_end) < T and int(m.n_steps) + int(m.n_rejected) == 20
    assert np.all(np.isfinite(np.asarray(short.x)))  # rows after the end hold the last state
    # the same budget and program: a threshold crossed within it (measured: after 13 steps) is a divergence
    tight = _sim(max_steps=20, divergence_threshold=1e-4, ts=[0.0, T])
    assert int(tight.status) & int(ej.Status.DIVERGED) and float(tight.metrics.t_end) < T
    assert not int(tight.status) & int(ej.Status.MAX_STEPS) and int(tight.metrics.n_steps) < 20


def test_vmap_simulate_equals_run_batch_grouped_by_a_pilot():
    cases = ej.sample_cases(jax.random.key(9), 3)
    # the Pilot orders the cases by their step counts over its 5 % of the horizon, and the fused engine's
    # lanes (one per device here, fewer than the cases) take them from that queue, hardest first; simulate
    # runs each case on the diffeqsolve engine (reverse mode), so this also compares the two engines
    res = ej.run_batch(cases, "arc", t_final=T, t_settle=SETTLE, group=ej.Pilot(chunk_size=2, lanes=1))
    assert sorted(res.order.tolist()) == [0, 1, 2] and 0 < res.lane_efficiency <= 1
    b = BENCH

    def one(case):
        return ej.simulate(case.plant, b.model, b.gains, b.bounds, b.ref, t_final=T, t_settle=SETTLE, u_limit=0.03,
                           theta_hat0=case.theta_hat0, disturbance=case.disturbance, x0=case.x0, ts=[T]).metrics

    m = jax.jit(jax.vmap(one))(cases)
    np.testing.assert_array_equal(m.status, res.metrics.status)
    # one program each: equal to the solver's tolerance (round-off can flip a step's acceptance), and the
    # unrefined maxima, sampled at step ends, to their O(h^2) sampling error (measured: 1.5e-4)
    for name, rtol in (("rms_e", 1e-4), ("max_u", 1e-4), ("rms_u", 1e-4), ("max_V4_ratio", 2e-3),
                       ("max_pressure", 2e-3)):
        np.testing.assert_allclose(getattr(m, name), getattr(res.metrics, name), rtol=rtol, err_msg=name)
    s = res.summary()
    assert s["n"] == 3 and s["max_steps"] == 0 and s["diverged"] == 0
    with pytest.raises(ValueError, match="Pilot.fraction"):
        ej.run_batch(cases, "arc", t_final=T, chunk_size=2, group=ej.Pilot(fraction=0.0))
    with pytest.raises(ValueError, match="Pilot.chunk_size"):
        ej.run_batch(cases, "arc", t_final=T, group=ej.Pilot(chunk_size=0))
    with pytest.raises(ValueError, match="Pilot.lanes"):
        ej.run_batch(cases, "arc", t_final=T, group=ej.Pilot(lanes=0))


def test_sampled_data_control_integrates_the_plant_adaptively_between_instants():
    kw = dict(control_dt=2e-4, save_every=5)
    adaptive = _sim(**kw)
    fixed = _sim(solver="rk4", dt=2e-5, **kw)
    assert bool(adaptive.ok) and bool(fixed.ok)
    np.testing.assert_allclose(adaptive.t, fixed.t)
    # the same law, xi, theta_hat and filter updates at the same instants: the engines differ by their
    # plant integration errors only.  Against Tsit5 at rtol 1e-11 (measured): e to 1.3e-10 m (RK4) and
    # 1.2e-11 m (Tsit5 at rtol 1e-5); u, whose robust feedback magnifies state errors, to 1.2e-3 (RK4) and
    # 1.1e-4 (Tsit5 at rtol 1e-5) of max |u|
    assert float(jnp.max(jnp.abs(adaptive.e - fixed.e))) < 1e-6 * float(jnp.max(jnp.abs(fixed.e)))
    np.testing.assert_allclose(adaptive.u, fixed.u, rtol=0, atol=2e-3 * float(jnp.max(jnp.abs(fixed.u))))
    # theta_hat integrates the same sensitive terms: RK4's error there is 2e-5 of theta_hat2 (measured)
    np.testing.assert_allclose(adaptive.theta_hat, fixed.theta_hat, rtol=1e-4)
    assert int(adaptive.metrics.n_steps) > 0 and int(fixed.metrics.n_steps) == 1000


def test_sampled_data_late_window_does_not_depend_on_how_its_start_rounds():
    # t_settle on the control grid (60 instants of 2e-4 s), and moved off it by less and by more than
    # round-off: the late window [t_settle, T] must hold the same integrand.  Tsit5's end stages carry
    # weight, so an indicator evaluated at t0 + Ts would count or drop the last step of the interval
    # before t_settle as k * Ts rounds (a change of ~1e-4 in rms_e here, where e is large at t_settle)
    grid = 60 * 2e-4
    rms = {d: float(_sim(control_dt=2e-4, t_settle=grid + d, save_every=5).metrics.rms_e)
           for d in (0.0, -1e-15, 1e-15, -1e-10, 1e-10)}
    np.testing.assert_allclose(list(rms.values()), rms[0.0], rtol=1e-7)


def test_sampled_data_max_e_is_over_the_late_window_only():
    # every control instant saved: max_e is the largest |e| over t >= t_settle, instants and the refined
    # peaks between them.  From a 5 mm initial error the transient before t_settle is larger, so a
    # window that also counted the ends of the intervals before t_settle would report its maximum
    sol = _sim(control_dt=2e-4, save_every=1, x0=jnp.array([0.005, 0.0, 0.0, 0.0]))
    t, e = np.asarray(sol.t), np.abs(np.asarray(sol.e))
    late = np.max(e[t >= SETTLE])
    assert np.max(e[t < SETTLE]) > 3 * late  # measured: 4.1
    # between instants |e| can rise above the instants' values, by O(Ts^2) of its curvature
    # (measured: 2.5e-3 above the instants' max)
    assert late <= float(sol.metrics.max_e) <= late * (1 + 1e-2)


def test_fixed_step_rk4_reproduces_the_first_versions_committed_comparison():
    # results/compare/compare.json of the first version (RK4 at 2e-5 s, Coulomb friction, metrics
    # from every 50th step), kept as tests/data/compare_rk4_v1.json
    old = json.loads((Path(__file__).parent / "data" / "compare_rk4_v1.json").read_text())
    res = ej.compare_controllers(solver="rk4", dt=old["dt"], plant_friction="coulomb", save_dt=1e-3,
                                 controllers=("arc", "pid"))
    for name, (sol, _) in res.items():
        late = sol.t >= old["t_settle"]
        got = {"rms_e": ej.rms(sol.e, sol.t, old["t_settle"]), "max_e": jnp.max(jnp.where(late, jnp.abs(sol.e), 0)),
               "max_e1": jnp.max(jnp.abs(sol.e1)), "max_u": jnp.max(jnp.abs(sol.u)), "status": sol.status}
        for key, want in old["controllers"][name].items():
            np.testing.assert_allclose(float(got[key]), want, rtol=1e-9, err_msg=(name, key))


def test_bad_numerics_are_refused_before_anything_runs():
    with pytest.raises(ValueError, match="solver must be one of"):
        _sim(solver="euler")
    with pytest.raises(ValueError, match="rtol"):
        _sim(rtol=0.0)
    with pytest.raises(ValueError, match="atol"):
        _sim(atol=-1e-6)
    with pytest.raises(ValueError, match="needs dt"):
        _sim(solver="rk4")
    with pytest.raises(ValueError, match="multiple of dt"):
        _sim(solver="rk4", dt=3e-5 * 1.1)
    with pytest.raises(ValueError, match="cannot cover the horizon"):
        _sim(dt=1e-7, max_steps=1000)
    with pytest.raises(ValueError, match="max_steps"):
        _sim(max_steps=0)
    with pytest.raises(ValueError, match="adjoint"):
        _sim(adjoint="sideways")
    with pytest.raises(ValueError, match="coulomb"):
        _sim(plant_friction="coulomb")
    with pytest.raises(ValueError, match="save_every"):
        _sim(save_every=10)
    with pytest.raises(ValueError, match="ts must be"):
        _sim(ts=[0.0, 2 * T])
    with pytest.raises(ValueError, match="noise"):
        _sim(noise_std=[1e-6, 0, 0, 0], noise_key=jax.random.key(0))
    with pytest.raises(ValueError, match="t_settle"):
        _sim(t_settle=T)
    with pytest.raises(ValueError, match="solver must be one of"):
        ej.run_batch(ej.sample_cases(jax.random.key(0), 2), "arc", t_final=T, solver="rk45")
