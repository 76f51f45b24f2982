"""Scalar summaries of a simulated trajectory."""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

__all__ = ["rms"]

Array = Any


def rms(signal: Array, t: Array, t_start: Array = 0.0) -> Array:
    """Root mean square of ``signal`` (..., n) over samples with t >= t_start (t: (n,))."""
    mask = t >= t_start
    count = jnp.maximum(jnp.sum(mask), 1).astype(jnp.result_type(signal))
    return jnp.sqrt(jnp.sum(jnp.where(mask, signal, 0.0) ** 2, axis=-1) / count)
