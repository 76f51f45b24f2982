"""The vectorizable sin/cos (ehs_jax.numerics._fastmath) against the x87 long-double libm."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej
from ehs_jax.numerics._fastmath import EXACT_REDUCTION_LIMIT, cos, sin, sincos

_sincos = jax.jit(sincos)


def _ulp_errors(x: np.ndarray) -> tuple[float, float]:
    """Largest |error| of sin and cos in ulps of the exact value (long double as reference)."""
    s, c = (np.asarray(a, np.longdouble) for a in _sincos(jnp.asarray(x)))
    xl = x.astype(np.longdouble)
    out = []
    for got, exact in ((s, np.sin(xl)), (c, np.cos(xl))):
        ulp = np.spacing(np.abs(exact.astype(np.float64)))
        out.append(float(np.max(np.abs(got - exact) / ulp)))
    return tuple(out)


@pytest.mark.parametrize("limit", [1.0, 100.0, 1e4, EXACT_REDUCTION_LIMIT])
def test_within_one_ulp(limit):
    x = np.random.default_rng(0).uniform(-limit, limit, 200_000)
    err_sin, err_cos = _ulp_errors(x)
    assert err_sin < 1.0 and err_cos < 1.0, (err_sin, err_cos)


def test_within_one_ulp_near_the_zeros():
    # x within a few ulps of k pi/2: the reduction's cancellation is at its worst
    k = np.arange(-200_000, 200_000, 7, dtype=np.float64)
    x = k * (np.pi / 2)
    for near in (x, np.nextafter(x, np.inf), np.nextafter(x, -np.inf)):
        err_sin, err_cos = _ulp_errors(near[near != 0.0])
        assert err_sin < 1.0 and err_cos < 1.0, (err_sin, err_cos)


def test_special_values():
    s, c = _sincos(jnp.asarray([0.0, np.inf, -np.inf, np.nan]))
    assert float(s[0]) == 0.0 and float(c[0]) == 1.0
    assert np.all(np.isnan(np.asarray(s[1:]))) and np.all(np.isnan(np.asarray(c[1:])))


def test_derivatives_are_the_exact_ones():
    x = jnp.linspace(-20.0, 20.0, 101)
    d1 = jax.vmap(jax.grad(sin))(x)
    d4 = jax.vmap(jax.grad(jax.grad(jax.grad(jax.grad(cos)))))(x)
    np.testing.assert_array_equal(np.asarray(d1), np.asarray(cos(x)))
    np.testing.assert_array_equal(np.asarray(d4), np.asarray(cos(x)))
    # and they are derivatives: central differences of the function itself
    h = 1e-5
    fd = (np.asarray(sin(x + h)) - np.asarray(sin(x - h))) / (2 * h)
    np.testing.assert_allclose(np.asarray(d1), fd, atol=1e-10)


def test_other_dtypes_fall_back_to_jnp():
    x = jnp.linspace(-5.0, 5.0, 11, dtype=jnp.float32)
    s, c = sincos(x)
    assert s.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(s), np.asarray(jnp.sin(x)))
    np.testing.assert_array_equal(np.asarray(c), np.asarray(jnp.cos(x)))


def test_references_and_disturbances_use_it():
    t = jnp.linspace(0.0, 3.0, 301)
    ref = ej.sinusoid(0.05, 1.3, 0.4)
    arg = 2 * np.pi * 1.3 * np.asarray(t) + 0.4
    np.testing.assert_allclose(np.asarray(jax.vmap(ref)(t)[:, 0]), 0.05 * np.sin(arg), rtol=0, atol=1e-17)
    amp, omega, phase = np.asarray([0.3, 0.2]), np.asarray([3.0, 11.0]), np.asarray([0.1, 2.0])
    dist = ej.MultisineDisturbance(1.0, jnp.asarray(amp), jnp.asarray(omega), jnp.asarray(phase))
    expected = 1.0 + np.sum(amp * np.sin(omega * np.asarray(t)[:, None] + phase), axis=1)
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda s: dist(s, None))(t)), expected, rtol=0, atol=1e-15)
