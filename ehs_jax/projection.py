"""Smooth projection of the parameter estimates (Property 1 of the paper).

Each component is projected independently:

    pi(t) = t                                   on [theta_min, theta_max]
    pi(t) = theta_max + eps * S(( t - theta_max) / (2 eps))   above
    pi(t) = theta_min - eps * S((theta_min - t) / (2 eps))    below

with S(y) = 2 * integral_0^min(y,1) (1 - s(r)) dr and s the C^3 "smoothstep"
s(r) = 35 r^4 - 84 r^5 + 70 r^6 - 20 r^7.  Hence
  (a) pi is the identity on Omega_theta;
  (b) pi maps into [theta_min - eps, theta_max + eps] (S rises from 0 to 1);
  (c) pi' = 1 - s >= 0, so pi is nondecreasing;
  (d) pi is piecewise polynomial and C^4 (s has three vanishing derivatives
      at both ends), so every derivative is bounded.
The control law needs pi'' (u contains d^2 alpha2 / d theta_hat^2); gradient
tuning through the simulator needs pi''' -- C^4 covers both with margin.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

__all__ = ["smooth_projection", "projection_excess"]

Array = Any


def _excess(y: Array) -> Array:
    """S(y)/2 = integral_0^min(y,1) (1 - s(r)) dr for y >= 0; equals 1/2 for y >= 1."""
    y = jnp.clip(y, 0.0, 1.0)
    y4 = y ** 4
    return y - y4 * y * (7.0 - y * (14.0 - y * (10.0 - 2.5 * y)))


def projection_excess(y: Array) -> Array:
    """The profile S(y) in [0, 1] used beyond each bound (y >= 0 in units of 2 eps)."""
    return 2.0 * _excess(y)


def smooth_projection(theta_hat: Array, theta_min: Array, theta_max: Array, eps_theta: Array) -> Array:
    """Project theta_hat (..., 3) smoothly into [theta_min - eps, theta_max + eps].

    All arguments broadcast; units are those of theta.  Identity inside
    [theta_min, theta_max].
    """
    width = 2.0 * eps_theta
    above = theta_max + width * _excess((theta_hat - theta_max) / width)
    below = theta_min - width * _excess((theta_min - theta_hat) / width)
    inside = jnp.clip(theta_hat, theta_min, theta_max)
    out = jnp.where(theta_hat > theta_max, above, jnp.where(theta_hat < theta_min, below, inside))
    # keep Property 1 (b) exact under round-off (the clip is inactive where S < 1)
    return jnp.clip(out, theta_min - eps_theta, theta_max + eps_theta)
