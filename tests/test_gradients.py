"""Gradients of the tuning loss through whole simulations: forward = reverse mode, the adaptive
engine's derivative against the fixed-step one, and that against finite differences."""

import jax
import numpy as np
import pytest

import ehs_jax as ej

# 2 cases x 0.02 s keep compile and run short; the loss is then a transient's,
# which is all a derivative check needs.  Smooth friction: with the Coulomb
# plant the discrete map jumps where an RK4 stage's velocity changes sign.
T_FINAL, T_SETTLE = 0.02, 0.01
SMOOTH = ej.TUNING._replace(plant_friction="tanh")
LOSS = ej.TuneLoss(effort=0.5, saturation=10.0, bound=0.1)
# A tight tolerance.  AD differentiates the discrete solution along its own
# step sequence; the sequence itself depends on the gains, so the adaptive
# loss is smooth only to its tolerance, and finite differences of it are noise
# below ~tolerance / h.  Its derivative is checked against the fixed-step
# engine's instead, whose map is smooth and is checked against finite differences.
TIGHT = dict(rtol=1e-10, atol=1e-10)
FIXED = dict(solver="rk4", dt=2e-6)


@pytest.fixture(scope="module")
def objective():
    """Compiled tuning-loss programs on 2 cases: adaptive (tight) primal/forward/reverse, fixed-step primal/forward."""
    cases = ej.tuning_cases(jax.random.key(3), 2)
    # distinct k2, k3, k4: lambda_V = 2 min(k) has a kink where they tie (the defaults), and a
    # central difference across a kink is no derivative
    base = ej.replace(ej.default_setup().gains, k3=60.0, k4=70.0)
    kw = dict(gains=base, scenario=SMOOTH, loss=LOSS, u_limit=0.01, t_final=T_FINAL, t_settle=T_SETTLE)
    programs = {mode: ej.loss_program(cases, "arc", mode, **kw, **TIGHT) for mode in ej.GRADIENT_MODES}
    fixed = {mode: ej.loss_program(cases, "arc", mode, **kw, **FIXED) for mode in ("primal", "forward")}
    return dict(cases=cases, programs=programs, fixed=fixed, flat=programs["primal"].flat0)


def _max_rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


def test_forward_and_reverse_mode_through_the_adaptive_solve_agree(objective):
    o = objective
    out = {}
    for mode in ("forward", "reverse"):
        value, grad, (terms, n_diverged, _) = o["programs"][mode](o["flat"], o["cases"])
        assert int(n_diverged) == 0 and np.all(np.isfinite(grad))
        out[mode] = (float(value), np.asarray(grad))
    primal, no_grad, _ = o["programs"]["primal"](o["flat"], o["cases"])
    # three programs: each rounds differently, and a round-off change can flip the acceptance of a
    # step whose error sits at the tolerance, so the values agree to ~tolerance, not to round-off
    assert no_grad is None and float(primal) == pytest.approx(out["forward"][0], rel=1e-8)
    assert out["forward"][0] == pytest.approx(out["reverse"][0], rel=1e-8)
    # one derivative (measured: 1.2e-6 largest relative difference of a component)
    assert _max_rel(out["forward"][1], out["reverse"][1]) < 1e-5


def test_adaptive_derivative_equals_the_fixed_step_engines(objective):
    o = objective
    adaptive = o["programs"]["reverse"](o["flat"], o["cases"])[1]
    fixed = o["fixed"]["forward"](o["flat"], o["cases"])[1]
    # the fixed-step metrics are Riemann sums over the steps (O(dt) = ~5e-6 relative at 2e-6 s),
    # the adaptive ones exact quadratures (measured difference: 6e-6)
    assert _max_rel(adaptive, fixed) < 3e-5


def test_fixed_step_derivative_equals_finite_differences(objective):
    o = objective
    grad = np.asarray(o["fixed"]["forward"](o["flat"], o["cases"])[1])
    f = lambda x: float(o["fixed"]["primal"](x, o["cases"])[0])  # noqa: E731
    rng = np.random.default_rng(0)
    for _ in range(3):
        v = rng.standard_normal(o["flat"].shape[0])
        v /= np.linalg.norm(v)
        h = 1e-5
        fd = (f(o["flat"] + h * v) - f(o["flat"] - h * v)) / (2 * h)
        assert grad @ v == pytest.approx(fd, rel=1e-6, abs=1e-9)


def test_loss_program_metrics_are_the_batch_runs_and_bad_modes_raise(objective):
    o = objective
    program = o["programs"]["primal"]
    m = program.metrics(o["flat"], o["cases"])
    value, _, (terms, n_diverged, max_sat) = program(o["flat"], o["cases"])
    # the per-case metrics the loss is made of: its terms recomputed from them (two programs:
    # equal to the tolerance, as above)
    again = LOSS.terms(m, program.base, program.base, 0.01)
    assert float(again["total"]) == pytest.approx(float(value), rel=1e-8)
    assert int(n_diverged) == int(np.sum(np.asarray(m.diverged)))
    assert float(max_sat) == pytest.approx(float(np.max(np.where(np.asarray(m.failed), 0.0, np.asarray(m.sat_frac)))),
                                           rel=1e-8, abs=1e-12)
    assert np.all(np.asarray(m.n_steps) > 0) and np.all(np.asarray(m.t_end) == pytest.approx(T_FINAL))
    with pytest.raises(ValueError, match="mode must be one of"):
        ej.loss_program(o["cases"], "arc", "backward")
    with pytest.raises(ValueError, match="space is for"):
        ej.loss_program(o["cases"], "pid", "primal", space=ej.gain_space("arc"))
