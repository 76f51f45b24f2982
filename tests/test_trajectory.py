"""Trajectory initialization (52)-(53): z(0) = 0, and the filter's dynamics."""

import jax
import jax.numpy as jnp
import numpy as np

import ehs_jax as ej
import ehs_jax.controllers


def test_initialization_zeroes_z_for_random_states_and_estimates(rng, model, gains, bounds):
    ref = ej.sinusoid(0.05, 1.0, 0.3)

    @jax.jit
    def z_at_start(x0, th0):
        ed0 = ej.initial_planning_error(x0, th0, ref(0.0), model, bounds)
        r0 = ej.reference_with_filter(ref(0.0), ed0, gains.filter_pole)
        _, _, diag = ej.arc_control(x0, 0.0, th0, r0, model, gains, bounds)
        return diag, r0

    for _ in range(25):
        x0 = jnp.asarray([rng.normal() * 0.05, rng.normal() * 0.2, rng.normal() * 2e6, rng.normal() * 1e-4])
        th0 = jnp.asarray(bounds.theta_min - bounds.eps_theta
                          + rng.uniform(size=3) * (bounds.theta_max - bounds.theta_min + 2 * bounds.eps_theta))
        diag, r0 = z_at_start(x0, th0)
        assert abs(float(diag["e1"])) <= 1e-16 * (abs(float(x0[0])) + 0.05)  # (x - r) + r round-off
        assert abs(float(diag["z2"])) <= 1e-13 * (abs(float(x0[1])) + 1.0)
        assert abs(float(diag["z3"])) <= 1e-11 * (abs(float(x0[2])) + abs(float(diag["alpha2"])))
        assert abs(float(diag["z4"])) <= 1e-9 * (abs(float(diag["Q_L"])) + abs(float(diag["alpha3"])) + 1e-12)
        assert float(diag["V4"]) <= 1e-12 * float(gains.eps_V / gains.lambda_V)
        np.testing.assert_allclose(r0[:2], x0[:2], rtol=0, atol=1e-15)  # (x - r) + r round-off


def test_filter_poles_and_transition():
    pole = 40.0
    M = ehs_jax.controllers.filter_matrix(pole)
    np.testing.assert_allclose(np.poly(np.asarray(M)), [1, 4 * pole, 6 * pole**2, 4 * pole**3, pole**4], rtol=1e-12)
    # planning error decays as the closed form of a 4-fold pole: e_d(t) = exp(-p t) * cubic
    ed0 = jnp.array([1e-3, 0.0, 0.0, 0.0])
    t = 0.05
    ed_t = jax.scipy.linalg.expm(M * t) @ ed0
    pt = pole * t
    # expm of this companion matrix (entries from 1 to p^4 = 2.6e6) is good to ~1e-10
    np.testing.assert_allclose(ed_t[0], 1e-3 * np.exp(-pt) * (1 + pt + pt**2 / 2 + pt**3 / 6), rtol=1e-9)
    np.testing.assert_allclose(ehs_jax.controllers.filter_derivative(ed0, pole), M @ ed0, rtol=1e-14)
