"""The industrial baseline: a PID position controller with velocity feedforward."""

from __future__ import annotations


from jax import Array
from jax.typing import ArrayLike
from ..params import PIDGains

__all__ = ["pid_control"]


def pid_control(x: ArrayLike, xi: ArrayLike, r: ArrayLike, g: PIDGains) -> Array:
    """u [A] = -(kp e + ki xi + kd e') + kff x_Ld'.

    Args:
      x: (4,) measured state; only x_L and v are used.
      xi: integral of e = x_L - x_Ld [m s].
      r: (5,) reference x_Ld and derivatives (only x_Ld, x_Ld' used).
      g: PID gains.
    """
    e, e_dot = x[0] - r[0], x[1] - r[1]
    return -(g.kp * e + g.ki * xi + g.kd * e_dot) + g.kff * r[1]
