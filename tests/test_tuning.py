"""Gain tuning: parameterization, loss, gradients (forward = reverse = finite differences),
rejection of divergent steps, exact resume, gains JSON."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

import ehs_jax as ej
from ehs_jax import tuning
from ehs_jax.tuning import _train

# 2 cases x 0.02 s keep compile and run short; the loss is then a transient's,
# which is all a derivative check needs.
SHORT = dict(t_final=0.02, t_settle=0.01, batch_size=2)
# Smooth friction for derivative checks: with the Coulomb plant the discrete map
# jumps where an RK4 stage's velocity changes sign, and a central difference
# straddling a jump is no derivative (see test_batch's worst-case check).
SMOOTH = ej.TUNING._replace(plant_friction="tanh")
# every term switched on; one loss for all tests, so that they share one compilation
LOSS = ej.TuneLoss(effort=0.5, saturation=10.0, bound=0.1)


def test_gain_space_roundtrip_freeze_and_projection(gains):
    space = ej.gain_space("arc", freeze=("w2",))
    assert "w2" not in space.names and "gamma" in space.names and len(space.names) == 11
    p = space.encode(gains)
    # log-parameterized gains sit at 0 at their scale: the design notes' balanced gains
    np.testing.assert_allclose(p["w3"], 0.0, atol=1e-12)
    np.testing.assert_allclose(p["gamma"], np.zeros(3), atol=1e-12)
    back = space.decode(p, gains)
    for f in dataclasses.fields(gains):
        np.testing.assert_allclose(getattr(back, f.name), getattr(gains, f.name), rtol=1e-14)
    # kI (initially 0) is linear and projected onto >= 0
    projected = space.project({**p, "kI": jnp.asarray(-0.3)})
    assert float(projected["kI"]) == 0.0
    assert ej.gain_space("arc", params=("kp", "filter_pole")).names == ("kp", "filter_pole")
    assert ej.gain_space("pid").names == ("kp", "ki", "kd", "kff")


def test_bad_tuning_configuration_is_refused(gains):
    with pytest.raises(ValueError, match="not a tunable"):
        ej.gain_space("arc", params=("k5",))
    with pytest.raises(ValueError, match="every parameter is frozen"):
        ej.gain_space("pid", freeze=("kp", "ki", "kd", "kff"))
    with pytest.raises(ValueError, match="must be > 0"):
        ej.gain_space("arc", params=("kp", "k2s")).check(ej.replace(gains, k2s=0.0))
    with pytest.raises(ValueError, match="reduction"):
        ej.TuneLoss(reduction="median").validate("arc")
    with pytest.raises(ValueError, match="ARC family only"):
        ej.TuneLoss(bound=1.0).validate("pid")
    with pytest.raises(ValueError, match="n_steps"):
        ej.tune(jax.random.key(0), n_steps=0)
    with pytest.raises(ValueError, match="gradient"):
        ej.tune(jax.random.key(0), gradient="sideways")
    with pytest.raises(ValueError, match="space is for"):
        ej.tune(jax.random.key(0), "pid", space=ej.gain_space("arc"))
    with pytest.raises(ValueError, match="max_diverged"):
        ej.tune(jax.random.key(0), max_diverged=-1)
    with pytest.raises(ValueError, match="diverged_rms"):
        ej.TuneLoss(diverged_rms=0.0).validate("arc")
    with pytest.raises(ValueError, match="pressure_limit"):
        ej.TuneLoss(pressure=1.0, pressure_limit=1.2).validate("arc")
    with pytest.raises(ValueError, match="TuneLoss.pressure must"):
        ej.TuneLoss(pressure=-1.0).validate("arc")


def test_loss_reductions_and_terms(gains):
    rms = jnp.array([1.0, 5.0, 2.0, 9.0, 3.0, 4.0, 8.0, 7.0, 6.0, 10.0]) * 1e-6
    m = ej.CaseMetrics(rms_e=rms, max_e=rms, final_e=rms, max_u=rms, rms_u=jnp.full(10, 0.006),
                       sat_frac=rms, u_excess=jnp.full(10, 0.003), max_V4_ratio=rms, V4_0=jnp.zeros(10),
                       max_pressure=jnp.linspace(0.5, 0.95, 10), force_limit_frac=jnp.zeros(10), n_steps=jnp.full(10, 100, jnp.int32),
                       n_rejected=jnp.zeros(10, jnp.int32), t_end=jnp.full(10, 2.0), status=jnp.zeros(10, jnp.int32))
    assert float(ej.TuneLoss().reduce(rms)) == pytest.approx(5.5e-6)
    assert float(ej.TuneLoss(reduction="max").reduce(rms)) == pytest.approx(10e-6)
    # CVaR_0.8: the mean of the worst 20 % (2 of 10)
    assert float(ej.TuneLoss(reduction="cvar", alpha=0.8).reduce(rms)) == pytest.approx(9.5e-6)
    m = m._replace(max_u=jnp.linspace(0.01, 0.036, 10))
    terms = ej.TuneLoss(effort=2.0, saturation=10.0, bound=3.0, peak=5.0, pressure=4.0).terms(
        m, ej.replace(gains, k2=25.0), gains, 0.03)
    # only the last two cases (0.9, 0.95 of P_s) reach the 0.9 limit: excess 0 and 0.5 of the headroom
    assert terms["pressure"] == pytest.approx(4.0 * 0.5 / 10)
    assert terms["peak"] == pytest.approx(5.0 * 0.006 / 0.03)  # the worst case's peak, 6 mA over
    assert terms["error"] == pytest.approx(5.5)                    # micrometres
    assert terms["effort"] == pytest.approx(2.0 * 0.006 / 0.03)
    assert terms["saturation"] == pytest.approx(10.0 * 0.1 / 1.1)   # x = 0.003 / 0.03 counts as x / (1 + x)
    # halving min(k) doubles eps_V / lambda_V: +log 2 per unit weight
    assert terms["bound"] == pytest.approx(3.0 * np.log(2.0))
    assert terms["total"] == pytest.approx(sum(v for k, v in terms.items() if k != "total"))


# the tuning machinery (steps, rejection, resume, back-off) on the fixed-step engine, whose compiles are
# ~3x shorter; the adaptive engine's loss and gradients are test_gradients'
TUNE = dict(scenario=SMOOTH, loss=LOSS, progress=False, solver="rk4", dt=2e-5, **SHORT)
TUNE_PID = dict(TUNE, loss=LOSS._replace(bound=0.0))  # PID has no Theorem 1 bound


def test_auto_gradient_takes_reverse_mode_from_its_batch_size_on():
    n = ej.REVERSE_FROM_CASES
    assert [tuning.resolve_gradient("auto", k) for k in (1, n - 1, n, 4 * n)] == ["forward"] * 2 + ["reverse"] * 2
    assert tuning.resolve_gradient("forward", 4 * n) == "forward" and tuning.resolve_gradient("reverse", 1) == "reverse"


def test_tune_reduces_the_loss_and_never_returns_nan_gains():
    fixed = ej.tuning_cases(jax.random.key(5), 2)
    res = ej.tune(jax.random.key(7), "arc", n_steps=4, learning_rate=0.05, sampler=lambda key, n: fixed, **TUNE)
    assert res.loss.shape == (4,) and res.accepted.all() and res.n_rejected == 0
    assert np.all(np.diff(res.loss) < 0)  # on one fixed batch, each step lowers the loss
    assert res.gradient == "forward" and np.all(np.isfinite(res.grad_norm))  # "auto" at 2 cases
    flat = ravel_pytree(ej.gains_to_dict(res.gains))[0]
    assert np.all(np.isfinite(flat))
    # monotone: the same descent on the fixed batch, each step checked against the point before it there
    careful = ej.tune(jax.random.key(7), "arc", n_steps=4, learning_rate=0.05, monotone=True,
                      sampler=lambda key, n: fixed, **TUNE)
    np.testing.assert_allclose(careful.loss, res.loss, rtol=1e-12)
    np.testing.assert_allclose(careful.terms["incumbent"][1:], res.loss[:-1], rtol=1e-9)
    # a huge step walks into the stiff region: rejected, backtracked, and the gains stay finite
    wild = ej.tune(jax.random.key(7), "arc", n_steps=4, learning_rate=4.0, **TUNE)
    assert wild.n_rejected >= 1 and wild.n_rejected == int(np.sum(np.isnan(wild.loss)))
    assert np.all(wild.step_scale[1:][~wild.accepted[:-1]] < 1.0)  # each rejection halved the next trial step
    assert np.all(np.isfinite(ravel_pytree(ej.gains_to_dict(wild.gains))[0]))
    # a cosine-decayed learning rate: the same first step, smaller later ones
    decayed = ej.tune(jax.random.key(7), "arc", n_steps=3, learning_rate=0.05, lr_decay=0.1,
                      sampler=lambda key, n: fixed, **TUNE)
    assert decayed.loss[1] == pytest.approx(res.loss[1], rel=1e-12) and decayed.loss[2] != res.loss[2]
    with pytest.raises(ValueError, match="lr_decay"):
        ej.tune(jax.random.key(7), lr_decay=0.0)
    # a rate <= 0 ascends the loss (or stands still): refused before anything compiles
    for bad in (-1.0, 0.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="learning_rate must be a finite number > 0"):
            ej.tune(jax.random.key(7), learning_rate=bad)
    with pytest.raises(ValueError, match="clip_norm must be a finite number > 0"):
        ej.tune(jax.random.key(7), clip_norm=-1.0)


def test_resume_continues_an_interrupted_run_exactly(tmp_path):
    path = tmp_path / "ckpt.npz"
    straight = ej.tune(jax.random.key(11), "pid", n_steps=4, **TUNE_PID)
    ej.tune(jax.random.key(11), "pid", n_steps=2, checkpoint_path=path, checkpoint_every=1, **TUNE_PID)
    resumed = ej.tune(jax.random.key(11), "pid", n_steps=4, checkpoint_path=path, resume=True, **TUNE_PID)
    np.testing.assert_array_equal(resumed.loss, straight.loss)
    assert ej.gains_to_dict(resumed.gains) == ej.gains_to_dict(straight.gains)
    # the checkpoint records the mode "auto" resolved to (forward at 2 cases): an explicit "forward" resumes it
    explicit = ej.tune(jax.random.key(11), "pid", n_steps=4, checkpoint_path=path, resume=True, gradient="forward",
                       **TUNE_PID)
    np.testing.assert_array_equal(explicit.loss, straight.loss)
    with pytest.raises(ValueError, match="different tuning configuration"):
        ej.tune(jax.random.key(11), "pid", n_steps=4, checkpoint_path=path, resume=True, gradient="reverse",
                **TUNE_PID)
    with pytest.raises(ValueError, match="different tuning configuration"):
        ej.tune(jax.random.key(12), "pid", n_steps=5, checkpoint_path=path, resume=True, **TUNE_PID)


def test_gains_json_roundtrip(tmp_path, gains):
    tuned = ej.replace(gains, kp=31.5, gamma=np.array([2e-4, 50.0, 3e21]))
    ej.save_gains(tmp_path / "g.json", tuned)
    back = ej.load_gains(tmp_path / "g.json")
    assert isinstance(back, ej.ARCGains) and ej.gains_to_dict(back) == ej.gains_to_dict(tuned)
    # the tune.json mapping (field -> number, gamma a list of 3) loads straight into ARCGains
    mapping = json.loads(json.dumps(ej.gains_to_dict(tuned)))
    assert isinstance(mapping["gamma"], list) and len(mapping["gamma"]) == 3
    assert ej.gains_to_dict(ej.ARCGains(**mapping)) == mapping
    pid = ej.gains_from_dict(ej.gains_to_dict(ej.PIDGains(kp=0.3)))
    assert isinstance(pid, ej.PIDGains) and float(pid.kp) == 0.3
    with pytest.raises(ValueError, match="not a mapping"):
        ej.gains_from_dict({"kp": 1.0, "nonsense": 2.0})
    # a corrupt or foreign file: a ValueError that names the file
    for name, text in (("cut.json", '{"type": "ARCGains", "gains": {"k'), ("list.json", "[1, 2]"),
                       ("other.json", '{"kp": "fast"}'), ("bytes.json", None)):
        path = tmp_path / name
        path.write_bytes(b"\xff\xfe\x00" if text is None else text.encode())
        with pytest.raises(ValueError, match=f"{name}: not a gains file"):
            ej.load_gains(path)


def test_heldout_summary_counts_diverged_cases():
    m = ej.CaseMetrics(*(jnp.array([1e-6, 3e-6, 5.0]) for _ in range(len(ej.CaseMetrics._fields) - 1)),
                       status=jnp.array([0, 0, int(ej.Status.DIVERGED)], jnp.int32))
    s = ej.heldout_summary(m)
    assert s["n_diverged"] == 1 and s["n"] == 3
    # the diverged case's current (5 A) is no maximum of the stable ones
    assert s["mean_rms_e"] == pytest.approx(2e-6) and s["max_u"] == pytest.approx(3e-6)


def test_a_diverged_case_counts_as_diverged_rms_without_gradient(gains):
    loss = ej.TuneLoss(saturation=0.0, diverged_rms=1e-3)
    status = jnp.array([0, int(ej.Status.DIVERGED)], jnp.int32)

    def error(rms):
        n = status.shape[0]
        m = ej.CaseMetrics(*(jnp.zeros(n) for _ in range(len(ej.CaseMetrics._fields) - 1)), status=status)._replace(rms_e=rms)
        return loss.terms(m, gains, gains, 0.03)["error"]

    rms = jnp.array([2e-6, 5.0])
    assert float(error(rms)) == pytest.approx((2e-6 + 1e-3) / 2 / 1e-6)
    np.testing.assert_array_equal(jax.grad(error)(rms), [0.5 / 1e-6, 0.0])
    # a force-limited case keeps its value and loses its gradient (a diverged one that is also limited: diverged)
    status = jnp.array([0, int(ej.Status.FORCE_LIMITED), int(ej.Status.FORCE_LIMITED | ej.Status.DIVERGED)], jnp.int32)
    rms = jnp.array([2e-6, 4e-5, 5.0])
    assert float(error(rms)) == pytest.approx((2e-6 + 4e-5 + 1e-3) / 3 / 1e-6)
    np.testing.assert_array_equal(jax.grad(error)(rms), [1 / 3 / 1e-6, 0.0, 0.0])


def test_the_saturation_term_leaves_out_failed_and_force_limited_cases_and_is_bounded_per_case(gains):
    # near the stall pressure the law's demand grows as 1 / g3 (1e4 A here): counted as is, it would be the loss
    loss = ej.TuneLoss(saturation=10.0)
    status = jnp.array([0, 0, 0, int(ej.Status.FORCE_LIMITED), int(ej.Status.DIVERGED)], jnp.int32)

    def saturation(excess):
        m = ej.CaseMetrics(*(jnp.zeros(5) for _ in range(len(ej.CaseMetrics._fields) - 1)), status=status)
        return loss.terms(m._replace(u_excess=excess), gains, gains, 0.03)["saturation"]

    excess = jnp.array([0.003, 0.0, 1e4, 1e4, 1e4])
    x = np.array([0.1, 0.0, 1e4 / 0.03])
    assert float(saturation(excess)) == pytest.approx(10.0 * np.sum(x / (1 + x)) / 5)
    assert float(saturation(excess)) < 10.0 * 2 / 5     # each case counts at most 1
    slope = 10.0 / 5 / 0.03 / (1 + x) ** 2               # d/du_excess of x / (1 + x)
    np.testing.assert_allclose(jax.grad(saturation)(excess), [*slope, 0.0, 0.0], rtol=1e-9)  # the two forms round apart at x = 3e5


def test_steps_with_more_diverged_cases_or_railing_than_tolerated_are_rejected(gains):
    # the evaluation's tolerances and _tune_step's decision alone, on a stub gradient that reports one
    # diverged case and a case at the counted current for 40 % of its run
    space = ej.gain_space("arc", params=("kp", "k2"))
    flat, unravel = ravel_pytree(space.encode(gains))
    opt = optax.sgd(0.1)
    stub = lambda trial, cases, key: (2.0, 2.0 * jnp.ones(2), ({"error": 2.0, "total": 2.0}, 1, 0.4))  # noqa: E731
    state = _train._State(0, flat, opt.init(flat), jnp.zeros(2), 1.0, 0,
                          {"loss": [], "accepted": [], "grad_norm": [], "step_scale": [], "terms": {}})

    def step(max_diverged, max_saturation=1.0):
        evaluate = _train._evaluator(stub, None, lambda key, n: jnp.zeros(n), jax.random.key(0), 2, max_diverged,
                                     flat, 0.03, max_saturation)
        return _train._tune_step(state, evaluate, opt, space, unravel, 6)

    strict, tolerant, railing, rail_ok = step(0), step(1), step(1, 0.3), step(1, 0.4)
    assert strict.log["accepted"] == [False] and strict.scale == 0.5 and strict.log["loss"] == [None]
    assert tolerant.log["accepted"] == [True] and tolerant.log["loss"] == [pytest.approx(2.0)]
    assert railing.log["accepted"] == [False] and railing.scale == 0.5 and rail_ok.log["accepted"] == [True]
    with pytest.raises(ValueError, match="max_saturation"):
        ej.tune(jax.random.key(0), "arc", max_saturation=-0.1, **TUNE)
    # Adam/SGD see the gradient of log(loss): 2 / 2
    np.testing.assert_allclose(tolerant.update, -0.1 * np.ones(2))


def test_a_monotone_step_must_not_raise_the_loss_on_its_own_batch(gains):
    # _tune_step with monotone evaluation on stubs: the loss is 1 + sum(point) on every batch, and the
    # incumbent's primal pass (counted) reports n_failed diverged cases
    space = ej.gain_space("arc", params=("kp", "k2"))
    flat, unravel = ravel_pytree(space.encode(gains))
    opt = optax.sgd(0.1)
    calls = []

    def program(n_failed):
        def run(point, cases, key):
            value = 1.0 + jnp.sum(point)
            if n_failed is not None:
                calls.append(np.asarray(point))
            return value, (None if n_failed is not None else jnp.ones(2)), ({"total": value}, n_failed or 0, 0.0)
        return run

    def step(direction, incumbent_failed=0):
        evaluate = _train._evaluator(program(None), None, lambda key, n: jnp.zeros(n), jax.random.key(0), 2, 0,
                                     flat, 0.03, 1.0, (program(incumbent_failed), None))
        state = _train._State(0, flat, opt.init(flat), direction * jnp.ones(2), 1.0, 0,
                              {"loss": [], "accepted": [], "grad_norm": [], "step_scale": [], "terms": {}})
        return _train._tune_step(state, evaluate, opt, space, unravel, 6)

    downhill, uphill, unmoved = step(-0.01), step(0.01), step(0.0)
    incumbent = 1.0 + float(np.sum(flat))
    assert downhill.log["accepted"] == [True] and downhill.log["terms"]["incumbent"] == [pytest.approx(incumbent)]
    assert uphill.log["accepted"] == [False] and uphill.scale == 0.5 and np.array_equal(uphill.p, flat)
    assert unmoved.log["accepted"] == [True]
    assert len(calls) == 2 and all(np.array_equal(c, flat) for c in calls)  # the incumbent, only for a move
    # an incumbent that breaks the batch's tolerance on the same batch loses to a trial that holds it
    assert step(0.01, incumbent_failed=1).log["accepted"] == [True]
    with pytest.raises(ValueError, match="monotone"):
        ej.tune(jax.random.key(0), "arc", monotone="yes", **TUNE)


def test_peak_screen_term_and_options(gains):
    status = jnp.array([0, 0, int(ej.Status.DIVERGED)], jnp.int32)
    m = ej.CaseMetrics(*(jnp.zeros(3) for _ in range(len(ej.CaseMetrics._fields) - 1)), status=status)._replace(max_u=jnp.array([0.036, 0.02, 9.0]))
    terms = ej.PeakScreen(top_k=3, weight=10.0).terms(m, gains, gains, 0.03)
    # mean excess over the top_k, a diverged run's current excluded
    assert terms["screen_peak"] == pytest.approx(10.0 * (0.006 / 3) / 0.03) and terms["total"] == terms["screen_peak"]
    # the pressure headroom: 0.95 P_s is half-way from the 0.9 limit to P_s; a diverged run's pressure excluded
    pressed = m._replace(max_pressure=jnp.array([0.5, 0.95, 1.0]))
    terms = ej.PeakScreen(top_k=3, weight=10.0).terms(pressed, gains, gains, 0.03)
    assert terms["screen_peak"] == pytest.approx(10.0 * (0.006 / 0.03 + 0.5) / 3)
    assert ej.PeakScreen(top_k=3, weight=10.0, pressure_limit=None).terms(pressed, gains, gains, 0.03)[
        "screen_peak"] == pytest.approx(10.0 * (0.006 / 3) / 0.03)
    np.testing.assert_allclose(ej.PeakScreen().score(pressed, 0.03), [1.2, 0.02 / 0.03 + 0.5, -np.inf])
    for bad, match in ((dict(cases=0), "cases"), (dict(top_k=5, cases=4), "exceeds"), (dict(t_final=0.0), "t_final"),
                       (dict(weight=-1.0), "weight"), (dict(pressure_limit=1.0), "pressure_limit"),
                       (dict(pressure_limit=0.0), "pressure_limit")):
        with pytest.raises(ValueError, match=match):
            ej.PeakScreen(**bad).validate()
    with pytest.raises(ValueError, match="PeakScreen"):
        ej.tune(jax.random.key(0), screen=dict(cases=4))


def test_peak_screen_picks_the_worst_stable_peaks_and_tolerates_the_starts_divergence():
    # _evaluator's logic on stubs: the pool is arange(4) (so a sub-batch names its cases), the start
    # diverges on case 3, a trial on the cases given; the screen's gradient stub returns the sum of its cases
    start, trial = jnp.zeros(2), jnp.ones(2)
    max_u = jnp.array([0.01, 0.05, 0.02, 0.04])

    def evaluate(trial_diverges):
        def screen_run(flat, pool):
            diverged = np.isin(np.arange(4), [3] if float(flat[0]) == 0.0 else trial_diverges)
            status = jnp.where(jnp.asarray(diverged), int(ej.Status.DIVERGED), 0).astype(jnp.int32)
            return ej.CaseMetrics(*(jnp.zeros(4) for _ in range(len(ej.CaseMetrics._fields) - 1)), status=status)._replace(max_u=max_u)

        screen_grad = lambda flat, top, key: (jnp.sum(top), jnp.full(2, 0.5), None)  # noqa: E731
        main = lambda flat, cases, key: (2.0, jnp.ones(2), ({"error": 2.0, "total": 2.0}, 0, 0.0))  # noqa: E731
        parts = (ej.PeakScreen(cases=4, top_k=2), screen_run, screen_grad)
        sampler = lambda key, n: jnp.arange(n, dtype=float)  # noqa: E731
        return _train._evaluator(main, parts, sampler, jax.random.key(0), 2, 0, start, 0.03)(trial, 0)

    value, grad, terms, ok = evaluate([0])
    # the two largest peaks among the stable cases 1-3 are cases 1 and 3
    assert ok and value == pytest.approx(2.0 + 4.0) and terms["screen_peak"] == pytest.approx(4.0)
    np.testing.assert_allclose(grad, 1.5)
    assert evaluate([3])[3] and not evaluate([0, 3])[3]  # as many diverged as the start: tolerated; more: not


def test_peak_screen_adds_the_worst_screened_peaks_of_a_fresh_pool():
    # 4 screened cases over 0.01 s, the 2 worst enter the loss; checked against run_batch on the same pool
    screen = ej.PeakScreen(cases=4, t_final=0.01, top_k=2, weight=3.0)
    u_limit = 0.002
    key = jax.random.key(21)
    # fixed steps, so that the screen's run and run_batch are the same arithmetic (adaptive runs compiled
    # into different programs agree to the solver's tolerance only: see test_batch's sharding test)
    res = ej.tune(key, "arc", n_steps=1, screen=screen, **dict(TUNE, u_limit=u_limit))
    pool = ej.tuning_cases(jax.random.fold_in(jax.random.fold_in(key, 0), 1), 4)
    direct = ej.run_batch(pool, "arc", gains=res.initial_gains, scenario=SMOOTH, t_final=0.01, t_settle=0.005,
                          solver="rk4", dt=2e-5)
    m = direct.metrics
    score = np.asarray(m.max_u) / u_limit + np.maximum(np.asarray(m.max_pressure) - 0.9, 0.0) / 0.1
    worst = np.argsort(score)[::-1][:2]
    assert np.all(np.asarray(m.max_u)[worst] > u_limit)
    expected = 3.0 * np.mean(score[worst] - 1.0)
    assert res.terms["screen_peak"][0] == pytest.approx(expected, rel=1e-9)
    assert res.loss[0] == pytest.approx(sum(res.terms[k][0] for k in res.terms), rel=1e-12)


def test_back_off_steps_toward_the_start_until_the_validation_batch_holds():
    res = ej.tune(jax.random.key(7), "arc", n_steps=2, learning_rate=0.05, **TUNE)
    val = ej.tuning_cases(jax.random.key(8), 2)
    kw = dict(scenario=SMOOTH, t_final=SHORT["t_final"], t_settle=SHORT["t_settle"], solver="rk4", dt=2e-5)
    # nothing binds: the tuned point itself is kept
    keep = ej.back_off(res, val, fractions=(1.0, 0.5), u_limit=1.0, **kw)
    assert keep.fraction == 1.0 and len(keep.tried) == 1
    np.testing.assert_allclose(ravel_pytree(ej.gains_to_dict(keep.gains))[0],
                               ravel_pytree(ej.gains_to_dict(res.gains))[0], rtol=1e-13)
    # the fraction interpolates in the tuning space: 0.5 is the geometric mean of log gains
    half = ej.back_off(res, val, fractions=(0.5,), u_limit=1.0, **kw)
    np.testing.assert_allclose(half.gains.kp, np.sqrt(float(res.gains.kp) * float(res.initial_gains.kp)), rtol=1e-12)
    # an unreachable current limit: every fraction is tried and refused, the start is returned
    none = ej.back_off(res, val, fractions=(1.0, 0.5), u_limit=1e-9, **kw)
    assert none.fraction is None and [t["fraction"] for t in none.tried] == [1.0, 0.5]
    assert all(t["max_u"] > 1e-9 for t in none.tried)
    assert ej.gains_to_dict(none.gains) == ej.gains_to_dict(res.initial_gains)
    # a baseline's own failures: the start is evaluated first and sets the tolerance
    start = ej.back_off(res, val, fractions=(1.0,), u_limit=1.0, allow_diverged="start", **kw)
    assert [t["fraction"] for t in start.tried] == [0.0, 1.0] and start.fraction == 1.0
    with pytest.raises(ValueError, match="diverged"):
        ej.back_off(res, val, allow_diverged="some", **kw)
    # every trial point is recorded; the first is the start
    assert res.trials.shape == (2, len(ravel_pytree(res.params)[0]))
    np.testing.assert_allclose(ravel_pytree(ej.gains_to_dict(res.gains_at(0)))[0],
                               ravel_pytree(ej.gains_to_dict(res.initial_gains))[0], rtol=1e-12)
    picked = ej.select_validated(res, val, n_best=2, u_limit=1.0, **kw)
    by_step = {t["step"]: t["mean_rms_e"] for t in picked.tried}
    assert set(by_step) == {0, 1} and picked.step == min(by_step, key=by_step.get)
    assert ej.gains_to_dict(picked.gains) == ej.gains_to_dict(res.gains_at(picked.step))
    assert ej.select_validated(res, val, n_best=1, u_limit=1e-9, **kw).gains is None
    # the start is always a candidate, though neither the best training loss nor the last point
    moved = res.trials.copy()
    moved[1, sorted(res.params).index("kp")] -= 3.0  # kp / e^3 (the flat order is the sorted names)
    ranked = res._replace(trials=moved, loss=np.array([9.0, 1.0]), accepted=np.array([True, True]))
    kept = ej.select_validated(ranked, val, n_best=1, u_limit=1.0, **kw)
    rms = {t["step"]: t["mean_rms_e"] for t in kept.tried}
    assert set(rms) == {0, 1} and rms[0] != rms[1] and kept.step == min(rms, key=rms.get)
    chosen = res.initial_gains if kept.step == 0 else ranked.gains_at(1)
    assert ej.gains_to_dict(kept.gains) == ej.gains_to_dict(chosen)
    # a start that holds is kept where the other candidate does not: u_limit between their peaks
    peaks = {t["step"]: t["max_u"] for t in kept.tried}
    assert peaks[0] != peaks[1]
    between = ej.select_validated(ranked, val, n_best=1, u_limit=0.5 * (peaks[0] + peaks[1]), **kw)
    assert between.step == min(peaks, key=peaks.get)


def test_under_a_clip_the_validation_counts_the_time_at_the_rail():
    # clipped at the counted current, max |u| = u_limit exactly and "max |u| <= u_limit" cannot fail:
    # the time at the rail is what refuses a railing loop
    res = ej.tune(jax.random.key(7), "arc", n_steps=1, **TUNE)
    val = ej.tuning_cases(jax.random.key(8), 2)
    clipped = SMOOTH._replace(u_max=1e-3)
    kw = dict(scenario=clipped, t_final=SHORT["t_final"], t_settle=SHORT["t_settle"], solver="rk4", dt=2e-5)
    railing = ej.back_off(res, val, fractions=(1.0,), **kw)
    (trial,) = railing.tried
    assert trial["max_u"] == pytest.approx(1e-3, rel=1e-12) and 0 < trial["max_sat_frac"] < 1
    assert railing.fraction is None
    tolerant = ej.back_off(res, val, fractions=(1.0,), max_saturation=1.0, **kw)
    assert tolerant.fraction == 1.0
    assert ej.select_validated(res, val, n_best=1, **kw).gains is None
    with pytest.raises(ValueError, match="max_saturation"):
        ej.back_off(res, val, max_saturation=1.5, **kw)


@jax.jit
def _law_at_a_generic_state(gains, variant):
    model = ej.PlantParams()
    th = ej.theta_from_plant(ej.replace(model, m=55.0), 1.0)
    return ej.arc_control(jnp.array([0.01, 0.05, 2e6, 1e-5]), 1e-4, th, jnp.array([0.02, 0.1, -0.3, 2.0, -5.0]),
                          model, gains, ej.Bounds(), variant)[:2]


@pytest.mark.parametrize("controller", ["arc", "drc", "ac", "nominal", "arc-practical"])
def test_the_default_space_holds_exactly_the_gains_the_variant_reads(controller, gains):
    # independent of the rule: a gain is read iff perturbing it moves u or theta_hat_dot at a generic state
    _, variant = ej.resolve_controller(controller)
    variant = jax.tree_util.tree_map(jnp.asarray, variant)
    base = jax.tree_util.tree_map(jnp.asarray, gains)  # one leaf type for every call: one compilation
    u0, thd0 = _law_at_a_generic_state(base, variant)

    def reads(name):
        value = getattr(base, name)
        moved = jnp.where(value == 0, jnp.asarray(ej.ARC_TUNABLE[name][0]), 1.5 * value)  # kI starts at 0
        u, thd = _law_at_a_generic_state(ej.replace(base, **{name: moved}), variant)
        return bool(u != u0) or bool(jnp.any(thd != thd0))

    candidates = ("kp", "kI", "k2", "k3", "k4", "w2", "w3", "w4", "eps2", "eps3", "eps4", "gamma", "k2s", "k3s",
                  "k4s")
    assert set(ej.gain_space(controller).names) == {n for n in candidates if reads(n)}


def test_the_smoothed_gradient_is_the_antithetic_mean_of_its_directions():
    # on a smooth loss (PID, fixed steps) with a small sigma, each antithetic difference is the directional
    # derivative u . g to O(sigma^2): the estimate must be mean_i u_i (u_i . g), g the forward-mode gradient,
    # with the directions smoothing_directions draws from the key it is given
    cases = ej.tuning_cases(jax.random.key(3), 2)
    kw = dict(scenario=SMOOTH, loss=LOSS._replace(bound=0.0), t_final=0.01, t_settle=0.005, solver="rk4", dt=2e-5)
    forward = ej.loss_program(cases, "pid", "forward", **kw)
    estimator = ej.SmoothedGradient(sigma=1e-4, directions=3)
    smoothed = ej.loss_program(cases, "pid", estimator, **kw)
    key = jax.random.key(11)
    value, grad, _ = forward(forward.flat0, cases)
    s_value, s_grad, (terms, n_diverged, _) = smoothed(smoothed.flat0, cases, key=key)
    u = np.asarray(ej.smoothing_directions(key, 3, forward.flat0.shape[0]))
    expected = np.mean(u * (u @ np.asarray(grad))[:, None], axis=0)
    assert float(s_value) == pytest.approx(float(value), rel=1e-12) and int(n_diverged) == 0
    np.testing.assert_allclose(np.asarray(s_grad), expected, rtol=1e-5, atol=1e-8 * np.max(np.abs(expected)))
    # fresh directions from another key: another estimate of the same gradient
    other = np.asarray(smoothed(smoothed.flat0, cases, key=jax.random.key(12))[1])
    assert not np.allclose(other, s_grad)
    # tune takes it as its gradient and records it; bad input is refused
    fixed = lambda k, n: cases  # noqa: E731
    res = ej.tune(jax.random.key(7), "pid", n_steps=2, batch_size=2, sampler=fixed, gradient=estimator,
                  learning_rate=0.05, progress=False, **kw)
    assert res.gradient == "smoothed(sigma=0.0001, directions=3)" and res.accepted.all()
    assert ej.gains_to_dict(res.gains) != ej.gains_to_dict(res.initial_gains)  # the steps moved the gains
    for bad in (ej.SmoothedGradient(sigma=0.0), ej.SmoothedGradient(directions=0)):
        with pytest.raises(ValueError, match="SmoothedGradient"):
            ej.tune(jax.random.key(7), "pid", gradient=bad, **kw)
    with pytest.raises(ValueError, match="needs a key"):
        smoothed(smoothed.flat0, cases)
