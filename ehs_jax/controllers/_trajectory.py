"""Trajectory initialization, eq. (52)-(53).

The controller tracks x1d(t), the output of the 4th-order filter (52)

    x1d'''' + beta1 x1d''' + ... + beta4 x1d = x_Ld'''' + beta1 x_Ld''' + ... + beta4 x_Ld,

with G_d(s) = (s + p)^4.  The filter is carried as the planning error
e_d = x1d - x_Ld and its derivatives, (4,), whose dynamics are autonomous:
e_d'''' = -(beta1 e_d''' + beta2 e_d'' + beta3 e_d' + beta4 e_d).  Lemma 4
chooses e_d(0) so that e1(0) = z2(0) = z3(0) = z4(0) = 0, hence V4(0) = 0.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ..params import Bounds, PlantParams
from ..plant import friction, load_flow
from ._projection import smooth_projection

__all__ = ["filter_coefficients", "filter_matrix", "filter_derivative", "reference_with_filter",
           "initial_planning_error"]


def filter_coefficients(pole: ArrayLike) -> Array:
    """(beta1, beta2, beta3, beta4) of G_d(s) = (s + pole)^4, pole in rad/s."""
    return jnp.stack([4.0 * pole, 6.0 * pole**2, 4.0 * pole**3, pole**4])


def filter_matrix(pole: ArrayLike) -> Array:
    """(4, 4) companion matrix M with e_d' = M e_d."""
    beta = filter_coefficients(pole)
    top = jnp.eye(4, k=1, dtype=beta.dtype)[:3]
    return jnp.concatenate([top, -beta[::-1][None]], axis=0)


def filter_derivative(ed: ArrayLike, pole: ArrayLike) -> Array:
    """d/dt of the planning-error state e_d (4,)."""
    beta = filter_coefficients(pole)
    e4 = -(beta[0] * ed[3] + beta[1] * ed[2] + beta[2] * ed[1] + beta[3] * ed[0])
    return jnp.concatenate([ed[1:], e4[None]])


def reference_with_filter(ref_t: ArrayLike, ed: ArrayLike, pole: ArrayLike) -> Array:
    """r = (x1d, ..., x1d'''') (5,) from x_Ld derivatives ref_t (5,) and e_d (4,)."""
    e4 = filter_derivative(ed, pole)[3]
    return ref_t + jnp.concatenate([ed, e4[None]])


def initial_planning_error(x0: ArrayLike, theta_hat0: ArrayLike, ref0: ArrayLike, p_model: PlantParams, b: Bounds) -> Array:
    """e_d(0) (4,) of Lemma 4, eq. (53), with the design notes' reading.

    x1d(0) = x1(0), x1d'(0) = x2(0), x1d''(0) = x2_hat'(0),
    x1d'''(0) = theta1_pi(0) [A x3_hat'(0) - (b + dF_fc/dx2(0)) x2_hat'(0)],
    where x2_hat', x3_hat' are the calculable derivatives (9) at theta_hat_pi(0)
    and F_fc is the controller's smooth friction model.
    """
    p = p_model
    x1, x2, x3, x4 = x0[0], x0[1], x0[2], x0[3]
    thp = smooth_projection(theta_hat0, b.theta_min, b.theta_max, b.eps_theta)
    F, dF = jax.value_and_grad(lambda v: friction(v, p, "tanh"))(x2)
    x2_dot = thp[0] * (p.A * x3 - p.b * x2 - F) + thp[1]
    x3_dot = thp[2] * (-p.A * x2 - p.Ctm * x3 + load_flow(x3, x4, p))
    x1d_3 = thp[0] * (p.A * x3_dot - (p.b + dF) * x2_dot)
    return jnp.stack([x1, x2, x2_dot, x1d_3]) - ref0[:4]
