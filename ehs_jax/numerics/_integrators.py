"""Fixed-step classical Runge-Kutta (RK4) on pytrees."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jax import Array
from jax.typing import ArrayLike

from .._tree import anchored_zeros

__all__ = ["rk4_step", "rk4_stability", "STAGES"]

STAGES = ("scan", "unrolled")
"""How :func:`rk4_step` lays out its four stages in the compiled program (see there)."""

_C = (0.0, 0.5, 0.5, 1.0)          # stage times
_B = (1.0 / 6, 2.0 / 6, 2.0 / 6, 1.0 / 6)  # weights


def rk4_step(f: Callable, t: ArrayLike, y: Any, dt: ArrayLike, has_aux: bool = False, stages: str = "scan"):
    """One RK4 step of y' = f(t, y) over a pytree state y.

    The four stages are a ``lax.scan`` over one flat state vector, so ``f``
    is traced once rather than four times (the closed-loop law is a large
    program; tracing it dominates compile time).  ``stages`` picks how XLA
    compiles that scan: "scan" keeps a loop of four iterations (the shortest
    compile); "unrolled" writes the four stages out (``unroll=4``), which lets
    XLA fuse across stages: faster per step for the batched closed loop on
    CPU, for a longer XLA compile (experiments/benchmark.py measures both).
    Both evaluate the same arithmetic, so they agree to round-off.

    With ``has_aux`` f returns (dy, aux) and the step returns (y_next, aux of
    the first stage), i.e. the aux at (t, y) comes for free.
    """
    if stages not in STAGES:
        raise ValueError(f"stages must be one of {STAGES}, got {stages!r}")
    flat, unravel = ravel_pytree(y)
    dtype = flat.dtype

    def stage(carry, c_b):
        k_prev, acc = carry
        c, b = c_b
        out = f(t + c * dt, unravel(flat + (c * dt) * k_prev))
        dy, aux = out if has_aux else (out, ())
        k = ravel_pytree(dy)[0]
        return (k, acc + b * k), aux

    # k and acc start with the batch/tangent structure of y: one pass of
    # scan's vmap/jvp rules (see _tree.anchor); aux is the scan's per-stage
    # output, so nothing traces f ahead of the scan.
    zeros = anchored_zeros(flat, flat)
    coeffs = (jnp.asarray(_C, dtype), jnp.asarray(_B, dtype))
    (_, incr), aux = jax.lax.scan(stage, (zeros, zeros), coeffs, unroll=4 if stages == "unrolled" else 1)
    y_next = unravel(flat + dt * incr)
    if not has_aux:
        return y_next
    return y_next, jax.tree_util.tree_map(lambda a: a[0], aux)


def rk4_stability(z: ArrayLike) -> Array:
    """RK4's stability function R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 (z = lambda dt)."""
    return 1.0 + z * (1.0 + z * (0.5 + z * (1.0 / 6.0 + z / 24.0)))
