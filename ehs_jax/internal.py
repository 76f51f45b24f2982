"""Semi-public internals, for benchmarks, profilers and extensions (equinox's ``internal`` pattern).

``import ehs_jax.internal as eji``.  These names are documented and kept
stable within a minor version, but they expose the simulator's structure (the
static/traced split of a prepared batch, the bound closed loop) rather than a
user-level task; ``ehs_jax`` itself is the public surface.  Experiments import
from here, never from the private modules.

The objects a prepared batch is made of (:func:`ehs_jax.prepare_batch`
returns ``(static, init, traced)``):

- ``Static``: the static configuration (hashable: it keys the compiled program);
- ``Traced``: the traced inputs shared by every case (gains, model, bounds, ...);
- ``Loop``: the closed loop bound to one configuration (:meth:`Loop.rhs`,
  :meth:`Loop.step`, :meth:`Loop.control`), and ``LoopState`` its state.
"""

from __future__ import annotations

from .batch import _batch_jit, _case_dyn, _run_case
from .loop import LoopState, _bind, _Dyn, _Loop, _Static, _with_fields

__all__ = ["Static", "Traced", "Loop", "LoopState", "bind_case", "run_case", "batch_program", "with_fields"]

Static = _Static
Traced = _Dyn
Loop = _Loop

batch_program = _batch_jit
"""The jitted batch program, ``batch_program(static, init, mesh, traced, cases) -> (CaseMetrics, kept)``
(static in its first three arguments): ``batch_program.lower(...).compile()`` gives its XLA executable."""


def bind_case(static: Static, init: bool, traced: Traced, case) -> tuple[Loop, LoopState]:
    """(closed loop, initial state) of one case of a prepared batch, as the batch binds it.

    ``case`` is one case of :class:`~ehs_jax.Cases` (no leading axis).
    """
    return _bind(static, _case_dyn(static, traced, case), init)


def run_case(static: Static, init: bool, traced: Traced, case):
    """(CaseMetrics, kept record or None) of one case of a prepared batch: what every batched path vmaps."""
    return _run_case(static, init, traced, case)


def with_fields(params, **changes):
    """A copy of a parameter pytree with some leaves replaced, without re-validation (for traced values)."""
    return _with_fields(params, **changes)
