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

    bind_case(i) -> (loop, s0): the closed loop bound to case i
    (a traced int32; gathered inside the loop) and its initial state.  lanes:
    how many runs advance at once (at most n_cases; with one lane per case
    nothing is refilled).
    """
    L = min(int(lanes), int(n_cases))

    def start(i):
        loop, s0 = bind_case(i)
        return lane_init(_problem(loop, num, tab), s0), loop.V4_0

    idx = jnp.arange(L, dtype=jnp.int32)
    lanes0, V4_0 = jax.vmap(start)(idx)
    counts0 = jnp.zeros(3, jnp.int32)

    # A lane's problem is rebuilt from its case index at every step (a gather of the case's inputs,
    # fused into the step) rather than carried: a carried bound loop is ~100 leaves per lane through
    # the while loop, and measured 43 % slower (docs/history.md).
    def problem_of(i, V4):
        loop, _ = bind_case(i)
        return _problem(loop._replace(V4_0=V4), num, tab)

    def step(idx_, V4_, lanes_, counts):
        lanes_ = jax.vmap(lambda i, v, lane: advance(problem_of(i, v), lane))(idx_, V4_, lanes_)
        # the peak refinement's right-hand side, only where a lane found a peak
        any_peak = jnp.any(lanes_.peak)
        lanes_ = jax.lax.cond(any_peak, lambda l: jax.vmap(lambda i, v, lane: refine(problem_of(i, v), lane))(idx_, V4_, l),
                              lambda l: l, lanes_)
        return lanes_, counts + jnp.stack([jnp.ones((), jnp.int32), any_peak.astype(jnp.int32), jnp.zeros((), jnp.int32)])

    def metrics(idx_, V4_, lanes_):
        return jax.vmap(lambda i, v, lane: lane_metrics(problem_of(i, v), lane))(idx_, V4_, lanes_)

    if L == n_cases:
        # every case has its lane: a lockstep loop, the metrics once at its end
        lanes_, counts = jax.lax.while_loop(lambda c: ~jnp.all(c[0].done), lambda c: step(idx, V4_0, *c),
                                           (lanes0, counts0))
        return metrics(idx, V4_0, lanes_), counts

    out0 = jax.eval_shape(lambda: metrics(idx, V4_0, lanes0))
    out0 = jax.tree_util.tree_map(lambda s: jnp.zeros((n_cases,) + s.shape[1:], s.dtype), out0)
    carry0 = (lanes0, idx, V4_0, jnp.ones(L, bool), jnp.asarray(L, jnp.int32), out0, counts0)

    def refill(carry):
        lanes_, idx_, V4_, active, next_i, out, counts = carry
        ended = lanes_.done & active
        m = metrics(idx_, V4_, lanes_)
        where = jnp.where(ended, idx_, n_cases)  # out of range: dropped
        out = jax.tree_util.tree_map(lambda o, v: o.at[where].set(v, mode="drop"), out, m)
        pos = next_i + jnp.cumsum(ended.astype(jnp.int32)) - 1
        takes = ended & (pos < n_cases)
        new_idx = jnp.where(takes, pos, idx_).astype(jnp.int32)
        fresh, fresh_V4 = jax.vmap(start)(new_idx)
        lanes_, V4_ = _where(takes, (fresh, fresh_V4), (lanes_, V4_))
        active = jnp.where(ended, takes, active)
        counts = counts + jnp.asarray([0, 0, 1], jnp.int32)
        return lanes_, new_idx, V4_, active, next_i + jnp.sum(ended).astype(jnp.int32), out, counts

    def body(carry):
        lanes_, idx_, V4_, active, next_i, out, counts = carry
        lanes_, counts = step(idx_, V4_, lanes_, counts)
        carry = (lanes_, idx_, V4_, active, next_i, out, counts)
        return jax.lax.cond(jnp.any(lanes_.done & active), refill, lambda c: c, carry)

    carry = jax.lax.while_loop(lambda c: jnp.any(c[3]), body, carry0)
    return carry[5], carry[6]


def _where(mask, a, b):
    """a where mask (L,), else b, leaf by leaf (leaves with leading axis L)."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(jnp.reshape(mask, mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)
