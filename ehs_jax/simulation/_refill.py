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

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..numerics._erk import Tableau
from ._adaptive import _hold_after_end, saved_records
from ._fused import _problem, advance, lane_init, lane_metrics, refine
from ._monitored import _hermite
from ._solution import CaseMetrics

__all__ = ["run_queue"]

_AXIS = -1
"""The lanes' axis in the carried :class:`~._fused.Lane` leaves: the minor one, so that each of a lane's
state components is a contiguous row across the lanes (measured 11 % faster per iteration than the lanes
major, docs/history.md)."""


class _Saves(NamedTuple):
    """The saved points of the lanes' runs (outside the lanes: a lane's step never copies them)."""

    i: Array   # (L,) int32 each lane's next saved point
    ys: Array  # (L, n_save, N) its run's points so far


def _saves_start(ts: Array, saves: _Saves, takes: Array, y0: Array) -> _Saves:
    """Where takes (L,), the lane's saves restart with its new run's initial point y0 (L, N)."""
    first = ts[0] <= 0.0
    ys = saves.ys.at[:, 0].set(jnp.where((takes & first)[:, None], y0, saves.ys[:, 0]))
    return _Saves(jnp.where(takes, first.astype(jnp.int32), saves.i), ys)


def _save_points(ts: Array, lanes, saves: _Saves) -> _Saves:
    """The saved points that fall in each lane's last accepted step (t_a, t_b], interpolated on it.

    Cubic Hermite on the step's ends (the lanes' last two accepted points), as
    a single run saves.  Written batch-wide: a loop over the points due
    (usually none or one per step), each a row scatter, where a ``vmap`` of
    a per-lane loop would select the whole (L, n_save, N) buffer per pass.
    ``lanes`` has the lanes' axis last (:data:`_AXIS`).
    """
    n_save, L = ts.shape[0], saves.i.shape[0]
    rows_of = jnp.arange(L)
    (ta, tb), (ya, yb), (fa, fb) = lanes.tp, lanes.yp, lanes.fp  # (L,) and (N, L)

    def due(i):
        return (i < n_save) & (ts[jnp.minimum(i, n_save - 1)] <= lanes.t)

    def put(c):
        i, ys = c
        d = due(i)
        tk = ts[jnp.minimum(i, n_save - 1)]
        points = jax.vmap(_hermite, in_axes=(0, 0, 0, 1, 1, 1, 1))(tk, ta, tb, ya, yb, fa, fb)
        ys = ys.at[rows_of, jnp.where(d, i, n_save)].set(points, mode="drop")
        return i + d.astype(jnp.int32), ys

    return _Saves(*jax.lax.while_loop(lambda c: jnp.any(due(c[0])), put, (saves.i, saves.ys)))


def run_queue(bind_case: Callable, n_cases: int, lanes: int, num, tab: Tableau, *, save_ts: tuple = (),
              keep: tuple = ()) -> tuple[CaseMetrics, dict | None, Array]:
    """(CaseMetrics with leading axis n_cases, kept trajectories or None, loop counts) of the cases 0, 1, ...,
    n_cases - 1, queued in that order.

    The loop counts, int32 (3,), are the iterations of the loop, those that
    refined a peak and those that refilled a lane: the lanes' efficiency is
    the cases' steps over iterations x lanes.

    bind_case(i) -> (loop, s0): the closed loop bound to case i
    (a traced int32; gathered inside the loop) and its initial state.  lanes:
    how many runs advance at once (at most n_cases; with one lane per case
    nothing is refilled).  save_ts, keep: the saved times [s] and the record
    fields kept there ({field: (n_cases, n_save, ...)}; none when keep is
    empty); a lane's steps do not depend on them.
    """
    L = min(int(lanes), int(n_cases))
    saving = bool(keep)

    def start(i):
        loop, s0 = bind_case(i)
        return lane_init(_problem(loop, num, tab), s0), loop.V4_0

    idx = jnp.arange(L, dtype=jnp.int32)
    lanes0, V4_0 = jax.vmap(start, out_axes=(_AXIS, 0))(idx)
    counts0 = jnp.zeros(3, jnp.int32)
    dtype = lanes0.y.dtype
    ts = jnp.asarray(save_ts, dtype) if saving else None
    saves0 = None
    if saving:
        empty = _Saves(jnp.zeros(L, jnp.int32), jnp.zeros((L, ts.shape[0], lanes0.y.shape[0]), dtype))
        saves0 = _saves_start(ts, empty, jnp.ones(L, bool), jnp.moveaxis(lanes0.y, _AXIS, 0))

    # A lane's problem is rebuilt from its case index at every step (a gather of the case's inputs,
    # fused into the step) rather than carried: a carried bound loop is ~100 leaves per lane through
    # the while loop, and measured 43 % slower (docs/history.md).
    def problem_of(i, V4):
        loop, _ = bind_case(i)
        return _problem(loop._replace(V4_0=V4), num, tab)

    def on_lanes(f):
        """f(problem, lane) -> lane, over the lanes."""
        return jax.vmap(lambda i, v, lane: f(problem_of(i, v), lane), in_axes=(0, 0, _AXIS), out_axes=_AXIS)

    def step(idx_, V4_, lanes_, saves, counts):
        lanes_ = on_lanes(advance)(idx_, V4_, lanes_)
        # the peak refinement's right-hand side, only where a lane found a peak
        any_peak = jnp.any(lanes_.peak)
        lanes_ = jax.lax.cond(any_peak, lambda l: on_lanes(refine)(idx_, V4_, l), lambda l: l, lanes_)
        if saving:
            saves = _save_points(ts, lanes_, saves)
        return lanes_, saves, counts + jnp.stack([jnp.ones((), jnp.int32), any_peak.astype(jnp.int32),
                                                  jnp.zeros((), jnp.int32)])

    def metrics(idx_, V4_, lanes_):
        return jax.vmap(lambda i, v, lane: lane_metrics(problem_of(i, v), lane), in_axes=(0, 0, _AXIS))(idx_, V4_,
                                                                                                       lanes_)

    def held(lanes_, saves):
        """(L, n_save, N) each lane's saved points, the rows past its run's end holding its last state."""
        return jax.vmap(lambda ys, t, y: _hold_after_end(ts, ys, t, y), in_axes=(0, 0, _AXIS))(saves.ys, lanes_.t,
                                                                                              lanes_.y)

    def records(ys):
        """The kept record fields of every case from its saved points ys (n_cases, n_save, N)."""
        return jax.vmap(lambda i, y: saved_records(bind_case(i)[0], ts, y, keep))(
            jnp.arange(n_cases, dtype=jnp.int32), ys)

    if L == n_cases:
        # every case has its lane: a lockstep loop, the metrics once at its end
        lanes_, saves, counts = jax.lax.while_loop(lambda c: ~jnp.all(c[0].done), lambda c: step(idx, V4_0, *c),
                                                   (lanes0, saves0, counts0))
        return metrics(idx, V4_0, lanes_), (records(held(lanes_, saves)) if saving else None), counts

    out0 = jax.eval_shape(lambda: metrics(idx, V4_0, lanes0))
    out0 = jax.tree_util.tree_map(lambda s: jnp.zeros((n_cases,) + s.shape[1:], s.dtype), out0)
    ys_out0 = jnp.zeros((n_cases,) + saves0.ys.shape[1:], dtype) if saving else None
    carry0 = (lanes0, saves0, idx, V4_0, jnp.ones(L, bool), jnp.asarray(L, jnp.int32), out0, ys_out0, counts0)

    def refill(carry):
        lanes_, saves, idx_, V4_, active, next_i, out, ys_out, counts = carry
        ended = lanes_.done & active
        m = metrics(idx_, V4_, lanes_)
        where = jnp.where(ended, idx_, n_cases)  # out of range: dropped
        out = jax.tree_util.tree_map(lambda o, v: o.at[where].set(v, mode="drop"), out, m)
        if saving:
            ys_out = ys_out.at[where].set(held(lanes_, saves), mode="drop")
        pos = next_i + jnp.cumsum(ended.astype(jnp.int32)) - 1
        takes = ended & (pos < n_cases)
        new_idx = jnp.where(takes, pos, idx_).astype(jnp.int32)
        fresh, fresh_V4 = jax.vmap(start, out_axes=(_AXIS, 0))(new_idx)
        lanes_ = _where(takes, fresh, lanes_)
        V4_ = jnp.where(takes, fresh_V4, V4_)
        if saving:
            saves = _saves_start(ts, saves, takes, jnp.moveaxis(lanes_.y, _AXIS, 0))
        active = jnp.where(ended, takes, active)
        counts = counts + jnp.asarray([0, 0, 1], jnp.int32)
        return lanes_, saves, new_idx, V4_, active, next_i + jnp.sum(ended).astype(jnp.int32), out, ys_out, counts

    def body(carry):
        lanes_, saves, idx_, V4_, active, next_i, out, ys_out, counts = carry
        lanes_, saves, counts = step(idx_, V4_, lanes_, saves, counts)
        carry = (lanes_, saves, idx_, V4_, active, next_i, out, ys_out, counts)
        return jax.lax.cond(jnp.any(lanes_.done & active), refill, lambda c: c, carry)

    carry = jax.lax.while_loop(lambda c: jnp.any(c[4]), body, carry0)
    return carry[6], (records(carry[7]) if saving else None), carry[8]


def _where(mask, a, b):
    """a where mask (L,), else b, leaf by leaf (leaves with the lanes' axis L last)."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(mask, x, y), a, b)
