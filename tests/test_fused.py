"""The fused engine: its step against diffrax's, its runs against the diffeqsolve engine, refilled lanes, the early stop."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej
from ehs_jax.numerics._erk import erk_step, pi_init, pi_update, tableau_of



def _van_der_pol(t, y, mu=5.0):
    # forced, so that a stage evaluated at the wrong time changes the steps
    return jnp.stack([y[1], mu * (1 - y[0] ** 2) * y[1] - y[0] + jnp.sin(3.0 * t)])


def _solve_fused(method, y0, t1, rtol, atol, dt0, stages="unrolled"):
    """A plain adaptive solve on erk_step + pi_update, diffrax's clip to the end included."""
    tab = tableau_of(method)
    f = lambda t, y: (_van_der_pol(t, y), None)  # noqa: E731

    def body(c):
        t, y, fy, h, pi, n_acc, n_rej = c
        t_next = jnp.minimum(t + h, t1)
        t_next = jnp.where(t_next > t1 - 1e-10, t1, t_next)
        hh = t_next - t
        y1, err, f1, _ = erk_step(f, tab, t, y, fy, hh, stages=stages)
        scaled = err / (atol + jnp.maximum(jnp.abs(y), jnp.abs(y1)) * rtol)
        accept, h_next, pi = pi_update(jnp.sqrt(jnp.mean(scaled ** 2)), hh, pi, pcoeff=0.4, icoeff=0.3,
                                       error_order=tab.error_order)
        keep = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
        return (keep(t_next, t), keep(y1, y), keep(f1, fy), h_next, pi, n_acc + accept.astype(jnp.int32),
                n_rej + (~accept).astype(jnp.int32))

    zero = jnp.zeros((), jnp.int32)
    c0 = (jnp.zeros(()), y0, _van_der_pol(0.0, y0), jnp.asarray(dt0), pi_init(jnp.float64), zero, zero)
    t, y, _, _, _, n_acc, n_rej = jax.lax.while_loop(lambda c: c[0] < t1, body, c0)
    return y, int(n_acc), int(n_rej)


@pytest.mark.parametrize("stages", ["unrolled", "scan"])
@pytest.mark.parametrize("method", [dfx.Tsit5, dfx.Dopri5, dfx.Dopri8])
def test_fused_step_is_diffrax_step(method, stages):
    """The same tableau, error norm and PI rule as diffeqsolve: the same accepted and rejected steps, the same end.

    Catches a wrong stage weight or node, a wrong error weight, a wrong error
    order or PI exponent, a wrong factor clip after a rejection, a wrong node
    (each changes the step sequence of this stiff-ish forced Van der Pol run),
    in either stage layout (the scan's padded rows included).
    """
    y0 = jnp.asarray([2.0, 0.0])
    rtol = atol = 1e-7
    y, n_acc, n_rej = _solve_fused(method, y0, 3.0, rtol, atol, 0.5, stages)
    sol = dfx.diffeqsolve(dfx.ODETerm(lambda t, y, a: _van_der_pol(t, y)), method(), 0.0, 3.0, 0.5, y0,
                          stepsize_controller=dfx.PIDController(rtol=rtol, atol=atol, pcoeff=0.4, icoeff=0.3),
                          max_steps=100_000)
    assert n_rej > 0  # the run exercises the rejection branch
    assert (n_acc, n_rej) == (int(sol.stats["num_accepted_steps"]), int(sol.stats["num_rejected_steps"]))
    np.testing.assert_allclose(y, sol.ys[-1], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("stages", ["unrolled", "scan"])
def test_stage_aux_is_each_stage_at_its_node_and_state(stages):
    """With stage_aux, row i is the aux of stage i + 2, evaluated at t0 + c_i h on that stage's state.

    The fused engine integrates its quadrature channels from these rows by the
    solution weights, so a row out of order, at the wrong node, or a last row
    that is not the step's end would change every RMS metric.  The state of
    stage i + 2 is checked against the tableau written out independently.
    """
    tab = tableau_of(dfx.Tsit5)
    f = lambda t, y: (_van_der_pol(t, y), (t, y))  # noqa: E731
    t0, h, y0 = jnp.asarray(0.3), jnp.asarray(0.05), jnp.asarray([2.0, -1.0])
    y1, _, _, (ts, ys) = erk_step(f, tab, t0, y0, _van_der_pol(t0, y0), h, stages=stages, stage_aux=True)
    np.testing.assert_allclose(ts, 0.3 + 0.05 * np.asarray(tab.c), rtol=1e-15)
    ks, expected = [np.asarray(_van_der_pol(t0, y0))], []
    for ci, row in zip(tab.c, tab.a):
        yi = np.asarray(y0) + 0.05 * sum(w * k for w, k in zip(row, ks))
        expected.append(yi)
        ks.append(np.asarray(_van_der_pol(0.3 + ci * 0.05, jnp.asarray(yi))))
    np.testing.assert_allclose(ys, np.stack(expected), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(ys[-1], y1, rtol=1e-15)


def test_tableau_of_other_solvers_is_none():
    """Implicit and non-Runge-Kutta solvers run under diffeqsolve."""
    assert tableau_of(dfx.Kvaerno5) is None and tableau_of(dfx.Euler()) is None
    assert tableau_of(dfx.Tsit5()).name == "tsit5"


def test_the_monitor_wraps_an_implicit_solver_transparently():
    """Kvaerno5 (implicit) under the diffeqsolve engine's Monitored wrapper: the same steps and end as unwrapped,
    and the maximum of |y0| over the step ends against SciPy's Radau on the same problem."""
    from scipy.integrate import solve_ivp

    from ehs_jax.simulation._monitored import Monitored

    y0 = jnp.array([2.0, 0.0])
    monitor = lambda t, y, f: ((jnp.abs(y[0]), jnp.abs(f[1])), (True, True))  # noqa: E731
    kw = dict(t0=0.0, t1=3.0, dt0=0.01, y0=y0, stepsize_controller=dfx.PIDController(rtol=1e-8, atol=1e-8),
              saveat=dfx.SaveAt(t1=True, solver_state=True), max_steps=100_000)
    term = dfx.ODETerm(lambda t, y, a: _van_der_pol(t, y))
    plain = dfx.diffeqsolve(term, dfx.Kvaerno5(), **kw)
    wrapped = dfx.diffeqsolve(term, Monitored(dfx.Kvaerno5(), monitor, refine=0), **kw)
    np.testing.assert_array_equal(np.asarray(wrapped.ys), np.asarray(plain.ys))
    assert int(wrapped.stats["num_steps"]) == int(plain.stats["num_steps"])
    ref = solve_ivp(lambda t, y: np.asarray(_van_der_pol(t, jnp.asarray(y))), (0.0, 3.0), np.asarray(y0),
                    method="Radau", rtol=1e-11, atol=1e-11, dense_output=True)
    expected = np.max(np.abs(ref.sol(np.linspace(0.0, 3.0, 30001))[0]))
    assert float(wrapped.solver_state[1].best[0]) == pytest.approx(expected, rel=1e-6)


@pytest.fixture(scope="module")
def setup():
    return ej.default_setup()


def _metrics(setup, adjoint, t_final=0.3):
    s = setup
    return ej.simulate(s.plant, s.model, ej.ARCGains(), s.bounds, s.ref, t_final=t_final, theta_hat0=s.theta_hat0,
                       disturbance=s.disturbance, ts=[t_final], adjoint=adjoint).metrics


def test_fused_engine_matches_diffeqsolve_engine(setup):
    """The default benchmark on the fused engine (adjoint="forward") and under diffeqsolve ("reverse").

    The two step the same tableau under the same PI rule; they differ in how a
    step meets t_settle (diffrax steps to just before it and restarts just
    after, so its max_e never samples t_settle itself, where the fused
    engine's does: on a horizon whose late maximum lies at the window's start
    the two differ by a step's change of |e|), so their metrics agree to the
    tolerance, not to round-off.  The 2 s benchmark's late maximum is
    interior.  Catches a fused engine whose quadrature, late window, maxima
    or peak refinement differs from the reference engine's.
    """
    fused, ref = _metrics(setup, "forward", 2.0), _metrics(setup, "reverse", 2.0)
    for name in ("rms_e", "max_e", "rms_u", "final_e", "max_V4_ratio", "force_limit_frac"):
        np.testing.assert_allclose(getattr(fused, name), getattr(ref, name), rtol=1e-5, atol=1e-15, err_msg=name)
    np.testing.assert_allclose(fused.max_u, ref.max_u, rtol=1e-4)
    assert int(fused.status) == int(ref.status) == 0
    assert abs(int(fused.n_steps) - int(ref.n_steps)) <= 0.02 * int(ref.n_steps)


@pytest.fixture(scope="module")
def mixed_cases():
    """Ten matched cases whose costs differ by far more than 100x: eight sampled (one of them runs away at
    the force limit after ~19 ms, RUNAWAY), and two copies started 1.5 m off the reference, which diverge at
    their first step."""
    cases = ej.sample_cases(jax.random.key(0), 256).take(np.array([183, 213, 0, 1, 2, 3, 4, 5, 6, 7]))
    x0 = np.asarray(cases.x0).copy()
    x0[[4, 7], 0] = 1.5
    return cases._replace(x0=jnp.asarray(x0))


def _fields(m):
    return {name: np.asarray(getattr(m, name)) for name in ej.CaseMetrics._fields}


def test_refilled_lanes_give_each_case_its_own_metrics(mixed_cases):
    """Two lanes work through a queue of ten cases (hardest first) whose costs differ by >100x; each case's
    metrics are those it has when run alone (to the solver's tolerance).

    Catches a refill that scatters a lane's metrics or saved points to the wrong case, gathers the wrong case's
    inputs, keeps a finished lane's state (or step size, or controller state, or maxima, or saved points) in
    its next case, or drops a case.
    """
    one_device = jax.devices()[:1]
    saving = dict(save_dt=0.005, fields=("e", "u", "x"))
    batch = ej.run_batch(mixed_cases, "arc", t_final=0.05, devices=one_device, group=ej.Pilot(lanes=2), **saving)
    steps = batch.metrics.n_steps + batch.metrics.n_rejected
    assert steps.max() > 100 * steps.min()  # the premise: the lanes' cases end far apart
    assert batch.order is not None and batch.lane_efficiency > 0.5
    alone = [ej.run_batch(mixed_cases.take(np.array([i])), "arc", t_final=0.05, devices=one_device, **saving)
             for i in range(mixed_cases.n)]
    # each case's saved points are its own: those it saves alone and, for one case, those of a single run's
    # own saving (simulate: the lane's interpolation, not the batch's scatter of rows); rows after a failed
    # run's end hold its last state.  Where a case takes the same steps in both programs its rows agree to
    # round-off (measured <= 2e-8 of each component's scale); where the steps part (cases 2, 3, 5, 6, 9 on
    # one run: 196 against 203 steps, ...) they agree to the solver's global error (measured <= 2.3e-4 of
    # the scale, Q_L's); a row of the wrong case or interpolated on the wrong step is off by O(1e-2) or more
    traj, t_end = batch.trajectories, batch.metrics.t_end
    scales = np.array([1e-2, 1e-1, 1e6, 2e-5])  # x_L, v, P_L, Q_L (ej.STATE_SCALES)

    def agree(i, x, u, metrics, k=0):
        """Case i's rows against (x, u) of a run whose step counts are metrics[k]'s."""
        same = (int(batch.metrics.n_steps[i]), int(batch.metrics.n_rejected[i])) == (
            int(np.ravel(metrics.n_steps)[k]), int(np.ravel(metrics.n_rejected)[k]))
        off_x = np.max(np.abs(traj.x[i] - x) / scales)
        off_u = np.max(np.abs(traj.u[i] - u)) / np.max(np.abs(u))  # measured <= 6e-7 with equal steps
        assert off_x <= (1e-7 if same else 1e-3) and off_u <= (1e-5 if same else 1e-3), \
            f"case {i}: x {off_x:.2e} of the scale, u {off_u:.2e}, same steps: {same}"

    for i, single in enumerate(alone):
        if not bool(batch.metrics.failed[i]):
            agree(i, single.trajectories.x[0], single.trajectories.u[0], single.metrics)
    s, c = ej.default_setup(), mixed_cases.case(8)
    run = ej.simulate(c.plant, s.model, ej.ARCGains(), s.bounds, s.ref, t_final=0.05, theta_hat0=c.theta_hat0,
                      disturbance=c.disturbance, x0=c.x0, beta_drift=c.beta_drift, ts=traj.t, adjoint="forward")
    agree(8, run.x, run.u, run.metrics)
    for i in np.flatnonzero(np.asarray(batch.metrics.failed)):
        after = np.asarray(traj.t) > t_end[i]
        assert after.any() and (traj.x[i, after] == traj.x[i, after][:1]).all(), f"case {i}"
    # the same outcome, and metrics equal to the solver's tolerance: the batch and the single run are two
    # compiled programs, whose last-bit differences can flip a step's acceptance (measured: one run gave
    # every case its steps exactly, another gave case 2 196 accepted steps against 203); the runaway case's
    # current at its stop (1.09 A, the law dividing by a vanishing flow gain) is ill-conditioned (4e-6 apart
    # with equal steps).  A wrong case's metrics are off by O(1).
    for i, single in enumerate(alone):
        got, want = _fields(batch.metrics), _fields(single.metrics)
        assert got["status"][i] == want["status"][0], f"case {i}"
        assert abs(int(got["n_steps"][i]) - int(want["n_steps"][0])) <= 0.05 * int(want["n_steps"][0]) + 2
        # measured where the steps part: rms_e <= 1e-7; max_u 1.2e-4, max_V4_ratio 2.5e-5, max_e 3e-6 (the
        # design notes' figure for sampled maxima across programs is ~3e-3); rms_u up to 1.16e-3 (case 3:
        # 886 against 884 steps, rms_e 8e-13 apart), its quadrature being outside the error norm across u's
        # jumps where Q_L changes sign under load, O(jump x h / T) each with T = 0.05 s here (docs/engine.md)
        scale = 10.0 if want["status"][0] & int(ej.Status.RUNAWAY) else 1.0
        for name, rtol in (("rms_e", 1e-6), ("rms_u", 3e-3), ("t_end", 1e-6), ("max_e", 3e-3), ("final_e", 3e-3),
                           ("max_u", 3e-3), ("max_V4_ratio", 3e-3), ("max_pressure", 3e-3)):
            np.testing.assert_allclose(got[name][i], want[name][0], rtol=scale * rtol, atol=0,
                                       err_msg=f"case {i}, {name}")
    status = batch.metrics.status
    assert (status[[4, 7]] & int(ej.Status.DIVERGED)).all() and steps[4] <= 2 and steps[7] <= 2


def test_runaway_case_stops_flagged(mixed_cases):
    """A case that runs into the force limit (the law's current to 5e5 A) stops at 1 A, flagged RUNAWAY, in a
    bounded number of steps; summaries count it, and exclude it as failed.  Catches an early stop that never
    fires (the case would take ~20,000 steps to its force limit), fires on a good case, or is not counted."""
    res = ej.run_batch(mixed_cases.take(np.array([0, 1])), "arc", t_final=0.05, devices=jax.devices()[:1])
    m = res.metrics
    assert m.status[0] & int(ej.Status.RUNAWAY) and not m.status[0] & int(ej.Status.DIVERGED)
    assert m.failed[0] and m.t_end[0] < 0.05 and 1.0 < m.max_u[0] < 10.0
    assert m.n_steps[0] + m.n_rejected[0] < 5000
    assert m.status[1] == 0 and m.t_end[1] == 0.05
    assert res.summary()["runaway"] == 1 and res.summary()["rms_e"]["max"] == pytest.approx(float(m.rms_e[1]))


def test_fused_run_budget_divergence_and_saved_points(setup):
    """One run on the fused engine (simulate, adjoint="forward"): the step budget counts accepted and rejected
    steps (MAX_STEPS, not DIVERGED); a threshold crossed within it is DIVERGED; the saved points,
    interpolated on the accepted steps, agree with the diffeqsolve engine's (its own interpolant) to the
    tolerance.  Catches a budget that never ends a run, a divergence reported as the integrator's, and
    saved rows at the wrong time or interpolated between the wrong points."""
    s = setup
    ts = np.linspace(0.0, 0.2, 9)

    def sim(adjoint, **kw):
        return ej.simulate(s.plant, s.model, ej.ARCGains(), s.bounds, s.ref, t_final=0.2, theta_hat0=s.theta_hat0,
                           disturbance=s.disturbance, ts=ts, adjoint=adjoint, **kw)

    short = sim("forward", max_steps=20)
    m = short.metrics
    assert int(m.status) == int(ej.Status.MAX_STEPS) and bool(m.failed) and not bool(m.diverged)
    assert 0 < float(m.t_end) < 0.2 and int(m.n_steps) + int(m.n_rejected) == 20
    tight = sim("forward", max_steps=20, divergence_threshold=1e-4)
    assert int(tight.status) & int(ej.Status.DIVERGED) and not int(tight.status) & int(ej.Status.MAX_STEPS)
    fused, ref = sim("forward"), sim("reverse")
    assert int(fused.status) == 0
    # the tolerance: atol = 1e-6 in units of each component's scale (ej.STATE_SCALES: x_L 1 cm, v 0.1 m/s,
    # P_L 1 MPa; x_v's, 10 um, through Q_L's); a row 25 ms off is ~1e-3 m off
    for k, scale in enumerate((1e-2, 1e-1, 1e6, 1e-5)):
        np.testing.assert_allclose(fused.x[:, k], ref.x[:, k], rtol=1e-5, atol=1e-6 * scale, err_msg=f"x[{k}]")
    np.testing.assert_allclose(fused.e, ref.e, rtol=0, atol=1e-8)


def test_auto_stages_unroll_a_batch_from_the_same_size_as_rk4():
    """run_batch's stages="auto": the fused engine's stages unrolled from UNROLL_CASE_STEPS case-steps (cases x
    t_final / the setup's dt, RK4's count) on, scanned below; an Adaptive object keeps its own layout."""
    dt = ej.default_setup().dt
    big = int(round(ej.UNROLL_CASE_STEPS * dt / 2.0))  # cases of 2 s that reach the threshold
    for n, want in ((big, "unrolled"), (big - 1, "scan")):
        cases = ej.sample_cases(jax.random.key(0), n)
        for solver in ("tsit5", "rk4"):
            static = ej.prepare_batch(cases, "arc", t_final=2.0, solver=solver, stages="auto")[0]
            assert static.solver.stages == want, (n, solver)
    own = ej.prepare_batch(ej.sample_cases(jax.random.key(0), big), "arc", t_final=2.0, stages="auto",
                           solver=ej.Adaptive(stages="scan"))[0]
    assert own.solver.stages == "scan"
