"""Checks on concrete configuration values that never fail under tracing.

Parameter pytrees are rebuilt by JAX with tracers (inside ``jit``/``vmap``/
``grad``) or with placeholder leaves (tree utilities).  Each check therefore
looks only at values it can read on the host -- Python numbers, NumPy arrays
and committed (non-traced) JAX arrays -- and silently skips everything else.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


def concrete(value: Any) -> np.ndarray | None:
    """Return ``value`` as a float NumPy array, or None if it is not readable now."""
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, (bool, int, float, np.ndarray, np.generic, jax.Array)):
        try:
            return np.asarray(value, dtype=float)
        except (TypeError, ValueError):  # e.g. a deleted / abstract buffer
            return None
    return None


def check(name: str, value: Any, predicate, requirement: str) -> None:
    """Raise ``ValueError`` unless ``predicate(array)`` holds for a concrete value."""
    arr = concrete(value)
    if arr is None:
        return
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if not np.all(predicate(arr)):
        raise ValueError(f"{name} must be {requirement}, got {value!r}")


def positive(name: str, value: Any) -> None:
    check(name, value, lambda a: a > 0, "> 0")


def positive_number(name: str, value: Any, why: str = "") -> None:
    """Raise ``ValueError`` unless value is a finite Python number > 0 (not a bool): a static option."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < float("inf"):
        raise ValueError(f"{name} must be a finite number > 0{why}, got {value!r}")


def nonnegative(name: str, value: Any) -> None:
    check(name, value, lambda a: a >= 0, ">= 0")


def shape(name: str, value: Any, expected: tuple[int, ...]) -> None:
    """Check the trailing shape (leading batch axes are allowed)."""
    arr = concrete(value)
    if arr is None:
        return
    if arr.shape[arr.ndim - len(expected):] != expected or arr.ndim < len(expected):
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, expected))}), got {arr.shape}")
