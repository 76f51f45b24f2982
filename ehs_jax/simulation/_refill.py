"""Many runs on the fused engine in one loop, lanes refilled from a queue.

Under ``vmap`` a ``while_loop`` runs until its slowest lane ends, and cases
differ in cost by orders of magnitude, so a lockstep batch idles most of its
lanes.  Here a device advances ``lanes`` runs at once; when a run ends, its
metrics are scattered to its case's slot and the lane takes the next case of
the queue (its inputs gathered, its state initialized) inside the same
compiled loop.  Every lane stays busy until the queue is empty: the idle
time is the tail, where fewer cases than lanes are left.

A lane advances by exactly the steps its run would take alone (the step
depends on the lane's own state only), so a case's metrics do not depend on
its lane, its neighbours or the queue's order, up to XLA's freedom to
vectorize a batch differently from a single run (a last-bit difference can
flip a step acceptance; the metrics then agree to the solver's tolerance).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from ..numerics._erk import Tableau
from ._fused import _problem, advance, lane_init, lane_metrics, refine
from ._solution import CaseMetrics

__all__ = ["run_queue"]


def run_queue(bind_case: Callable, n_cases: int, lanes: int, num, tab: Tableau) -> tuple[CaseMetrics, jax.Array]:
    """(CaseMetrics with leading axis n_cases, loop counts) of the cases 0, 1, ..., n_cases - 1, queued in that order.

    The loop counts, int32 (3,), are the iterations of the loop, those that
    refined a peak and those that refilled a lane: the lanes' efficiency is
    the cases' steps over iterations x lanes.

    bind_case(i) -> (loop, s0): the bound closed loop and initial state of
    case i (a traced int32; gathered inside the loop).  lanes: how many runs
    advance at once (at most n_cases).
    """
    L = min(int(lanes), int(n_cases))

    def problem(i):
        loop, s0 = bind_case(i)
        return _problem(loop, s0, num, tab, ()), loop, s0

    def start(i):
        _, loop, s0 = problem(i)
        return lane_init(loop, s0, num, tab), loop.V4_0

    def step(i, lane):
        return advance(problem(i)[0], lane)

    def peak(i, lane):
        return refine(problem(i)[0], lane)

    def metrics(i, lane, V4_0):
        return lane_metrics(problem(i)[0], lane, V4_0)

    idx = jnp.arange(L, dtype=jnp.int32)
    lanes0, V4_0 = jax.vmap(start)(idx)
    out0 = jax.eval_shape(lambda: jax.vmap(metrics)(idx, lanes0, V4_0))
    out0 = jax.tree_util.tree_map(lambda s: jnp.zeros((n_cases,) + s.shape[1:], s.dtype), out0)
    carry0 = (lanes0, idx, V4_0, jnp.ones(L, bool), jnp.asarray(L, jnp.int32), out0, jnp.zeros(3, jnp.int32))

    def refill(carry):
        lanes_, idx_, V4_, active, next_i, out, counts = carry
        ended = lanes_.done & active
        m = jax.vmap(metrics)(idx_, lanes_, V4_)
        where = jnp.where(ended, idx_, n_cases)  # out of range: dropped
        out = jax.tree_util.tree_map(lambda o, v: o.at[where].set(v, mode="drop"), out, m)
        pos = next_i + jnp.cumsum(ended.astype(jnp.int32)) - 1
        takes = ended & (pos < n_cases)
        new_idx = jnp.where(takes, pos, idx_).astype(jnp.int32)
        fresh, fresh_V4 = jax.vmap(start)(new_idx)
        lanes_ = jax.tree_util.tree_map(lambda a, b: jnp.where(_bcast(takes, a), a, b), fresh, lanes_)
        V4_ = jnp.where(takes, fresh_V4, V4_)
        active = jnp.where(ended, takes, active)
        counts = counts + jnp.asarray([0, 0, 1], jnp.int32)
        return lanes_, new_idx, V4_, active, next_i + jnp.sum(ended).astype(jnp.int32), out, counts

    def body(carry):
        lanes_, idx_, V4_, active, next_i, out, counts = carry
        lanes_ = jax.vmap(step)(idx_, lanes_)
        # the peak refinement's right-hand side, only where a lane found a peak
        any_peak = jnp.any(lanes_.peak)
        lanes_ = jax.lax.cond(any_peak, lambda l: jax.vmap(peak)(idx_, l), lambda l: l, lanes_)
        counts = counts + jnp.stack([jnp.ones((), jnp.int32), any_peak.astype(jnp.int32), jnp.zeros((), jnp.int32)])
        carry = (lanes_, idx_, V4_, active, next_i, out, counts)
        return jax.lax.cond(jnp.any(lanes_.done & active), refill, lambda c: c, carry)

    carry = jax.lax.while_loop(lambda c: jnp.any(c[3]), body, carry0)
    return carry[5], carry[6]


def _bcast(mask, a):
    return jnp.reshape(mask, mask.shape + (1,) * (a.ndim - 1))
