"""Fixed-step classical Runge-Kutta (RK4) on pytrees."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

__all__ = ["rk4_step", "rk4_stability"]

Array = Any


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(f: Callable, t: Array, y: Any, dt: Array, has_aux: bool = False):
    """One RK4 step of y' = f(t, y) over a pytree state y.

    With ``has_aux`` f returns (dy, aux) and the step returns (y_next, aux of
    the first stage), i.e. the aux at (t, y) comes for free.
    """
    def call(tt, yy):
        return f(tt, yy) if has_aux else (f(tt, yy), None)

    k1, aux = call(t, y)
    k2, _ = call(t + 0.5 * dt, _axpy(0.5 * dt, k1, y))
    k3, _ = call(t + 0.5 * dt, _axpy(0.5 * dt, k2, y))
    k4, _ = call(t + dt, _axpy(dt, k3, y))
    y_next = jax.tree_util.tree_map(
        lambda yi, a, b, c, d: yi + dt / 6.0 * (a + 2.0 * b + 2.0 * c + d), y, k1, k2, k3, k4)
    return (y_next, aux) if has_aux else y_next


def rk4_stability(z: Array) -> Array:
    """RK4's stability function R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 (z = lambda dt)."""
    return 1.0 + z * (1.0 + z * (0.5 + z * (1.0 / 6.0 + z / 24.0)))
