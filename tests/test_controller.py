"""The controller protocol: a third law, written only against ``ej.Controller``, runs through
simulation, batches, gradients, tuning and the worst-case search; the built-in laws' attributes."""

import dataclasses
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej

T_FINAL = 0.05


class SlidingGains(NamedTuple):
    """Boundary-layer sliding-mode gains: u = kff x_d' - k tanh((e' + lam e) / phi)."""

    k: Any = 1e-3        # switching gain [A]
    lam: Any = 100.0     # surface slope [1/s]
    phi: Any = 0.05      # boundary layer [m/s]
    kff: Any = ej.PIDGains().kff  # velocity feedforward [A s/m]


@dataclasses.dataclass(frozen=True)
class SlidingMode(ej.Controller):
    """A sliding-mode position law on the raw reference; no adaptation, no Lyapunov function of (47)."""

    name: ClassVar[str] = "smc"
    gains_type: ClassVar[type] = SlidingGains
    tunable: ClassVar[dict] = {"k": (1e-3, True), "lam": (100.0, True)}
    default_tuned: ClassVar[tuple] = ("k", "lam")

    def control(self, x, xi, theta_hat, r, *, model, gains, bounds, variant, partials):
        s = (x[1] - r[1]) + gains.lam * (x[0] - r[0])
        u = gains.kff * r[1] - gains.k * jnp.tanh(s / gains.phi)
        nan = jnp.full_like(u, jnp.nan)
        return ej.LawOutput(u, jnp.zeros_like(theta_hat), nan, jnp.stack([nan, nan, nan]), nan, nan)

    def default_gains(self, setup):
        return SlidingGains()


LAW = SlidingMode()
SETUP = ej.default_setup()


def _law_numpy(x, t, g):
    """The same law in NumPy, on the sinusoid 0.05 sin(2 pi t) and its derivative."""
    w = 2 * np.pi
    xd, vd = 0.05 * np.sin(w * t), 0.05 * w * np.cos(w * t)
    s = (x[:, 1] - vd) + g.lam * (x[:, 0] - xd)
    return g.kff * vd - g.k * np.tanh(s / g.phi)


def _simulate(g=SlidingGains(), **kw):
    return ej.simulate(SETUP.plant, SETUP.model, g, None, SETUP.ref, t_final=T_FINAL, theta_hat0=SETUP.theta_hat0,
                       disturbance=SETUP.disturbance, controller=LAW, **kw)


def test_the_loop_applies_the_law_on_the_raw_reference_and_reports_no_lyapunov_terms():
    sol = _simulate(save_dt=1e-3)
    assert int(sol.status) == 0
    t, x = np.asarray(sol.t), np.asarray(sol.x)
    # the loop calls the protocol at the measured state and the unfiltered reference
    np.testing.assert_allclose(np.asarray(sol.u), _law_numpy(x, t, SlidingGains()), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(sol.e), x[:, 0] - 0.05 * np.sin(2 * np.pi * t), atol=1e-15)
    np.testing.assert_array_equal(np.asarray(sol.e1), np.asarray(sol.e))  # no trajectory filter: x1d = x_Ld
    assert np.all(np.isnan(np.asarray(sol.V4))) and np.all(np.isnan(np.asarray(sol.V4_bound)))
    assert np.isnan(float(sol.metrics.max_V4_ratio))
    np.testing.assert_array_equal(np.asarray(sol.theta_hat), np.broadcast_to(np.asarray(SETUP.theta_hat0),
                                                                              sol.theta_hat.shape))



def test_the_laws_feedback_closes_the_loop():
    # over 0.3 s (metrics after 0.15 s) the sliding-mode feedback must cut the error of
    # feedforward alone (k = 0), which drifts under the nominal disturbance d_n
    def rms(k):
        return float(ej.simulate(SETUP.plant, SETUP.model, SlidingGains(k=k), None, SETUP.ref, t_final=0.3,
                                 theta_hat0=SETUP.theta_hat0, disturbance=SETUP.disturbance,
                                 controller=LAW).metrics.rms_e)

    assert rms(1e-3) < 0.5 * rms(0.0)


def test_run_batch_runs_the_law_case_by_case():
    cases = ej.sample_cases(jax.random.key(3), 4)
    res = ej.run_batch(cases, LAW, t_final=T_FINAL)
    assert res.metrics.rms_e.shape == (4,)
    for i in (0, 3):
        c = cases.case(i)
        one = ej.simulate(c.plant, SETUP.model, SlidingGains(), None, SETUP.ref, t_final=T_FINAL,
                          theta_hat0=c.theta_hat0, disturbance=c.disturbance, x0=c.x0, controller=LAW)
        assert float(res.metrics.rms_e[i]) == pytest.approx(float(one.metrics.rms_e), rel=1e-9)
        assert int(res.metrics.status[i]) == int(one.metrics.status)


def test_the_gradient_through_the_law_matches_finite_differences():
    def rms(k):
        g = SlidingGains()._replace(k=k)
        return _simulate(g, solver="rk4", dt=2e-5, check_dt=False).metrics.rms_e

    k0, h = 1e-3, 1e-6
    grad = float(jax.jit(jax.grad(rms))(k0))
    fd = (float(rms(k0 + h)) - float(rms(k0 - h))) / (2 * h)
    assert grad != 0.0 and grad == pytest.approx(fd, rel=1e-5)


def test_tuning_and_the_worst_case_search_take_the_law_from_its_protocol():
    space = ej.gain_space(LAW)
    assert space.names == ("k", "lam") and space.law == LAW
    with pytest.raises(ValueError, match="not a tunable SMC gain"):
        ej.gain_space(LAW, params=("kp",))
    with pytest.raises(ValueError, match="has none"):
        ej.TuneLoss(bound=1.0).validate(LAW)  # no Theorem 1 bound to tighten
    res = ej.tune(jax.random.key(0), LAW, n_steps=2, batch_size=2, t_final=T_FINAL, learning_rate=0.1,
                  progress=False)
    assert isinstance(res.gains, SlidingGains) and res.controller == LAW
    assert np.all(np.isfinite(res.loss[res.accepted]))
    moved = [float(getattr(res.gains, n)) != float(getattr(SlidingGains(), n)) for n in ("k", "lam")]
    assert any(moved) == bool(res.accepted[0]) and float(res.gains.phi) == SlidingGains().phi  # not tuned
    w = ej.worst_case_search(jax.random.key(1), LAW, n_starts=2, n_iters=1, t_final=T_FINAL)
    assert w.history.shape == (2, 2) and np.isfinite(w.rms_e)
    with pytest.raises(ValueError, match="variants of one law"):
        ej.worst_case_search(jax.random.key(1), [LAW, "arc"], t_final=T_FINAL)


def test_a_gains_pytree_of_another_law_is_refused():
    with pytest.raises(ValueError, match="needs SlidingGains"):
        _simulate(ej.PIDGains())
    with pytest.raises(ValueError, match="needs PIDGains"):
        ej.simulate(SETUP.plant, SETUP.model, SlidingGains(), None, SETUP.ref, t_final=T_FINAL,
                    theta_hat0=SETUP.theta_hat0, controller="pid")


def test_the_named_controllers_resolve_to_two_laws():
    arc, pid = ej.ARCLaw(), ej.PIDLaw()
    for name in ("arc", "drc", "ac", "nominal", "arc-practical"):
        law, variant = ej.resolve_controller(name)
        assert law == arc and isinstance(variant, ej.ARCConfig)
    assert ej.resolve_controller("pid") == (pid, None)
    assert ej.resolve_controller(ej.DRC) == (arc, ej.DRC)
    assert ej.resolve_controller(LAW) == (LAW, None)
    assert arc.uses_bounds and arc.filters_reference and arc.has_lyapunov
    assert not (pid.uses_bounds or pid.filters_reference or pid.has_lyapunov)
    assert hash(arc) == hash(ej.ARCLaw())  # static: equal laws share one compiled program
    with pytest.raises(ValueError, match="Controller"):
        ej.resolve_controller("smc")
