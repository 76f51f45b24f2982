"""Gradient-based gain tuning against batches of uncertain plants.

:func:`tune` runs optax gradient descent on the closed-loop loss of
:class:`TuneLoss` over fresh mini-batches of uncertain cases (one batch per
step, drawn from a key stream), with the gradient taken through the whole
simulation by forward mode (``jvp`` over the ~15 tuning parameters) or by
checkpointed reverse mode.

Parameterization (:class:`GainSpace`): in SI the balanced ARC gains span some
40 decades (w3 ~ 1e-16, gamma3 ~ 1e22), so each positive gain g is tuned as
p = log(g / scale) around a scale of its own magnitude; a gain whose initial
value may be 0 (k_I, the PID's k_d) is tuned linearly, g = scale * p, and
projected onto p >= 0 after each step.

Stiffness: gains that make the loop too stiff for dt diverge (design notes
§3).  A step whose batch diverges or whose loss or gradient is not finite is
rejected and retried from the last accepted point with half the step (a
backtracking line search along the optimizer's update; after an accepted
step the scale doubles back toward 1), so the tuned gains are always ones
that ran.

Modules: ``_space`` (the tuning benchmark's cases and :class:`GainSpace`),
``_loss`` (:class:`TuneLoss`, :class:`PeakScreen`), ``_program`` (the
compiled :class:`LossProgram` and its gradient), ``_train`` (:func:`tune`,
checkpoints), ``_validation`` (held-out checks: :func:`back_off`,
:func:`select_validated`), ``_gains_io`` (gains JSON).
"""

from ._gains_io import gains_from_dict, gains_to_dict, load_gains, save_gains
from ._loss import PeakScreen, TuneLoss
from ._program import (
           GRADIENT_MODES,
           REVERSE_FROM_CASES,
           LossProgram,
           SmoothedGradient,
           loss_program,
           resolve_gradient,
           smoothing_directions,
)
from ._space import TUNING, GainSpace, gain_space, tuning_cases
from ._train import TuneResult, tune
from ._validation import Validation, back_off, heldout_summary, select_validated

__all__ = ["GainSpace", "gain_space", "GRADIENT_MODES", "REVERSE_FROM_CASES", "LossProgram", "loss_program",
           "SmoothedGradient", "smoothing_directions", "resolve_gradient", "Validation", "back_off", "select_validated",
           "TuneLoss", "PeakScreen", "TuneResult",
           "tune", "tuning_cases", "TUNING", "gains_to_dict", "gains_from_dict", "save_gains", "load_gains",
           "heldout_summary"]
