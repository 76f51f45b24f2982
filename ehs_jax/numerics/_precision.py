"""Floating-point precision control.

ehs_jax simulates in float64 by default.  The SI state spans about 16
decades (x_v ~ 1e-5 m, P_L ~ 1e6 Pa) and the balanced gains some 40
(w3 ~ 1e-16, gamma3 ~ 1e22): all inside float32's range, so float32 runs,
but with 7 digits through the law's nested partials: its metrics depart
from float64's by little on most cases and by far more on cases at the
stiff corner of Omega_theta, for little speed on the CPU
(experiments/precision.py measures both).  JAX starts in float32,
so entry points (experiments, notebooks, tests) call :func:`enable_x64` once,
explicitly, before creating any array.  Importing ehs_jax never changes it.
"""

from __future__ import annotations

import warnings

import jax

__all__ = ["enable_x64", "x64_enabled", "warn_if_not_x64"]


def enable_x64(enable: bool = True) -> None:
    """Switch JAX's default float/int width to 64 bit (``jax_enable_x64``).

    Call this before creating arrays; arrays made earlier keep their dtype.
    """
    jax.config.update("jax_enable_x64", bool(enable))


def x64_enabled() -> bool:
    """Whether JAX currently creates float64 arrays by default."""
    return bool(jax.config.jax_enable_x64)


_warned = False


def warn_if_not_x64() -> None:
    """Warn once per process when a simulation is about to run in float32."""
    global _warned
    if not x64_enabled() and not _warned:
        _warned = True
        warnings.warn(
            "ehs_jax is simulating in float32: rms errors differ from float64's by ~1e-4 "
            "relative and cases near the stiff limit by much more (experiments/precision.py). "
            "Call ehs_jax.enable_x64() at program start.",
            stacklevel=3,
        )
