"""Numerics: the integration engines as strategy objects, RK4, float64 and a vectorizable sin/cos.

Modules (private; the public names are re-exported by :mod:`ehs_jax`):

- ``_solvers``: :class:`Adaptive` (diffrax under PI step-size control) and
  :class:`FixedStep` (RK4), and :func:`resolve_solver`;
- ``_integrators``: the classical RK4 step and its stability function;
- ``_precision``: :func:`enable_x64`;
- ``_fastmath``: :func:`sincos`, sin and cos that vectorize on CPU.
"""

from ._fastmath import sincos
from ._integrators import STAGES, rk4_stability, rk4_step
from ._precision import enable_x64, x64_enabled
from ._solvers import (ADJOINTS, DEFAULT_ATOL, DEFAULT_DT0, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER, SOLVERS,
                       Adaptive, FixedStep, resolve_solver)

__all__ = ["Adaptive", "FixedStep", "resolve_solver", "SOLVERS", "DEFAULT_SOLVER", "DEFAULT_RTOL", "DEFAULT_ATOL",
           "DEFAULT_MAX_STEPS", "DEFAULT_DT0", "ADJOINTS", "STAGES", "rk4_step", "rk4_stability", "enable_x64",
           "x64_enabled", "sincos"]
