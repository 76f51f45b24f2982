"""Semi-public internals, for benchmarks, profilers and extensions (equinox's ``internal`` pattern).

``import ehs_jax.internal as eji``.  These names are documented and kept
stable within a minor version, but they expose the simulator's structure (the
static/traced split of a prepared batch, the bound closed loop) rather than a
user-level task; ``ehs_jax`` itself is the public surface.  Experiments import
from here, never from the private modules.

The objects a prepared batch is made of (:func:`ehs_jax.prepare_batch`
returns ``(static, init_trajectory, traced)``):

- ``Static``: the static configuration (hashable: it keys the compiled program);
- ``Traced``: the traced inputs shared by every case (gains, model, bounds, ...);
- ``Loop``: the closed loop bound to one configuration (:meth:`Loop.rhs`,
  :meth:`Loop.step`, :meth:`Loop.control`), and ``LoopState`` its state.
"""

from __future__ import annotations

from .studies._batch import batch_program, case_traced, run_case
from .params import with_fields
from .simulation._loop import Loop, LoopState, Static, Traced, bind

__all__ = ["Static", "Traced", "Loop", "LoopState", "bind_case", "run_case", "batch_program", "with_fields"]


def bind_case(static: Static, init_trajectory: bool, traced: Traced, case) -> tuple[Loop, LoopState]:
    """(closed loop, initial state) of one case of a prepared batch, as the batch binds it.

    ``case`` is one case of :class:`~ehs_jax.Cases` (no leading axis).
    """
    return bind(static, case_traced(static, traced, case), init_trajectory)
