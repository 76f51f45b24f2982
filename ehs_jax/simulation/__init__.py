"""Closed-loop simulation of one case: the loop, its engines, its validation and its results.

Modules (private; the public names are re-exported by :mod:`ehs_jax`):

- ``_loop``: the closed loop bound to one configuration (:class:`Static`,
  :class:`Traced`, :class:`Loop`, :class:`LoopState`);
- ``_problem``: the inputs of :func:`simulate` validated and split into static
  and traced parts;
- ``_rk4``, ``_adaptive`` (with its solver wrapper ``_monitored``): the
  fixed-step and the error-controlled engines, over ``_scan``'s segmented
  scan for runs with a control period;
- ``_metrics``: :class:`CaseMetrics` from a run's totals, one definition for
  every engine;
- ``_stability``: the fixed-step engine's step-size check;
- ``_solution``: :class:`Status`, :class:`CaseMetrics`, :class:`Solution`;
- ``_simulate``: :func:`simulate`; ``_ode``: :func:`closed_loop_ode`.
"""

from ._adaptive import STATE_SCALES
from ._loop import EMPTY_FRACTION, PLANTS, LoopState
from ._metrics import rms
from ._ode import ClosedLoopODE, closed_loop_ode
from ._simulate import simulate
from ._solution import CaseMetrics, Solution, Status, diverged, failed

__all__ = ["simulate", "rms", "closed_loop_ode", "ClosedLoopODE", "Solution", "CaseMetrics", "Status", "LoopState",
           "diverged", "failed", "STATE_SCALES", "PLANTS", "EMPTY_FRACTION"]
