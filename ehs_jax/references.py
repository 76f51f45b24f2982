"""Reference trajectories x_Ld(t) with their first four time derivatives.

A reference is a callable pytree ``ref(t) -> (5,)`` returning
(x_Ld, x_Ld', x_Ld'', x_Ld''', x_Ld'''') in m, m/s, ..., m/s^4.  The ARC law
needs all four derivatives: alpha2 uses x1d..x1d'', alpha3 adds x1d''', u
adds x1d''''.  Because references are pytrees, their numbers can be traced,
e.g. ``vmap`` over amplitudes.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from .numerics._fastmath import _polyval, sincos

__all__ = ["Sinusoid", "PointToPoint", "FunctionReference", "sinusoid", "point_to_point", "from_function"]


class Sinusoid(NamedTuple):
    """x_Ld = offset + amplitude sin(2 pi freq_hz t + phase)."""

    amplitude: ArrayLike = 0.05
    freq_hz: ArrayLike = 1.0
    phase: ArrayLike = 0.0
    offset: ArrayLike = 0.0

    def __call__(self, t: ArrayLike) -> Array:
        w = 2.0 * jnp.pi * self.freq_hz
        arg = w * t + self.phase
        s, c = sincos(arg)
        a = self.amplitude
        return jnp.stack([self.offset + a * s, a * w * c, -a * w**2 * s, -a * w**3 * c, a * w**4 * s])


def sinusoid(amplitude: ArrayLike = 0.05, freq_hz: ArrayLike = 1.0, phase: ArrayLike = 0.0, offset: ArrayLike = 0.0) -> Sinusoid:
    """The benchmark reference: x_Ld = offset + amplitude sin(2 pi freq_hz t + phase) [m]."""
    return Sinusoid(amplitude, freq_hz, phase, offset)


# Degree-9 "smoothstep": s(0)=0, s(1)=1 and derivatives 1..4 vanish at both
# ends, so a move made of it has continuous x_Ld^(4) everywhere.
_STEP = np.polynomial.Polynomial([0, 0, 0, 0, 0, 126, -420, 540, -315, 70])
_STEP_DERIVS = tuple(tuple(_STEP.deriv(k).coef) for k in range(5))


class PointToPoint(NamedTuple):
    """Smooth rest-to-rest move from x0 to x1 [m], starting at t0 [s], lasting duration [s].

    Uses the degree-9 polynomial with vanishing 1st-4th derivatives at both
    ends, so x_Ld^(4) is continuous.  Holds x0 before and x1 after the move.
    """

    x0: ArrayLike = 0.0
    x1: ArrayLike = 0.05
    t0: ArrayLike = 0.0
    duration: ArrayLike = 0.5

    def __call__(self, t: ArrayLike) -> Array:
        y = jnp.clip((t - self.t0) / self.duration, 0.0, 1.0)
        inside = (t > self.t0) & (t < self.t0 + self.duration)
        span = self.x1 - self.x0
        vals = [self.x0 + span * _polyval(_STEP_DERIVS[0], y)]
        for k in range(1, 5):
            dk = span * _polyval(_STEP_DERIVS[k], y) / self.duration**k
            vals.append(jnp.where(inside, dk, 0.0))
        return jnp.stack(vals)


def point_to_point(x0: ArrayLike = 0.0, x1: ArrayLike = 0.05, t0: ArrayLike = 0.0, duration: ArrayLike = 0.5) -> PointToPoint:
    """Smooth (C^4) rest-to-rest move from x0 to x1 over [t0, t0 + duration]."""
    return PointToPoint(x0, x1, t0, duration)


class FunctionReference(NamedTuple):
    """Any smooth scalar x_Ld(t); its derivatives come from nested forward-mode autodiff."""

    fn: Callable[[Array], Array]

    def __call__(self, t: ArrayLike) -> Array:
        derivs = [self.fn]
        for _ in range(4):
            prev = derivs[-1]
            derivs.append(lambda s, prev=prev: jax.jvp(prev, (s,), (jnp.ones_like(s),))[1])
        t = jnp.asarray(t, dtype=jnp.result_type(float))
        return jnp.stack([jnp.asarray(f(t)) for f in derivs])


def from_function(fn: Callable[[Array], Array]) -> FunctionReference:
    """Wrap a smooth JAX-traceable x_Ld(t) [m]; derivatives by ``jax.jvp``.

    The function is static configuration: reuse the same object across calls
    to avoid recompilation.
    """
    if not callable(fn):
        raise ValueError("from_function needs a callable t -> x_Ld(t)")
    return FunctionReference(fn)
