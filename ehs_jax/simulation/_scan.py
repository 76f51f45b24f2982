"""The segmented scan over control updates that the fixed-step and sampled-data engines share.

A run of n updates is scanned as n // S + 1 segments of S updates: the
record of each segment's first update is kept, so saving every S-th update
costs no memory for the others, and checkpointing both levels keeps reverse
mode at O(sqrt(n)) states when nothing is saved (S ~ sqrt(n)).  The last
segment carries the update k = n, the record at t_final; the S - 1 updates
past it are idle by the step's own guard (``k < n``).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np


def segment_length(n: int) -> int:
    """The largest divisor of n not above sqrt(n): segments for sqrt(n)-memory checkpointing."""
    root = int(np.ceil(np.sqrt(n)))
    return max(d for d in range(1, root + 1) if n % d == 0)


def segmented_scan(step: Callable, carry0, *, n_updates: int, every: int, kept0: Callable, checkpoint: bool):
    """(final carry, {field: (n_updates // every + 1, ...)}) of ``step(carry, k) -> (carry, record)``.

    every: the segment length S (the save interval, in updates), dividing n_updates.
    kept0(carry) -> {field: zeros}: the kept fields of a record, as zeros (an empty dict keeps none).
    checkpoint: rematerialize each step and each segment in reverse mode.
    """
    if checkpoint:
        step = jax.checkpoint(step)

    def segment(carry, kc):
        def inner(c, j):
            state, kept = c
            state, rec = step(state, kc * every + j)
            kept = {f: jnp.where(j == 0, getattr(rec, f), old) for f, old in kept.items()}
            return (state, kept), None

        (carry, kept), _ = jax.lax.scan(inner, (carry, kept0(carry)), jnp.arange(every))
        return carry, kept

    if checkpoint:
        segment = jax.checkpoint(segment)
    return jax.lax.scan(segment, carry0, jnp.arange(n_updates // every + 1))
