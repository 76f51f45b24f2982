"""References supply x_Ld and four consistent derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej

REFS = [ej.sinusoid(0.05, 1.0), ej.sinusoid(0.02, 3.0, 0.4, 0.01), ej.point_to_point(0.0, 0.05, 0.1, 0.5),
        ej.from_function(lambda t: 0.03 * jnp.tanh(4 * t - 2))]


@pytest.mark.parametrize("ref", REFS, ids=["sin", "sin-phase", "p2p", "function"])
def test_derivatives_are_consistent(ref):
    # off the knots t = 0.1, 0.6 of the move, where x_Ld^(5) jumps and central
    # differences of the third derivative are only first-order accurate
    ts = np.linspace(0.05, 0.95, 37) + 0.0123
    r = jax.vmap(ref)(ts)
    h = 1e-5
    fd = (jax.vmap(ref)(ts + h) - jax.vmap(ref)(ts - h)) / (2 * h)
    for k in range(4):  # d/dt of entry k equals entry k+1
        scale = float(jnp.max(jnp.abs(r[:, k + 1]))) + 1e-12
        np.testing.assert_allclose(fd[:, k], r[:, k + 1], atol=1e-6 * scale)


def test_point_to_point_is_rest_to_rest():
    ref = ej.point_to_point(0.01, 0.06, 0.2, 0.4)
    np.testing.assert_allclose(ref(0.0), [0.01, 0, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(ref(1.0), [0.06, 0, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(ref(0.4)[0], 0.035)
    # derivatives up to the fourth are continuous at the ends
    for t in (0.2, 0.6):
        np.testing.assert_allclose(ref(t - 1e-9)[1:], ref(t + 1e-9)[1:], atol=1e-3)


def test_references_are_traceable_pytrees():
    amps = jnp.array([0.01, 0.02, 0.03])
    out = jax.jit(jax.vmap(lambda a: ej.sinusoid(a, 1.0)(0.25)))(amps)
    np.testing.assert_allclose(out[:, 0], amps)
