"""The fixed-step engine's step-size check: refuse a dt at which RK4 amplifies a stable mode of the loop."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax.flatten_util import ravel_pytree

from ..numerics._integrators import rk4_stability
from ._loop import Static, Traced, bind


def _linear_modes(static: Static, init_trajectory: bool, traced: Traced):
    """Eigen-inputs: the Jacobian at t = 0 of what RK4 integrates with step dt."""
    loop, s0 = bind(static, traced, init_trajectory)
    if loop.sampled:
        r = loop.r(0.0, s0.ed)
        u = loop.control(loop.measure(s0.x), s0.xi, s0.theta_hat, r)[0]
        return jax.jacfwd(lambda x: loop.plant_rhs(0.0, x, u))(s0.x)
    flat, unravel = ravel_pytree(s0)
    return jax.jacfwd(lambda f: ravel_pytree(loop.rhs(0.0, unravel(f))[0])[0])(flat)


_linear_modes_jit = jax.jit(_linear_modes, static_argnums=(0, 1))
# The check runs once per configuration, so its compile is all it costs. On CPU, XLA's classic
# emitters build it faster than its fusion emitters, with the same entries to the ulp
# (docs/history.md). The option is XLA's CPU one, so other backends compile with their defaults.
_linear_modes_cpu = jax.jit(_linear_modes, static_argnums=(0, 1),
                            compiler_options={"xla_cpu_use_fusion_emitters": False})


def check_rk4_stability(static: Static, init_trajectory: bool, traced: Traced) -> None:
    # the horizon and saving do not change the modes: share one compilation
    st_modes = dataclasses.replace(static, n_control=1, save_every=1)
    modes = _linear_modes_cpu if jax.default_backend() == "cpu" else _linear_modes_jit
    jac = np.asarray(modes(st_modes, init_trajectory, traced))
    if not np.all(np.isfinite(jac)):
        return  # an ill-posed start is reported per case by the run itself
    lam = np.linalg.eigvals(jac)
    stable = lam.real < 0
    growth = np.abs(rk4_stability(lam * static.dt))
    bad = stable & (growth > 1.0 + 1e-9)
    if np.any(bad):
        fastest = lam[bad][np.argmax(np.abs(lam[bad]))]
        limit = 2.78 / np.abs(fastest)
        raise ValueError(
            f"dt = {static.dt:g} s is too large for RK4: the closed loop has a stable mode at "
            f"lambda = {fastest:.4g} 1/s at t = 0 that RK4 amplifies (|R(lambda dt)| = "
            f"{growth[bad].max():.3g} > 1). Use dt below about {limit:.3g} s.")
