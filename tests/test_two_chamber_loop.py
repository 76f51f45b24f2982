"""The two-chamber cylinder in the closed loop: the reduction over a run, the off-centre departure,
batch plumbing, the force limit as a physical event, gradients, and clear errors.

The cylinder's own equations are checked in test_cylinder.py; here the references are the paper's
plant (6) run by the same engine, single simulations against run_batch, densely saved trajectories
against the integrated metrics, and central differences against jax.grad.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej

SETUP = ej.default_setup()
TIGHT = dict(rtol=1e-9, atol=1e-9)
# the reduction's assumptions: no air, no external leakage (it moves the mean pressure), and a
# laminar region far below any port's pressure drop
REDUCING = ej.CylinderParams(air_fraction=0.0, C_ext=0.0, C_in=SETUP.plant.Ctm, dp_laminar=1e-3)


def _pair(ref, t_final, cylinder=REDUCING, **kw):
    """(paper plant with P_s - P_r, two-chamber plant) closed loops under ARC, same engine and tolerances."""
    paper = dataclasses.replace(SETUP.plant, Ps=SETUP.plant.Ps - cylinder.P_r)
    common = dict(t_final=t_final, theta_hat0=SETUP.theta_hat0, disturbance=SETUP.disturbance, save_dt=1e-3,
                  **TIGHT, **kw)
    a = ej.simulate(paper, SETUP.model, SETUP.gains, SETUP.bounds, ref, **common)
    b = ej.simulate(SETUP.plant, SETUP.model, SETUP.gains, SETUP.bounds, ref, cylinder=cylinder, **common)
    return a, b


def test_closed_loop_reduces_to_the_papers_plant_near_the_centre():
    """A 0.5 mm sinusoid about the centre: the two-chamber loop is the paper's loop to 1e-9 m and 1e-6 of P_L.

    The tolerances leave the integration error (1e-9 of the state scales, 1e-11 m and 1e-3 Pa) and the
    volume asymmetry A x_L / (Vt/2) <= 1e-3, which enters P_L only at second order, a wide margin;
    a wrong area, volume, port drop, k or leakage split moves both by orders of magnitude more.
    """
    ref = ej.sinusoid(amplitude=5e-4)
    a, b = _pair(ref, 0.5)
    assert int(a.status) == int(b.status) == 0
    P_L = np.asarray(ej.load_pressure(b.x[:, 2], b.x[:, 3], REDUCING))
    assert np.max(np.abs(b.x[:, 0] - a.x[:, 0])) < 1e-9
    assert np.max(np.abs(P_L - a.x[:, 2])) < 1e-6 * np.max(np.abs(a.x[:, 2]))
    assert np.max(np.abs(b.x[:, 4] - a.x[:, 3])) < 1e-6 * np.max(np.abs(a.x[:, 3]))
    # the mean pressure stays at (P_s + P_r)/2 to the volume asymmetry's first order
    mean = 0.5 * (b.x[:, 2] + b.x[:, 3])
    assert np.max(np.abs(mean - 0.5 * (SETUP.plant.Ps + REDUCING.P_r))) < 1e-3 * SETUP.plant.Ps


def test_the_plants_depart_off_centre_where_the_chambers_differ():
    """The same 5 mm sinusoid at the centre and about x_L = 0.08 m (V1/V2 = 1.16/0.84):
    off-centre the two-chamber P_L departs from (6) by far more than at the centre."""
    departures = []
    for offset in (0.0, 0.08):
        ref = ej.sinusoid(amplitude=5e-3, offset=offset)
        x0 = jnp.array([offset, 0.0, 0.0, 0.0])
        a, b = _pair(ref, 0.3, x0=x0, init_trajectory=True)
        assert int(a.status) == int(b.status) == 0
        P_L = np.asarray(ej.load_pressure(b.x[:, 2], b.x[:, 3], REDUCING))
        departures.append(np.max(np.abs(P_L - a.x[:, 2])) / np.max(np.abs(a.x[:, 2])))
    centre, off = departures
    assert off > 30 * centre and off > 1e-4, departures


def test_run_batch_takes_each_cases_own_cylinder():
    """run_batch under plant="two-chamber" equals single simulations with each case's drawn cylinder."""
    cases = ej.sample_cases(jax.random.key(3), 3)
    scenario = ej.MATCHED._replace(name="two-chamber", plant="two-chamber")
    # fixed steps: an adaptive run's step sequence differs at round-off between a vmapped and a single run
    rk4 = dict(solver="rk4", dt=SETUP.dt)
    res = ej.run_batch(cases, "arc", scenario=scenario, t_final=0.05, t_settle=0.025, chunk_size=2, **rk4)
    assert len(set(np.asarray(cases.cylinder.V1_0).tolist())) == 3  # three different cylinders
    for i in range(3):
        c = cases.case(i)
        opts = scenario.options() | {"cylinder": c.cylinder}
        sol = ej.simulate(c.plant, SETUP.model, SETUP.gains, SETUP.bounds, SETUP.ref, t_final=0.05, t_settle=0.025,
                          theta_hat0=c.theta_hat0, disturbance=c.disturbance, x0=c.x0, u_limit=0.03, **opts, **rk4)
        for name in ej.CaseMetrics._fields:
            np.testing.assert_allclose(getattr(res.metrics, name)[i], getattr(sol.metrics, name), rtol=1e-12,
                                       atol=1e-300, err_msg=name)
    paper = ej.run_batch(cases, "arc", t_final=0.05, t_settle=0.025, chunk_size=2, **rk4)
    assert not np.allclose(paper.metrics.rms_e, res.metrics.rms_e, rtol=1e-6)  # the cylinder matters


def test_sample_cases_draws_cylinders_within_their_spreads_on_their_own_stream():
    """Volumes split about the nominal with V1_0 + V2_0 fixed (theta3 stays the drawn one), leakages and air
    within [0.5, 1.5] x nominal; the other fields are the same whatever the cylinder options."""
    nominal = ej.CylinderParams()
    a = ej.sample_cases(jax.random.key(5), 256)
    b = ej.sample_cases(jax.random.key(5), 256, cylinder=ej.CylinderParams(air_fraction=0.01),
                        cylinder_spreads=ej.CylinderSpreads(split=0.0, alpha=0.05))
    cyl = a.cylinder
    np.testing.assert_allclose(cyl.V1_0 + cyl.V2_0, nominal.V1_0 + nominal.V2_0, rtol=1e-15)
    split = np.asarray(cyl.V1_0) / nominal.V1_0 - 1.0
    assert np.all(np.abs(split) <= 0.1) and np.ptp(split) > 0.15
    for name in ("C_in", "C_ext", "air_fraction"):
        ratio = np.asarray(getattr(cyl, name)) / getattr(nominal, name)
        assert np.all((ratio >= 0.5) & (ratio <= 1.5)) and np.ptp(ratio) > 0.8, name
    np.testing.assert_array_equal(cyl.alpha, 1.0)
    np.testing.assert_array_equal(b.cylinder.V1_0, nominal.V1_0)
    assert np.all(np.abs(np.asarray(b.cylinder.alpha) - 1.0) <= 0.05) and np.ptp(b.cylinder.alpha) > 0.05
    for field in ("plant", "disturbance", "x0", "theta_hat0", "beta_drift"):
        for x, y in zip(jax.tree_util.tree_leaves(getattr(a, field)), jax.tree_util.tree_leaves(getattr(b, field))):
            np.testing.assert_array_equal(x, y, err_msg=field)


@pytest.fixture(scope="module")
def pushed():
    """A stiff PID (20x the default kp) against a large step: |P_L| reaches the stall pressure."""
    pid = dataclasses.replace(SETUP.pid_gains, kp=20 * SETUP.pid_gains.kp)
    ref = ej.point_to_point(0.0, 0.08, 0.0, 0.05)
    common = dict(t_final=0.2, theta_hat0=SETUP.theta_hat0, controller="pid", save_dt=1e-4, t_settle=0.1)
    two = ej.simulate(SETUP.plant, SETUP.model, pid, None, ref, cylinder=ej.CylinderParams(), **common)
    liquid = ej.simulate(SETUP.plant, SETUP.model, pid, None, ref, cylinder=ej.CylinderParams(air_fraction=0.0),
                         **common)
    paper = ej.simulate(SETUP.plant, SETUP.model, pid, None, ref, **common)
    return two, paper, liquid


def test_force_limit_is_a_physical_event_of_the_two_chamber_plant(pushed):
    """Two chambers: P_L reaches the stall pressure and the run is FORCE_LIMITED, not DIVERGED; the
    pressures stay physical: > 0 (entrained air; the same run with a pure liquid goes into tension,
    about -0.26 MPa), and above supply only while decelerating, where the flow reverses into the supply
    (measured 1.10 P_s).  The paper's clipped plant on the same run drives |P_L| to 3.7 P_s."""
    two, paper, liquid = pushed
    p = SETUP.plant
    status = int(two.status)
    assert status & ej.Status.FORCE_LIMITED and not status & ej.Status.DIVERGED
    P = np.asarray(two.x[:, 2:4])
    assert P.min() > 0 and np.asarray(liquid.x[:, 2:4]).min() < -1e5
    assert p.Ps < P.max() < 1.15 * p.Ps
    assert float(two.metrics.max_pressure) >= 1.0 - 1e-6
    assert float(paper.metrics.max_pressure) > 3.0  # |P_L| / P_s of the clipped model
    assert 0 < float(two.metrics.force_limit_frac) < 1


def test_time_at_the_force_limit_is_the_trajectorys(pushed):
    """force_limit_frac, integrated as a quadrature by the solver, against the fraction of 2001 saved points
    at the limit: they agree to the sampling's resolution (a few saved intervals per crossing)."""
    two = pushed[0]
    cyl = ej.CylinderParams()
    P_L = np.asarray(ej.load_pressure(two.x[:, 2], two.x[:, 3], cyl))
    at = np.abs(P_L) >= (1 - 1e-6) * (SETUP.plant.Ps - cyl.P_r)
    crossings = int(np.sum(at[1:] != at[:-1]))
    sampled = at.mean()
    assert sampled > 0.01
    assert abs(float(two.metrics.force_limit_frac) - sampled) <= (crossings + 1) / (at.size - 1)


def test_gradient_through_the_two_chamber_loop_matches_finite_differences():
    """d rms_e / d C_in and d air_fraction by forward-mode AD through a fixed-step (RK4) two-chamber run,
    against central differences (relative step 1e-4; the map is smooth in both, so O(h^2) ~ 1e-8 agreement).

    Forward mode: two parameters, and the plant's derivative rules are the same in either mode (reverse
    mode through the fixed-step engine is test_controller's gradient test)."""
    cyl0 = ej.CylinderParams()

    def rms(c_in, air):
        cyl = dataclasses.replace(cyl0, C_in=c_in, air_fraction=air)
        sol = ej.simulate(SETUP.plant, SETUP.model, SETUP.gains, SETUP.bounds, SETUP.ref, t_final=0.02,
                          t_settle=0.01, solver="rk4", dt=2e-5, theta_hat0=SETUP.theta_hat0, cylinder=cyl,
                          plant_friction="tanh", x0=jnp.array([1e-3, 0.0, 1e5, 0.0]), save_every=1000,
                          adjoint="forward")
        return sol.metrics.rms_e

    x = (jnp.asarray(cyl0.C_in), jnp.asarray(cyl0.air_fraction))
    grad = jax.jit(jax.jacfwd(rms, argnums=(0, 1)))(*x)
    f = jax.jit(rms)
    for i, g in enumerate(grad):
        h = 1e-4 * x[i]
        up = list(x)
        down = list(x)
        up[i], down[i] = x[i] + h, x[i] - h
        fd = (f(*up) - f(*down)) / (2 * h)
        assert abs(float(fd)) > 0
        np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)


def test_bad_two_chamber_input_is_refused_clearly():
    """A cylinder that empties over the stroke, a bad plant name, Cases without a cylinder, a wrong x0."""
    args = (SETUP.plant, SETUP.model, SETUP.gains, SETUP.bounds, SETUP.ref)
    with pytest.raises(ValueError, match="V1_0.*empties"):
        ej.simulate(*args, t_final=0.01, theta_hat0=SETUP.theta_hat0, cylinder=ej.CylinderParams(V1_0=1e-5))
    with pytest.raises(ValueError, match="cylinder must be"):
        ej.simulate(*args, t_final=0.01, theta_hat0=SETUP.theta_hat0, cylinder=SETUP.plant)
    with pytest.raises(ValueError, match=r"x0 must have shape \(4,\).*\(5,\).*two-chamber"):
        ej.simulate(*args, t_final=0.01, theta_hat0=SETUP.theta_hat0, cylinder=ej.CylinderParams(),
                    x0=jnp.zeros(6))
    cases = ej.sample_cases(jax.random.key(0), 2)
    with pytest.raises(ValueError, match="Scenario.plant must be one of"):
        ej.run_batch(cases, "arc", scenario=ej.MATCHED._replace(plant="three-chamber"), t_final=0.01)
    with pytest.raises(ValueError, match="carry no cylinder"):
        ej.run_batch(cases._replace(cylinder=None), "arc", scenario=ej.REALISTIC, t_final=0.01)


@pytest.mark.parametrize("engine", [dict(solver="tsit5"), dict(solver="rk4", dt=2e-5),
                                    dict(solver="tsit5", control_dt=5e-4)], ids=["adaptive", "rk4", "sampled"])
def test_a_chamber_driven_empty_stops_the_run_with_its_own_flag(engine):
    """A reference 0.3 m out, far beyond the 0.1 m stroke, with a 1.2e-6 m^3 dead volume at the end:
    every engine stops the run where chamber 1 is down to 1 % of its centre volume (x_L = -0.104 m),
    flagged CHAMBER_EMPTY and DIVERGED, instead of grinding into the unbounded stiffness of V1 -> 0."""
    cyl = ej.CylinderParams(V1_0=2.1e-5)
    ref = ej.point_to_point(0.0, -0.3, 0.0, 0.5)
    sol = ej.simulate(SETUP.plant, SETUP.model, SETUP.pid_gains, None, ref, t_final=0.3, theta_hat0=SETUP.theta_hat0,
                      controller="pid", cylinder=cyl, **engine)
    status = int(sol.status)
    assert status & ej.Status.CHAMBER_EMPTY and status & ej.Status.DIVERGED
    assert not status & ej.Status.MAX_STEPS
    V1 = float(ej.chamber_volumes(sol.x[-1, 0], SETUP.plant, cyl)[0])
    # continuous engines keep the step that crossed 1 %; a sampled run keeps the state of the last
    # instant before the interval that crossed it (its last advanced state)
    assert 0 < V1 <= (0.05 if "control_dt" in engine else 0.0105) * cyl.V1_0
    assert float(sol.metrics.t_end) < 0.3


def test_worst_case_search_simulates_the_two_chamber_plant():
    """The search's reported rms_e at its worst point is run_batch's on the two-chamber plant at that point
    (the nominal cylinder), not the paper plant's."""
    b = SETUP.bounds
    box = ej.SearchBox(jnp.asarray(b.theta_min), jnp.asarray(b.theta_max), 1.0)
    scenario = ej.MATCHED._replace(name="two-chamber", plant="two-chamber")
    common = dict(t_final=0.04, t_settle=0.02, solver="rk4", dt=SETUP.dt)
    wc = ej.worst_case_search(jax.random.key(2), "arc", scenario=scenario, n_starts=2, n_iters=1, box=box, **common)
    cases = ej.cases_from_unit(jnp.asarray(wc.q)[None], box, SETUP)
    two = ej.run_batch(cases, "arc", scenario=scenario, **common)
    paper = ej.run_batch(cases, "arc", **common)
    np.testing.assert_allclose(wc.rms_e, two.metrics.rms_e[0], rtol=1e-10)
    assert abs(float(paper.metrics.rms_e[0]) / wc.rms_e - 1) > 1e-4
