"""Disturbance accelerations d(t, x) [m/s^2] as pytrees.

The simulator accepts any callable ``d(t, x) -> scalar``; these pytree forms
keep their numbers traceable, so a batch of random disturbances is one
``vmap``.  In the paper's terms the true parameter theta2 is the nominal part
d_n and d~ = d - d_n must satisfy |d~| <= delta_d (Assumption 1).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .numerics._fastmath import sin

__all__ = ["ConstantDisturbance", "SinusoidalDisturbance", "MultisineDisturbance"]


class ConstantDisturbance(NamedTuple):
    """d = value [m/s^2]."""

    value: ArrayLike = 0.0

    def __call__(self, t: ArrayLike, x: ArrayLike) -> Array:
        return self.value + 0.0 * t


class SinusoidalDisturbance(NamedTuple):
    """d = offset + amplitude sin(omega t + phase); offset is d_n, |d~| <= |amplitude|."""

    offset: ArrayLike = 0.0
    amplitude: ArrayLike = 0.0
    omega: ArrayLike = 7.0
    phase: ArrayLike = 0.0

    def __call__(self, t: ArrayLike, x: ArrayLike) -> Array:
        return self.offset + self.amplitude * sin(self.omega * t + self.phase)


class MultisineDisturbance(NamedTuple):
    """d = offset + sum_k amplitude_k sin(omega_k t + phase_k) [m/s^2].

    offset is d_n (the paper's theta2); |d~| <= sum_k |amplitude_k|.  With one
    nonzero tone this is a sinusoid, with none a constant, and with many tones
    of random phase spread over a band it is band-limited noise (a random-phase
    multisine: smooth, deterministic given its numbers, and differentiable).

    Fields: offset (), amplitude (K,), omega (K,) [rad/s], phase (K,) [rad].
    """

    offset: ArrayLike
    amplitude: ArrayLike
    omega: ArrayLike
    phase: ArrayLike

    def __call__(self, t: ArrayLike, x: ArrayLike) -> Array:
        return self.offset + jnp.sum(self.amplitude * sin(self.omega * t + self.phase), axis=-1)

    @property
    def bound(self) -> Array:
        """sum_k |amplitude_k|, the bound on |d - offset|."""
        return jnp.sum(jnp.abs(self.amplitude), axis=-1)
