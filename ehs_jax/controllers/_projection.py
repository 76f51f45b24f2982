"""Smooth projection of the parameter estimates (Property 1 of the paper).

Each component is projected independently:

    pi(t) = t                                   on [theta_min, theta_max]
    pi(t) = theta_max + eps * S(( t - theta_max) / (2 eps))   above
    pi(t) = theta_min - eps * S((theta_min - t) / (2 eps))    below

with S(y) = 2 * integral_0^min(y,1) (1 - s(r)) dr and s the C^3 "smoothstep"
s(r) = 35 r^4 - 84 r^5 + 70 r^6 - 20 r^7.  Hence
  (a) pi is the identity on Omega_theta;
  (b) pi maps into [theta_min - eps, theta_max + eps] (S rises from 0 to 1);
  (c) pi' = 1 - s >= 0, so pi is nondecreasing;
  (d) pi is piecewise polynomial and C^4 (s has three vanishing derivatives
      at both ends), so every derivative is bounded.
The control law needs pi'' (u contains d^2 alpha2 / d theta_hat^2); gradient
tuning through the simulator needs pi''' -- C^4 covers both with margin.
"""

from __future__ import annotations

import functools
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ..numerics._fastmath import _polyval

__all__ = ["smooth_projection", "projection_excess"]


# E(y) = S(y)/2 = integral_0^y (1 - s(r)) dr = y - 7 y^5 + 14 y^6 - 10 y^7 + 5/2 y^8 on [0, 1]
_E = np.polynomial.Polynomial([0.0, 1.0, 0.0, 0.0, 0.0, -7.0, 14.0, -10.0, 2.5])
_Y = np.polynomial.Polynomial([0.0, 1.0])
_U = np.polynomial.Polynomial([1.0, -1.0])  # u = 1 - y

# Each E^(k) is evaluated in a factored form, accurate to a few ulps relative
# on all of [0, 1].  In the power basis E^(k)(y) carries an absolute error of
# a few ulps of sum_j |c_j| y^j (1e-14 and more), while near y = 1 the law's
# pi' = E' ~ 35 (1 - y)^4 and pi'' ~ E'' ~ -140 (1 - y)^3 are tiny (relative
# error 1e-7 where E' ~ 1e-7), as is each E^(k) near its interior roots.
# No step below cancels (each factor is a few roundings at most):
#   E(y)     = y - y^5 R(1 - y),  R(u) = 1/2 + 3/2 u + 5/2 u^2 + 5/2 u^3
#              (R has positive coefficients, and y^5 R(1 - y) <= y/2),
#   E^(k)(y) = y^a (1 - y)^b prod_j ((y - r_j,hi) - r_j,lo) q_k(y),  k >= 1,
# evaluated as (y u)^m y^(a-m) u^(b-m) ..., u = 1 - y (exact for y >= 1/2,
# Sterbenz), m = min(a, b): a and b are the multiplicities of the roots 0 and
# 1, r_j = r_j,hi + r_j,lo the interior roots as double-doubles (y - r_j,hi is
# exact near r_j), and q_k the rest, with coefficients of one sign (no
# cancellation for y >= 0).  E.g. E' = u^4 (1 + 4 y + 10 y^2 + 20 y^3),
# E'' = (y u)^3 (-140), E^(3) = (y u)^2 (y - 1/2) 840.


def _exact_quotient(p, d):
    """p / d for a divisor d of p (small integer coefficients: exact in float64)."""
    q, r = divmod(p, d)
    assert not np.any(r.coef), (p, d, r)
    return q


def _horner_exact(coef, x: Fraction) -> Fraction:
    return functools.reduce(lambda acc, c: acc * x + c, reversed(coef), Fraction(0))


def _split_root(p, guess: float) -> tuple[float, float]:
    """The root of p near guess as hi + lo (hi the nearest double), by Newton's method in rationals."""
    c = [Fraction(x) for x in p.coef]
    dc = [i * c[i] for i in range(1, len(c))]
    x = Fraction(guess)
    for _ in range(3):  # quadratic convergence from 1e-16: below 1e-60
        if _horner_exact(c, x) == 0:
            break
        x -= _horner_exact(c, x) / _horner_exact(dc, x)
    assert abs(_horner_exact(c, x)) < 1e-40 * max(abs(ci) for ci in c), (p, guess)
    hi = float(x)
    return hi, float(x - Fraction(hi))


def _factor(k: int):
    """(a, b, roots, coef) with E^(k)(y) = y^a (1 - y)^b prod_j (y - r_j) q(y), q = sum_i coef[i] y^i."""
    p, a, b = _E.deriv(k), 0, 0
    while p.degree() > 0 and p.coef[0] == 0.0:
        p, a = _exact_quotient(p, _Y), a + 1
    while p.degree() > 0 and p(1.0) == 0.0:
        p, b = _exact_quotient(p, _U), b + 1
    guesses = sorted(r.real for r in p.roots() if abs(r.imag) < 1e-9 and 0.0 < r.real < 1.0)
    roots = tuple(_split_root(p, r) for r in guesses)
    if roots:
        p = p // np.polynomial.Polynomial.fromroots([hi for hi, _ in roots])
    coef = tuple(float(c) for c in p.coef)
    assert all(c > 0 for c in coef) or all(c < 0 for c in coef), (k, coef)
    return a, b, roots, coef


def _evaluate(k: int, form, y, polyval, opaque=lambda c: c):
    """E^(k)(y), y in [0, 1], in its factored form; polyval(coef, y) is Horner (numpy or jax).

    opaque(c) is c where the compiler must not treat c as a constant (XLA
    folds (y - hi) - lo into y - (hi + lo) = y - hi otherwise).
    """
    u = 1.0 - y
    if k == 0:
        return y - y**5 * polyval(form, u)
    a, b, roots, coef = form
    m = min(a, b)
    out = coef[0] if len(coef) == 1 else polyval(coef, y)
    if m:
        out = (y * u) ** m * out
    if a > m:
        out = y ** (a - m) * out
    if b > m:
        out = u ** (b - m) * out
    for hi, lo in roots:
        out = ((y - hi) - opaque(lo) if lo else y - hi) * out
    return out


def _factored_forms() -> list:
    """The forms of E^(k), k = 0..deg E, checked against the power basis on a grid."""
    r = -_exact_quotient(_E - _Y, _Y**5)(_U)  # E = y - y^5 R(1 - y)
    assert np.all(r.coef > 0), r
    forms = [tuple(float(c) for c in r.coef)] + [_factor(k) for k in range(1, _E.degree() + 1)]
    grid = np.linspace(0.0, 1.0, 1025)
    horner = lambda coef, y: np.polynomial.polynomial.polyval(y, coef)
    for k, form in enumerate(forms):
        power = _E.deriv(k)
        scale = np.polynomial.Polynomial(np.abs(power.coef))(grid)  # the power basis' own error scale
        assert np.all(np.abs(_evaluate(k, form, grid, horner) - power(grid)) <= 1e-15 * scale), k
    return forms


_FORMS = _factored_forms()


def _opaque(c: float) -> Array:
    """The constant c, hidden from XLA's constant folding (the barrier itself compiles to nothing)."""
    return jax.lax.optimization_barrier(jnp.asarray(c))


def _profile_derivative(k: int):
    """E^(k) clamped at y = 1 (E = 1/2 and every derivative 0 beyond), as a custom-JVP function.

    The law differentiates the projection up to third order (fourth in
    tuning) along many directions.  Through the profile's expression itself
    every order and direction would pay for the derivative of each step;
    with d E^(k) = E^(k+1) dy each order is one product with a value that
    every direction shares.  Values: the factored forms above.
    """
    form = _FORMS[k]

    @jax.custom_jvp
    def profile(y: ArrayLike) -> Array:
        # where, not jnp.clip: clip's derivative rule splits ties with extra selects
        value = _evaluate(k, form, jnp.where(y > 1.0, 1.0, y), _polyval, _opaque)
        return value if k == 0 else jnp.where(y > 1.0, 0.0, value)

    @profile.defjvp
    def _jvp(primals, tangents):
        (y,), (dy,) = primals, tangents
        if k >= _E.degree():
            return profile(y), jnp.zeros_like(dy)
        return profile(y), _PROFILE[k + 1](y) * dy

    return profile


_PROFILE = [_profile_derivative(k) for k in range(_E.degree() + 1)]  # read by the rules at trace time


def _excess(y: ArrayLike) -> Array:
    """S(y)/2 = integral_0^min(y,1) (1 - s(r)) dr for y >= 0; equals 1/2 for y >= 1."""
    return _PROFILE[0](y)


def projection_excess(y: ArrayLike) -> Array:
    """The profile S(y) in [0, 1] used beyond each bound (y >= 0 in units of 2 eps; 0 below)."""
    return 2.0 * _excess(jnp.where(y < 0.0, 0.0, y))


def smooth_projection(theta_hat: ArrayLike, theta_min: ArrayLike, theta_max: ArrayLike, eps_theta: ArrayLike) -> Array:
    """Project theta_hat (..., 3) smoothly into [theta_min - eps, theta_max + eps].

    All arguments broadcast; units are those of theta.  Identity inside
    [theta_min, theta_max].
    """
    # Written for the law's nested jvps (up to third order in tuning): every
    # select on the tangent path is paid at every order, so the side is a
    # piecewise-constant factor, there is one profile evaluation per component,
    # and the round-off guard of (b) carries no derivative.
    width = 2.0 * eps_theta
    above, below = theta_hat > theta_max, theta_hat < theta_min
    side = jnp.where(above, 1.0, jnp.where(below, -1.0, 0.0))  # +1 above, -1 below, 0 inside
    bound = jnp.where(above, theta_max, theta_min)
    y = side * (theta_hat - bound) / width  # distance past the violated bound, >= 0
    edge = jnp.where(side == 0.0, theta_hat, bound)
    out = edge + side * (width * _excess(y))
    # Property 1 (b) exact under round-off: out is within an ulp of the clamp
    # wherever it bites, so out + (clamped - out) is exactly the clamped value
    clamped = jnp.clip(out, theta_min - eps_theta, theta_max + eps_theta)
    return out + jax.lax.stop_gradient(clamped - out)
