"""Smooth projection: Property 1 (a)-(d), C^2 (in fact C^4) smoothness, and the profile's accuracy."""

from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np

import ehs_jax as ej
import ehs_jax.controllers

LO, HI, EPS = -1.0, 2.0, 0.25


def proj(t):
    return ej.smooth_projection(t, LO, HI, EPS)


def test_identity_inside_and_range():
    inside = jnp.linspace(LO, HI, 101)
    np.testing.assert_array_equal(proj(inside), inside)                    # (a)
    wide = jnp.linspace(-50.0, 50.0, 20001)
    out = proj(wide)
    assert float(out.min()) >= LO - EPS and float(out.max()) <= HI + EPS   # (b)
    np.testing.assert_allclose([proj(-1e9), proj(1e9)], [LO - EPS, HI + EPS])
    assert np.all(np.diff(np.asarray(out)) >= 0)                           # (c)


def test_derivatives_bounded_and_continuous_across_the_knots():
    d = [proj]
    for _ in range(4):
        d.append(jax.grad(d[-1]))
    grid = np.linspace(-5, 5, 4001)
    for k in range(1, 5):                                                 # (d)
        vals = np.asarray(jax.vmap(d[k])(grid))
        assert np.all(np.isfinite(vals)) and np.max(np.abs(vals)) < 1e3
    # continuity of derivatives 0..3 at each knot (theta_min, theta_max and the
    # saturation points +-2 eps beyond them): left and right limits agree
    for knot in (LO, HI, LO - 2 * EPS, HI + 2 * EPS):
        for k in range(4):
            left, right = float(d[k](knot - 1e-7)), float(d[k](knot + 1e-7))
            scale = max(1.0, abs(left))
            assert abs(left - right) < 1e-4 * scale, (knot, k, left, right)


def test_autodiff_derivative_matches_finite_differences(rng):
    t = rng.uniform(HI, HI + 2 * EPS, 20)
    h = 1e-6
    fd = (proj(t + h) - proj(t - h)) / (2 * h)
    np.testing.assert_allclose(jax.vmap(jax.grad(proj))(t), fd, rtol=1e-7, atol=1e-9)


def test_vector_projection_is_componentwise(bounds):
    th = np.array([1.0, -100.0, 5e12])
    out = ej.smooth_projection(th, bounds.theta_min, bounds.theta_max, bounds.eps_theta)
    np.testing.assert_allclose(out, [bounds.theta_max[0] + bounds.eps_theta[0],
                                     bounds.theta_min[1] - bounds.eps_theta[1], 5e12])


def test_derivatives_up_to_fifth_order_equal_the_closed_form():
    # independent of the module's coefficients: S(y) = 2 int_0^y (1 - s(r)) dr from the smoothstep s
    s = np.polynomial.Polynomial([0, 0, 0, 0, 35, -84, 70, -20])
    S = 2 * (np.polynomial.Polynomial([1]) - s).integ()
    w = 2 * EPS
    y = np.linspace(0.0, 1.4, 57)[1:]           # past the bound; y > 1 is the flat part
    y = y[np.abs(y - 1.0) > 1e-6]               # the fifth derivative jumps at y = 1 (C^4)
    d = [proj]
    for _ in range(5):
        d.append(jax.grad(d[-1]))
    for k in range(1, 6):
        Sk = S.deriv(k)(np.minimum(y, 1.0)) * (y < 1.0)
        above = np.asarray(jax.vmap(d[k])(HI + w * y))
        below = np.asarray(jax.vmap(d[k])(LO - w * y))
        expected = EPS * Sk / w ** k              # pi = HI + eps S(y) above, LO - eps S(y) below
        np.testing.assert_allclose(above, expected, rtol=1e-12, atol=1e-12 * np.max(np.abs(expected)))
        np.testing.assert_allclose(below, -expected * (-1.0) ** k, rtol=1e-12,
                                   atol=1e-12 * np.max(np.abs(expected)))


def _exact_profile_derivatives(order: int):
    """E^(k), k = 0..order, as exact rational coefficient lists (from the smoothstep, not the module)."""
    s = [Fraction(c) for c in (0, 0, 0, 0, 35, -84, 70, -20)]
    one_minus_s = [1 - s[0]] + [-c for c in s[1:]]
    E = [Fraction(0)] + [c / (i + 1) for i, c in enumerate(one_minus_s)]  # integral_0^y (1 - s)
    out = [E]
    for _ in range(order):
        out.append([i * c for i, c in enumerate(out[-1])][1:])
    return out


def _horner(coef, y: Fraction) -> Fraction:
    acc = Fraction(0)
    for c in reversed(coef):
        acc = acc * y + c
    return acc


def test_profile_and_derivatives_are_accurate_to_a_few_ulps_relative():
    """E^(k)(y), k = 0..4, within 8 eps relative of the exact value, including where they are tiny.

    Near y = 1 E' ~ 35 (1 - y)^4, E'' ~ (1 - y)^3, ..., and E'''' has two
    interior roots: a power-basis evaluation is only absolutely accurate
    (~1e-14) there.  The grid points are multiples of 2^-50, so HI + w y
    and LO - w y (w = 1/2) are exact and give y back exactly: the error is
    the evaluation's.
    """
    w = 2 * EPS
    assert w == 0.5
    roots4 = [(5 - 5 ** 0.5) / 10, (5 + 5 ** 0.5) / 10]  # of 5 y^2 - 5 y + 1 (E'''' / (y (1 - y)))
    y0 = np.array([1e-12, 1e-6, 1e-3, 0.1, 0.25, 1 / 3, 0.5, 0.7, 0.9, 0.99, 0.999,
                   1 - 1e-2, 1 - 1e-4, 1 - 1e-6, 1 - 2.0 ** -30, 1 - 2.0 ** -50,
                   *roots4, *(np.array(roots4) - 2.0 ** -50), *(np.array(roots4) + 1e-9)])
    y0 = np.round(y0 * 2.0 ** 50) / 2.0 ** 50
    exact = _exact_profile_derivatives(4)
    d_above, d_below, d_excess = [lambda t: proj(HI + t)], [lambda t: proj(LO - t)], [ehs_jax.controllers.projection_excess]
    for _ in range(4):
        d_above.append(jax.grad(d_above[-1]))
        d_below.append(jax.grad(d_below[-1]))
        d_excess.append(jax.grad(d_excess[-1]))
    t = w * y0                                   # exact: a power of 2 times y0
    worst = np.zeros(5)
    for k in range(5):
        # d^k/dt^k pi(HI + t) = w^(1-k) E^(k)(t / w) = -d^k/dt^k pi(LO - t) for k >= 1;
        # for k = 0 the excess 2 E(y) (pi itself carries the rounding of HI + w E)
        if k == 0:
            got = [np.asarray(jax.vmap(d_excess[0])(jnp.asarray(y0))) / 2]
        else:
            got = [np.asarray(jax.vmap(d_above[k])(jnp.asarray(t))) * w ** (k - 1),
                   -np.asarray(jax.vmap(d_below[k])(jnp.asarray(t))) * w ** (k - 1),
                   np.asarray(jax.vmap(d_excess[k])(jnp.asarray(y0))) / 2]
        want = [_horner(exact[k], Fraction(float(y))) for y in y0]
        for g in got:
            # E''' (1/2) = 0 exactly: there the value must be 0
            rel = [float(abs(Fraction(float(gi)) - wi) / abs(wi)) if wi else (np.inf if gi else 0.0)
                   for gi, wi in zip(g, want)]
            worst[k] = max(worst[k], max(rel))
            assert max(rel) <= 8 * np.finfo(float).eps, (k, y0[int(np.argmax(rel))], max(rel))
    print("\nprofile E^(k), k = 0..4: max relative error " + ", ".join(f"{e:.1e}" for e in worst)
          + f" (eps = {np.finfo(float).eps:.1e})")
