"""Fixed-step classical Runge-Kutta (RK4) on pytrees."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

__all__ = ["rk4_step", "rk4_stability"]

Array = Any


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


_C = (0.0, 0.5, 0.5, 1.0)          # stage times
_B = (1.0 / 6, 2.0 / 6, 2.0 / 6, 1.0 / 6)  # weights


def rk4_step(f: Callable, t: Array, y: Any, dt: Array, has_aux: bool = False):
    """One RK4 step of y' = f(t, y) over a pytree state y.

    The four stages run as a ``lax.scan``, so ``f`` is traced and compiled
    once rather than four times: the closed-loop law is a large program and
    this divides compile time (and the size of its derivatives) by about four.
    With ``has_aux`` f returns (dy, aux) and the step returns (y_next, aux of
    the first stage), i.e. the aux at (t, y) comes for free.
    """
    def call(tt, yy):
        return f(tt, yy) if has_aux else (f(tt, yy), ())

    # k has the structure of y; aux comes out as the scan's per-stage output, so
    # nothing needs tracing f ahead of the scan (that would double the trace time)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, y)
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(y))
    coeffs = (jnp.asarray(_C, dtype), jnp.asarray(_B, dtype))

    def stage(carry, c_b):
        k_prev, acc = carry
        c, b = c_b
        k, aux = call(t + c * dt, _axpy(c * dt, k_prev, y))
        return (k, _axpy(b, k, acc)), aux

    (_, incr), aux = jax.lax.scan(stage, (zeros, zeros), coeffs)
    y_next = _axpy(dt, incr, y)
    if not has_aux:
        return y_next
    return y_next, jax.tree_util.tree_map(lambda a: a[0], aux)


def rk4_stability(z: Array) -> Array:
    """RK4's stability function R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 (z = lambda dt)."""
    return 1.0 + z * (1.0 + z * (0.5 + z * (1.0 / 6.0 + z / 24.0)))
