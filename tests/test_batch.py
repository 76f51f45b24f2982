"""Batched robustness runs: case sampling, run_batch against single simulations, sharding, worst-case search."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej
import ehs_jax.devices

T_FINAL, T_SETTLE, SAVE = 0.02, 0.01, 10
SETUP = ej.default_setup()


def _cases(n=3, **kw):
    return ej.sample_cases(jax.random.key(7), n, **kw)


# ---------------------------------------------------------------- sampling

def test_sample_cases_cover_the_uncertainty_set_and_keep_assumption_1(bounds):
    cases = ej.sample_cases(jax.random.key(0), 400, bounds=bounds)
    assert cases.n == 400 and cases.x0.shape == (400, 4) and cases.disturbance.amplitude.shape == (400, 8)
    theta = np.asarray(cases.theta)
    assert np.all(np.asarray(bounds.contains(theta)))
    # the samples spread over the set, not a corner of it
    span = (theta.max(0) - theta.min(0)) / (np.asarray(bounds.theta_max) - np.asarray(bounds.theta_min))
    assert np.all(span > 0.9)
    assert np.all(np.asarray(bounds.contains(np.asarray(cases.theta_hat0))))
    # |d~| + friction mismatch max(F_brk, Fc)/m <= delta_d, case by case
    gap = np.asarray(cases.plant.friction_bound / cases.plant.m)
    assert np.all(np.asarray(cases.disturbance.bound) + gap <= float(bounds.delta_d) + 1e-12)
    # the mixed draw has all three kinds
    nonzero = np.sum(np.asarray(cases.disturbance.amplitude) != 0, axis=1)
    assert set(np.unique(nonzero)) == {0, 1, 8}
    # and a disturbance evaluates to d_n + d~ within the bound
    d = jax.vmap(lambda dist: jax.vmap(lambda t: dist(t, None))(jnp.linspace(0, 2, 201)))(cases.disturbance)
    assert np.all(np.abs(np.asarray(d) - np.asarray(cases.disturbance.offset)[:, None])
                  <= np.asarray(cases.disturbance.bound)[:, None] + 1e-12)


def test_sample_cases_options_and_determinism(model):
    a, b = ej.sample_cases(jax.random.key(3), 5), ej.sample_cases(jax.random.key(3), 5)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a._replace(noise_key=None)),
                                                    jax.tree_util.tree_leaves(b._replace(noise_key=None))))
    assert np.array_equal(jax.random.key_data(a.noise_key), jax.random.key_data(b.noise_key))
    const = ej.sample_cases(jax.random.key(1), 20, disturbance="constant", theta_hat0="nominal",
                            x0_spread=(0.0, 0.0, 0.0, 0.0))
    assert np.all(np.asarray(const.disturbance.amplitude) == 0) and np.all(np.asarray(const.x0) == 0)
    np.testing.assert_allclose(const.theta_hat0, np.broadcast_to(ej.theta_from_plant(model), (20, 3)))
    sine = ej.sample_cases(jax.random.key(1), 20, disturbance="sinusoid", spreads=ej.Spreads(b=0.2, Fc=0.5),
                           drift=0.1)
    amp = np.asarray(sine.disturbance.amplitude)
    assert np.all(amp[:, 1:] == 0) and np.any(amp[:, 0] > 0)
    assert np.all(np.abs(np.asarray(sine.plant.b) / 80.0 - 1) <= 0.2) and np.std(np.asarray(sine.plant.b)) > 0
    assert np.all(np.abs(np.asarray(sine.beta_drift)) <= 0.1) and np.any(np.asarray(sine.beta_drift) != 0)


def test_bad_input_is_refused_clearly():
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="positive int"):
        ej.sample_cases(key, 0)
    with pytest.raises(ValueError, match="disturbance must be one of"):
        ej.sample_cases(key, 4, disturbance="white")
    with pytest.raises(ValueError, match="band"):
        ej.sample_cases(key, 4, band=(5.0, 2.0))
    with pytest.raises(ValueError, match="theta_min must be < theta_max"):
        ej.Bounds(theta_min=np.array([0.05, -10.0, 2e12]), theta_max=np.array([0.0125, 10.0, 8e12]))
    with pytest.raises(ValueError, match="no room"):
        ej.sample_cases(key, 4, bounds=ej.Bounds(delta_d=0.1))
    cases = _cases(4)
    with pytest.raises(ValueError, match="empty batch"):
        ej.run_batch(cases.take(slice(0, 0)), "arc", t_final=T_FINAL)
    bad = cases._replace(theta_hat0=cases.theta_hat0[:3])
    with pytest.raises(ValueError, match="disagree"):
        ej.run_batch(bad, "arc", t_final=T_FINAL)
    with pytest.raises(ValueError, match="Cases"):
        ej.run_batch({"plant": None}, "arc", t_final=T_FINAL)
    with pytest.raises(ValueError, match="chunk_size"):
        ej.run_batch(cases, "arc", t_final=T_FINAL, chunk_size=0)
    with pytest.raises(ValueError, match="fields"):
        ej.run_batch(cases, "arc", t_final=T_FINAL, save_dt=1e-3, fields=("e", "nonsense"))


# ---------------------------------------------------------------- run_batch

@pytest.fixture(scope="module")
def drift_cases():
    return _cases(3, drift=0.2)


@pytest.fixture(scope="module")
def batch_result(drift_cases):
    # chunk 2 over 3 cases: the last chunk is padded, and the padding must not leak
    return ej.run_batch(drift_cases, "arc", t_final=T_FINAL, t_settle=T_SETTLE, chunk_size=2, save_every=SAVE,
                        solver="rk4")


def _single(case, u_limit=0.03, *, t_final=T_FINAL, dt=SETUP.dt, t_settle=T_SETTLE, **kw):
    return ej.simulate(case.plant, SETUP.model, SETUP.gains, SETUP.bounds, SETUP.ref, t_final=t_final, solver="rk4", dt=dt,
                       theta_hat0=case.theta_hat0, disturbance=case.disturbance, x0=case.x0,
                       beta_drift=case.beta_drift, t_settle=t_settle, u_limit=u_limit, **kw)


def test_run_batch_equals_a_loop_of_single_simulations(batch_result, drift_cases):
    res = batch_result
    assert res.n == 3 and res.trajectories.e.shape == (3, 1000 // SAVE + 1)
    for i in range(3):
        sol = _single(drift_cases.case(i), save_every=SAVE)
        for name in ej.CaseMetrics._fields:
            np.testing.assert_allclose(getattr(res.metrics, name)[i], getattr(sol.metrics, name), rtol=1e-12,
                                       atol=1e-300, err_msg=name)
        for name in ("x", "u", "e", "theta_hat", "V4"):
            want = np.asarray(getattr(sol, name))
            # V4(0) is round-off of an exact zero (trajectory initialization): compare
            # on the field's own scale, one column (state component) at a time
            scale = 1e-12 * np.max(np.abs(want), axis=0)
            got = np.asarray(getattr(res.trajectories, name)[i])
            err = np.max(np.abs(got - want) - 1e-12 * np.abs(want) - scale)
            assert err <= 0, (name, i, err)
    np.testing.assert_allclose(res.trajectories.t, sol.t)


def test_unrolled_rk4_stages_equal_the_stage_scan(batch_result, drift_cases):
    # the same arithmetic laid out differently by XLA: equal to round-off
    res = ej.run_batch(drift_cases, "arc", t_final=T_FINAL, t_settle=T_SETTLE, chunk_size=2, stages="unrolled",
                       solver="rk4")
    for name in ej.CaseMetrics._fields:
        np.testing.assert_allclose(getattr(res.metrics, name), getattr(batch_result.metrics, name), rtol=1e-10,
                                   atol=1e-300, err_msg=name)
    # "auto" unrolls only where the longer compile pays
    from ehs_jax.studies._batch import _pick_stages
    assert _pick_stages("auto", int(ej.UNROLL_CASE_STEPS)) == "unrolled"
    assert _pick_stages("auto", int(ej.UNROLL_CASE_STEPS) - 1) == "scan"
    assert _pick_stages("scan", 10 ** 12) == "scan"


def test_metrics_match_an_independent_reduction_of_the_full_trajectory(batch_result, drift_cases):
    sol = _single(drift_cases.case(1), save_every=1)  # every control update
    t, e, u = np.asarray(sol.t), np.asarray(sol.e), np.asarray(sol.u)
    late = t >= T_SETTLE - 1e-12
    m = batch_result.metrics
    np.testing.assert_allclose(m.rms_e[1], np.sqrt(np.mean(e[late] ** 2)), rtol=1e-10)
    np.testing.assert_allclose(m.max_e[1], np.max(np.abs(e[late])), rtol=1e-12)
    # without trajectory initialization the start-up error exceeds the late window's, and max_e must ignore it
    # (the start-up is stiff: RK4 needs dt below ~2e-7 s there)
    sol0 = _single(drift_cases.case(1), t_final=0.004, dt=1e-7, t_settle=0.002, save_every=1, init_trajectory=False)
    e0, late0 = np.abs(np.asarray(sol0.e)), np.asarray(sol0.t) >= 0.002 - 1e-12
    assert e0[~late0].max() > 1.1 * e0[late0].max()  # measured 0.69 against 0.56 mm
    np.testing.assert_allclose(sol0.metrics.max_e, e0[late0].max(), rtol=1e-12)
    np.testing.assert_allclose(m.final_e[1], abs(e[-1]), rtol=1e-12)
    np.testing.assert_allclose(m.max_u[1], np.max(np.abs(u)), rtol=1e-12)
    np.testing.assert_allclose(m.rms_u[1], np.sqrt(np.mean(u ** 2)), rtol=1e-10)
    # a limit that u crosses part of the time (u_limit is traced: no recompilation)
    limit = 0.5 * float(np.max(np.abs(u)))
    low = _single(drift_cases.case(1), save_every=1, u_limit=limit).metrics
    crossing = np.abs(u) >= limit
    assert 0 < crossing.mean() < 1
    np.testing.assert_allclose(low.sat_frac, crossing.mean(), rtol=1e-12)
    np.testing.assert_allclose(low.u_excess, np.sqrt(np.mean(np.maximum(np.abs(u) - limit, 0) ** 2)), rtol=1e-10)
    np.testing.assert_allclose(m.u_excess[1], np.sqrt(np.mean(np.maximum(np.abs(u) - 0.03, 0) ** 2)), atol=1e-15)
    # under a clip at that limit: the applied current stops at the rail, the excess is the demand's beyond it
    clipped = _single(drift_cases.case(1), save_every=1, u_limit=limit, u_max=limit)
    u_clip, u_cmd = np.asarray(clipped.u), np.asarray(clipped.u_cmd)
    np.testing.assert_array_equal(u_clip, np.clip(u_cmd, -limit, limit))
    assert np.max(np.abs(u_cmd)) > 1.1 * limit and clipped.metrics.max_u == pytest.approx(limit, rel=1e-15)
    np.testing.assert_allclose(clipped.metrics.u_excess, np.sqrt(np.mean(np.maximum(np.abs(u_cmd) - limit, 0) ** 2)),
                               rtol=1e-10)
    np.testing.assert_allclose(clipped.metrics.sat_frac, np.mean(np.abs(u_clip) >= limit), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(sol.u_cmd), u)  # no clip: the demand is the current
    ratio = np.asarray(sol.V4)[1:] / np.asarray(sol.V4_bound)[1:]
    np.testing.assert_allclose(m.max_V4_ratio[1], np.max(ratio), rtol=1e-10)
    assert float(m.max_V4_ratio[1]) <= 1.0  # Theorem 1 A on a matched case
    ps = float(drift_cases.case(1).plant.Ps)
    np.testing.assert_allclose(m.max_pressure[1], np.max(np.abs(np.asarray(sol.x)[:, 2])) / ps, rtol=1e-12)
    assert 0 < float(m.max_pressure[1]) < 1


def test_drift_changes_the_true_plant(drift_cases):
    case = drift_cases.case(0)
    still = _single(case._replace(beta_drift=jnp.asarray(0.0)), save_every=SAVE)
    moved = _single(case, save_every=SAVE)
    assert float(case.beta_drift) != 0.0
    assert not np.allclose(np.asarray(still.x[:, 2]), np.asarray(moved.x[:, 2]), rtol=1e-9)


def test_diverged_cases_are_counted_never_dropped(drift_cases):
    # a tiny divergence threshold flags the cases whose transient error exceeds it
    res = ej.run_batch(drift_cases, "arc", t_final=T_FINAL, t_settle=T_SETTLE, chunk_size=2, save_dt=1e-3,
                       divergence_threshold=5e-3)
    flagged = np.asarray(res.metrics.diverged)
    assert np.array_equal(flagged, (res.metrics.status & int(ej.Status.DIVERGED)) != 0)
    assert 0 < flagged.sum() < 3, res.metrics
    s = res.summary()
    assert s["diverged"] == int(flagged.sum()) and s["n"] == 3
    stable_rms = np.asarray(res.metrics.rms_e)[~flagged]
    assert s["rms_e"]["max"] == pytest.approx(float(stable_rms.max()))


def test_plots_draw_from_batch_results(batch_result, drift_cases):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = {"ARC": batch_result}
    for fig in (ej.plot_metric_cdf(results), ej.plot_envelopes(results),
                ej.plot_theta_envelopes(batch_result, drift_cases), ej.plot_V4_bound(results)):
        assert sum(len(a.lines) + len(a.collections) for a in fig.axes) > 0
    plt.close("all")


_SHARDED = textwrap.dedent("""
    import json, os
    import ehs_jax as ej
    assert ej.use_host_devices(2) == 2
    ej.enable_x64()
    import jax, numpy as np
    assert jax.local_device_count() == 2
    cases = ej.sample_cases(jax.random.key(5), 5)
    out = {}
    # fixed steps: the same arithmetic sharded or not, so equal to round-off (adaptive runs compiled
    # into different programs agree to their tolerance only: test_engine's vmap test)
    for solver, save in (("rk4", dict(save_every=50)),):
        kw = dict(t_final=0.01, chunk_size=4, fields=("e",), solver=solver, **save)
        both = ej.run_batch(cases, "arc", **kw)
        one = ej.run_batch(cases, "arc", devices=jax.local_devices()[:1], **kw)
        pairs = zip((both.metrics.rms_e, both.metrics.max_u, both.trajectories.e),
                    (one.metrics.rms_e, one.metrics.max_u, one.trajectories.e))
        diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / (np.abs(np.asarray(b)) + 1e-300)))
                   for a, b in pairs)
        out[solver] = {"diff": diff, "status_equal": bool(np.array_equal(both.metrics.status, one.metrics.status))}
    # the adaptive engine runs one program per device (ej.per_device): the same cases, in the same order,
    # to the tolerance; and a forward-mode tuning gradient likewise.  PID: its programs compile in
    # seconds, and what is checked (which device runs which case, the order back) is the same code
    tight = dict(rtol=1e-10, atol=1e-10)
    both = ej.run_batch(cases, "pid", t_final=0.01, chunk_size=4, **tight)
    one = ej.run_batch(cases, "pid", t_final=0.01, chunk_size=4, devices=jax.local_devices()[:1], **tight)
    diff = max(float(np.max(np.abs(np.asarray(getattr(both.metrics, f)) - np.asarray(getattr(one.metrics, f)))
                            / np.abs(np.asarray(getattr(one.metrics, f))))) for f in ("rms_e", "max_u", "final_e"))
    out["adaptive"] = {"diff": diff, "status_equal": bool(np.array_equal(both.metrics.status, one.metrics.status))}
    tc = ej.tuning_cases(jax.random.key(6), 4)
    grads = [ej.loss_program(tc, "pid", "forward", t_final=0.01, devices=d, **tight)
             for d in (jax.local_devices(), jax.local_devices()[:1])]
    (v2, g2, _), (v1, g1, _) = (p(p.flat0, tc) for p in grads)
    out["forward"] = {"mesh": int(grads[0].mesh.size), "value": abs(float(v2) - float(v1)) / abs(float(v1)),
                      "grad": float(np.max(np.abs(np.asarray(g2) - np.asarray(g1))) / np.max(np.abs(np.asarray(g1))))}
    out["flags"] = os.environ["XLA_FLAGS"]
    print(json.dumps(out))
""")


def test_sharded_run_equals_unsharded_on_two_cpu_devices():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", _SHARDED], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["rk4"]["status_equal"] and result["rk4"]["diff"] <= 1e-13, result
    # a case run on the wrong device's inputs, or results put back in another order, is off by O(1)
    assert result["adaptive"]["status_equal"] and result["adaptive"]["diff"] <= 1e-7, result
    assert result["forward"]["mesh"] == 2 and result["forward"]["value"] <= 1e-7 and result["forward"]["grad"] <= 1e-6, result
    # a device whose share takes a minute longer must not kill the process at the next collective
    # (XLA's default; docs/history.md, "A device that waits a minute")
    wait = f"--xla_cpu_collective_call_terminate_timeout_seconds={ehs_jax.devices.COLLECTIVE_WAIT_S}"
    assert wait in result["flags"].split(), result["flags"]


_CACHED_RUN = """
import sys, jax, ehs_jax as ej
ej.enable_x64()
ej.use_compilation_cache(sys.argv[1], min_compile_time_s=0.0)
events = {"/jax/compilation_cache/compile_requests_use_cache": 0, "/jax/compilation_cache/cache_hits": 0}
jax.monitoring.register_event_listener(lambda name, **kw: events.__setitem__(name, events[name] + 1)
                                       if name in events else None)
cases = ej.sample_cases(jax.random.key(0), 4)
for scenario in (ej.MATCHED, ej.REALISTIC):   # continuous control, and sampled data (ZOH)
    jax.block_until_ready(ej.run_batch(cases, "pid", scenario=scenario, t_final=0.01).metrics.rms_e)
print(events["/jax/compilation_cache/compile_requests_use_cache"], events["/jax/compilation_cache/cache_hits"])
"""


def test_a_rerun_loads_every_compiled_program_from_the_cache(tmp_path):
    # A program that embeds a host callback (diffrax checks traced integration limits
    # with one) is compiled on every run and never stored: the re-run would show a miss.
    def run():
        out = subprocess.run([sys.executable, "-c", _CACHED_RUN, str(tmp_path / "cache")], capture_output=True,
                             text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        return [int(v) for v in out.stdout.strip().splitlines()[-1].split()]

    requests, hits = run()
    assert hits < requests            # an empty cache: programs compiled and stored
    requests, hits = run()
    assert requests > 0 and hits == requests, (requests, hits)


# ---------------------------------------------------------------- worst case

def test_worst_case_search_ascends_stays_in_the_box_and_has_exact_gradients():
    from ehs_jax.studies import _worst_case as wc_mod
    from ehs_jax import prepare_batch

    box = wc_mod._default_box(SETUP)
    key = jax.random.key(4)
    q = jax.random.uniform(jax.random.split(key)[0], (2, 6), dtype=jnp.float64)  # the search's own starts
    # Smooth (tanh) friction for the derivative check: with the Coulomb plant the
    # discrete map jumps wherever an RK4 stage's velocity changes sign, and a
    # central difference that straddles such a jump is not a derivative
    # (measured: 24 % off at h = 1e-5 on one start, exact at 1e-6), while AD
    # differentiates the piecewise-smooth map exactly.
    # And fixed steps: an adaptive solve's step sequence changes with the point,
    # so finite differences of it are noise below ~tolerance / h (see
    # test_gradients, which checks the adaptive derivative another way).
    smooth = ej.MATCHED._replace(plant_friction="tanh")
    tight = dict(solver="rk4", dt=2e-5)
    # the search's own programs: ARC and DRC on a controller axis, the batch prepared and placed as the
    # search prepares and places it, at the shapes it uses ((2, 2, 6) for gradients, (2, 8, 6) for its
    # random baseline), so that the joint search below reuses these compilations
    _, first, configs = wc_mod._family(["arc", "drc"])
    static, init_trajectory, traced = prepare_batch(ej.cases_from_unit(q, box, SETUP), first, setup=SETUP,
                                                    t_final=T_FINAL, t_settle=T_SETTLE, scenario=smooth, **tight)
    mesh, put, shared = wc_mod._lanes(2, (traced, configs, box, SETUP), None)
    value, _, grad = wc_mod._value_and_grad(static, init_trajectory, mesh, *shared, put(jnp.stack([q, q])))
    mesh_8, put_8, shared_8 = wc_mod._lanes(8, (traced, configs, box, SETUP), None)

    def forward(points):  # (n, 6) -> (2, n) rms_e, evaluated 8 points per call
        out = [wc_mod._forward(static, init_trajectory, mesh_8, *shared_8, put_8(jnp.stack([points[i:i + 8]] * 2)))[0]
               for i in range(0, points.shape[0], 8)]
        return jnp.concatenate(out, axis=1)

    h = 1e-5
    shifts = jnp.concatenate([h * jnp.eye(6), -h * jnp.eye(6)])  # (12, 6): +h e_j, then -h e_j
    points = (q[:, None, :] + shifts[None]).reshape(-1, 6)      # (24, 6): start-major
    shifted = forward(jnp.concatenate([points, q, jnp.tile(q, (3, 1))]))  # (2, 32): padded to 4 calls of 8
    np.testing.assert_allclose(value, shifted[:, 24:26], rtol=1e-12)
    by_start = shifted[:, :24].reshape(2, 2, 12)                 # (controller, start, +h e_j | -h e_j)
    fd = (by_start[..., :6] - by_start[..., 6:]) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9 * float(jnp.max(jnp.abs(value))))

    # ARC and DRC searched together (one program, a controller axis) from the same starts
    found = ej.worst_case_search(key, ["arc", "drc"], setup=SETUP, scenario=smooth, t_final=T_FINAL,
                                 t_settle=T_SETTLE, n_starts=2, n_iters=3, learning_rate=0.05, **tight)
    for i, c in enumerate(("arc", "drc")):
        np.testing.assert_allclose(found[c].history[0], value[i], rtol=1e-12)
    w = found["arc"]
    assert w.history.shape == (4, 2) and w.random_rms.shape == (8,) and w.n_simulations == 8
    assert np.all(np.diff(w.history.max(axis=1)) > 0)  # each ascent step raised the worst start
    assert w.rms_e == pytest.approx(float(w.history.max()))
    assert np.all((w.q >= 0) & (w.q <= 1))
    assert np.all(np.asarray(SETUP.bounds.contains(w.theta))) and 0 <= w.amplitude <= box.amplitude
    assert w.ratio == pytest.approx(w.rms_e / w.random_worst)
    json.dumps(w.as_dict(), allow_nan=False)
    with pytest.raises(ValueError, match="variants of one law"):
        ej.worst_case_search(key, ["arc", "pid"], t_final=T_FINAL)
    with pytest.raises(ValueError, match="learning_rate must be a finite number > 0"):
        ej.worst_case_search(key, "arc", t_final=T_FINAL, learning_rate=-0.05)


def test_worst_case_ratio_to_a_diverged_random_sample_is_no_number():
    from ehs_jax.studies._worst_case import _default_box, _result

    box = _default_box(SETUP)
    hist = np.array([[1e-4, 2e-4], [3e-4, 2.5e-4]])      # (iterations, starts)
    ok = np.zeros((2, 2), np.int32)
    pts = np.full((2, 2, 6), 0.5)
    kw = dict(box=box, n_random=4, search_s=1.0, random_s=1.0)
    calm = _result(hist, ok, pts, np.array([1e-4, 2e-4, 1.5e-4, 1e-5]), np.zeros(4, np.int32), **kw)
    assert calm.rms_e == 3e-4 and calm.ratio == pytest.approx(1.5) and calm.random_diverged == 0
    diverged = np.array([0, int(ej.Status.DIVERGED), 0, 0], np.int32)
    wild = _result(hist, ok, pts, np.array([1e-4, 2e-4, 1.5e-4, 1e-5]), diverged, **kw)
    d = wild.as_dict()
    assert d["random_worst_rms_e"] is None and d["ratio_to_random"] is None and d["random_diverged"] == 1
    assert d["rms_e"] == pytest.approx(3e-4)
    json.dumps(d, allow_nan=False)


def test_one_rule_says_which_current_a_study_counts():
    setup = ej.default_setup()
    assert ej.counted_current(None, scenario=ej.MATCHED, setup=setup) == ej.VALVE_CURRENT_LIMIT == 0.03
    assert ej.counted_current(None, scenario=ej.REALISTIC, setup=setup._replace(u_limit=1.0)) == ej.REALISTIC.u_max
    assert ej.counted_current(None, scenario=ej.MATCHED, setup=setup._replace(u_limit=0.01)) == 0.01
    assert ej.counted_current(0.02, scenario=ej.REALISTIC, setup=setup) == 0.02
    # run_batch counts against it: a setup's tiny limit is exceeded all the time
    cases = _cases(2)
    low = ej.run_batch(cases, "pid", setup=setup._replace(u_limit=1e-12), t_final=T_FINAL, solver="rk4")
    np.testing.assert_array_equal(np.asarray(low.metrics.sat_frac), 1.0)
