"""The fixed-step engine: classical RK4 at dt, one :meth:`Loop.step` per control update."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from .. import _tree
from ..plant import PRESSURE_LIMIT_FRACTION
from ._loop import Loop, LoopState, Record, all_finite
from ._metrics import Totals, accumulate, from_totals
from ._scan import segment_length, segmented_scan
from ._solution import CaseMetrics, Status


def record_zeros(nx: int, dtype) -> Record:
    """A :class:`Record` of zeros for an (nx,) plant state."""
    scalar, three = jnp.zeros((), dtype), jnp.zeros(3, dtype)
    return Record(jnp.zeros(nx, dtype), scalar, scalar, scalar, scalar, scalar, three, three, scalar, scalar, scalar)


def run_fixed_step(loop: Loop, s0: LoopState) -> tuple[CaseMetrics, dict[str, Array] | None]:
    """(CaseMetrics, {field: (n_save + 1, ...)} of static.keep, or None when keep is empty) of one RK4 run.

    s0 carries the batch/tangent structure of the traced inputs (``_tree.anchored_zeros``).
    A step that leaves the state non-finite, takes |x_L - x_Ld| past the
    threshold or empties a chamber is DIVERGED and the state stays where it was.
    """
    static, traced = loop.static, loop.traced
    n_steps = static.n_control
    dtype = traced.x0.dtype

    def guarded(carry, k):
        s, status, t_end, acc = carry
        s_new, rec = loop.step(s, k)
        live = k < n_steps
        emptied = live & loop.chamber_empty(s_new.x)
        diverged = live & (~all_finite(s_new) | (jnp.abs(rec.e) > traced.e_max) | emptied)
        advance = live & ((status & Status.DIVERGED) == 0) & ~diverged
        s_next = jax.tree_util.tree_map(lambda a, b: jnp.where(advance, a, b), s_new, s)
        hit_pressure = loop.force_ratio(s_next.x) >= PRESSURE_LIMIT_FRACTION
        flags = (jnp.where(diverged, int(Status.DIVERGED), 0) | jnp.where(hit_pressure, int(Status.PRESSURE_LIMIT), 0)
                 | jnp.where(emptied & ((status & Status.DIVERGED) == 0), int(Status.CHAMBER_EMPTY), 0))
        t = jnp.asarray(k, dtype) * loop.control_dt
        updated = accumulate(acc, rec, t, loop)
        acc = jax.tree_util.tree_map(lambda a, b: jnp.where(k <= n_steps, a, b), updated, acc)
        t_end = jnp.where(advance, t + loop.control_dt, t_end)
        return (s_next, status | flags.astype(jnp.int32), t_end, acc), rec

    zero_rec = record_zeros(traced.x0.shape[0], dtype)
    kept_zero = _tree.anchored_zeros({f: getattr(zero_rec, f) for f in static.keep}, traced)
    zero = jnp.zeros((), dtype)
    # anchored: every carry starts with the batch/tangent structure it ends with (see _tree.anchor)
    status0, t0, acc0 = _tree.anchored_zeros((jnp.zeros((), jnp.int32), zero, Totals(*(zero for _ in Totals._fields))),
                                             traced)
    every = static.save_every if static.keep else segment_length(n_steps)
    (_, status, t_end, acc), kept = segmented_scan(guarded, (s0, status0, t0, acc0), n_updates=n_steps, every=every,
                                                   kept0=lambda carry: kept_zero, checkpoint=static.checkpoint)
    metrics = from_totals(acc, law=static.law, status=status, t_end=t_end,
                          n_steps=jnp.round(t_end / static.dt).astype(jnp.int32), V4_0=loop.V4_0)
    return metrics, (kept if static.keep else None)
