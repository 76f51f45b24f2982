"""Elementary functions for the closed loop's hot path, in vectorizable float64.

XLA's CPU backend evaluates float64 ``sin``/``cos`` one element at a time,
far slower per element than ``exp`` or ``tanh``, and the closed loop calls
them at every RK4 stage (the multisine disturbances and the sinusoidal
references).  :func:`sincos` computes both from one argument reduction and
two short polynomials, all multiply-adds and selects that XLA vectorizes
(the timings are in docs/history.md).

Accuracy of :func:`sincos` (tests/test_fastmath.py, against the x87
long-double ``sin``/``cos``): within one ulp for |x| < 3.2e6, i.e.
round-off.  The argument is reduced as in fdlibm's
``__ieee754_rem_pio2``: pi/2 split into 31 + 32 + 53 bits, x - k pi/2
carried as a head and a tail, exact while the quadrant count k =
round(2x/pi) has at most 21 bits.  Beyond that the reduction loses bits,
the more the larger |x|.  The kernels are fdlibm's
``__kernel_sin``/``__kernel_cos`` on |r| <= pi/4.
Other dtypes fall back to ``jnp.sin``/``jnp.cos``.

Derivatives are exact by construction (a custom JVP: sin' = cos, cos' = -sin),
to any order.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

__all__ = ["sincos", "sin", "cos", "EXACT_REDUCTION_LIMIT"]

EXACT_REDUCTION_LIMIT = 3.2e6
"""|x| [rad] below which the argument reduction is exact (k = round(2x/pi) < 2^21)."""

_TWO_OVER_PI = 6.36619772367581382433e-01
# pi/2 = _PIO2_1 + _PIO2_2 + _PIO2_2T: the first two carry 31 and 32 bits, so
# k * _PIO2_1 and k * _PIO2_2 are exact for |k| < 2^21
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_2T = 2.02226624879595063154e-21
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


def _polyval(coef, y: ArrayLike) -> Array:
    """sum_i coef[i] y^i by Horner's rule (coefficients in ascending order), with the shape of y."""
    out = jnp.full_like(y, coef[-1])
    for c in reversed(coef[:-1]):
        out = c + y * out
    return out


def _kernels(r: ArrayLike, tail: ArrayLike) -> tuple[Array, Array]:
    """sin, cos of r + tail for |r| <= pi/4, |tail| <= ulp(r) (fdlibm's __kernel_sin, __kernel_cos)."""
    z = r * r
    v = z * r
    s = r - ((z * (0.5 * tail - v * _polyval(_SIN[1:], z)) - tail) - v * _SIN[0])
    hz = 0.5 * z
    w = 1.0 - hz
    # 1 - z/2 loses the low bits of z/2; ((1 - w) - hz) puts them back
    c = w + (((1.0 - w) - hz) + (z * z * _polyval(_COS, z) - r * tail))
    return s, c


def _sincos_f64(x: ArrayLike) -> tuple[Array, Array]:
    k = jnp.round(x * _TWO_OVER_PI)
    # x - k pi/2 as r + tail (fdlibm's __ieee754_rem_pio2, second iteration):
    # t and w exact, then the rounding error of t - w carried in the tail
    t = x - k * _PIO2_1
    w = k * _PIO2_2
    r = t - w
    w = k * _PIO2_2T - ((t - r) - w)
    head = r - w
    tail = (r - head) - w
    s, c = _kernels(head, tail)
    q = k - 4.0 * jnp.floor(0.25 * k)  # quadrant 0..3
    odd = (q == 1.0) | (q == 3.0)
    sin_x = jnp.where(odd, c, s)
    cos_x = jnp.where(odd, s, c)
    sin_x = jnp.where(q >= 2.0, -sin_x, sin_x)
    cos_x = jnp.where((q == 1.0) | (q == 2.0), -cos_x, cos_x)
    return sin_x, cos_x


@jax.custom_jvp
def sincos(x: ArrayLike) -> tuple[Array, Array]:
    """(sin x, cos x) elementwise, any shape; x in radians.  See the module docstring for accuracy."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float64:
        return jnp.sin(x), jnp.cos(x)
    return _sincos_f64(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def sin(x: ArrayLike) -> Array:
    """sin x, elementwise (:func:`sincos`; the unused cos is removed by XLA)."""
    return sincos(x)[0]


def cos(x: ArrayLike) -> Array:
    """cos x, elementwise (:func:`sincos`)."""
    return sincos(x)[1]

