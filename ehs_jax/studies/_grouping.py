"""Ordering a batch by difficulty before it is chunked.

Under ``vmap`` an adaptive solve is a ``while_loop`` over the whole chunk: the
chunk takes as many steps as its slowest case, and every other case idles
through the rest.  Cases differ in stiffness by orders of magnitude (the
robust gains, the bulk modulus and the mass set the loop's fastest mode), so
chunks of random cases waste most of their lane-steps.  A :class:`Pilot`
counts each case's steps over a short initial stretch, and
:func:`~ehs_jax.run_batch` then chunks the cases in decreasing count: each
chunk holds cases of similar difficulty.  Results come back in the original
order.  Grouped chunks are also smaller (``Pilot.chunk_size``): a chunk of
similar cases loses little to lockstep, and the shorter lockstep repays
what a small chunk loses in per-step overhead (measurements in
docs/engine.md, "Chunking a grouped batch").
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

__all__ = ["Pilot"]


class Pilot(NamedTuple):
    """Group a batch's cases by their step counts over a short pilot run.

    fraction: the pilot's horizon as a fraction of the run's, in (0, 1].
    max_steps: the pilot's step budget per case; a case that uses it up
      counts as the hardest.
    chunk_size: the most cases per chunk once ordered, where the batch runs
      in lockstep (``run_batch``'s ``chunk_size`` still bounds it, and it is
      rounded up to a multiple of the device count).
    lanes: runs advanced at once per device where the batch runs on the
      fused engine (adaptive continuous control): each lane
      takes the next case of the hardest-first queue when its run ends.
    """

    fraction: float = 0.05
    max_steps: int = 4000
    chunk_size: int = 128
    lanes: int = 128

    def validate(self) -> Pilot:
        if not (isinstance(self.fraction, (int, float)) and 0 < self.fraction <= 1):
            raise ValueError(f"Pilot.fraction must lie in (0, 1], got {self.fraction!r}")
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"Pilot.max_steps must be a positive int, got {self.max_steps!r}")
        if not isinstance(self.chunk_size, int) or self.chunk_size < 1:
            raise ValueError(f"Pilot.chunk_size must be a positive int, got {self.chunk_size!r}")
        if not isinstance(self.lanes, int) or self.lanes < 1:
            raise ValueError(f"Pilot.lanes must be a positive int, got {self.lanes!r}")
        return self

    def static(self, static):
        """The pilot's static configuration: static over the pilot's horizon and budget, metrics only."""
        horizon = self.fraction * static.t_final
        solver = dataclasses.replace(static.solver, max_steps=self.max_steps)
        return dataclasses.replace(static, t_final=horizon, dt=horizon, solver=solver, keep=(), save_ts=(),
                                   checkpoint=False)

    @staticmethod
    def order(n_steps: np.ndarray, n_rejected: np.ndarray) -> np.ndarray:
        """(n,) permutation of the cases: hardest first (stable, so ties keep their order)."""
        return np.argsort(-(np.asarray(n_steps, np.int64) + np.asarray(n_rejected, np.int64)), kind="stable")
