"""The control laws: the :class:`Controller` protocol and its implementations.

Modules (private; the public names are re-exported by :mod:`ehs_jax`):

- ``_base``: the protocol (:class:`Controller`, :class:`LawOutput`);
- ``_arc``: the paper's ARC law and its family (:func:`arc_control`,
  :class:`ARCConfig`), with ``_projection`` (the smooth projection of
  Property 1) and ``_trajectory`` (the initialization filter of Lemma 4);
- ``_pid``: the industrial PID baseline;
- ``_laws``: :class:`ARCLaw` and :class:`PIDLaw`, the tunable-gain tables and
  the name table of :func:`resolve_controller`.
"""

from ._arc import AC, ARC, ARC_PRACTICAL, DRC, NOMINAL, ARCConfig, arc_control, lyapunov_V4
from ._base import Controller, LawOutput
from ._laws import ARC_TUNABLE, CONTROLLERS, PID_TUNABLE, ARCLaw, PIDLaw, resolve_controller
from ._pid import pid_control
from ._projection import projection_excess, smooth_projection
from ._trajectory import (filter_coefficients, filter_derivative, filter_matrix, initial_planning_error,
                          reference_with_filter)

__all__ = ["Controller", "LawOutput", "ARCLaw", "PIDLaw", "CONTROLLERS", "resolve_controller", "ARC_TUNABLE",
           "PID_TUNABLE", "ARCConfig", "ARC", "DRC", "AC", "NOMINAL", "ARC_PRACTICAL", "arc_control", "lyapunov_V4",
           "pid_control", "smooth_projection", "projection_excess", "filter_coefficients", "filter_matrix",
           "filter_derivative", "reference_with_filter", "initial_planning_error"]
