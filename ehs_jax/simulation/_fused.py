"""The continuous-control loop on a fused error-controlled step: one loop iteration, one Runge-Kutta step.

The engine of every adaptive continuous-control run that is not
differentiated in reverse mode (plain runs, ``jvp``/``jacfwd``; reverse mode
keeps ``diffeqsolve``'s checkpointed adjoint, :mod:`._adaptive`).  A run is a
:class:`Lane`, advanced by :func:`advance` (the stages, the error norm, the PI
update, the metrics and the status checks, straight-line code) and
:func:`refine` (the peak refinement of max |u|).  Runs advance as lanes
(:mod:`._refill`): a batch advances many at once and refills a lane whose
case has ended with the next case of a queue; a single run is a batch of one
lane, so a case's steps are the same code wherever it runs.

What a step does is what the ``diffeqsolve`` engine does, with the same
tableau (diffrax's), error norm and PI rule (:mod:`ehs_jax.numerics._erk`):

* the late window [t_settle, t_final] opens at a step boundary (a step that
  would straddle t_settle ends there); whether a step is late is decided at
  its start, so the e^2 quadrature channel's indicator is constant on every
  step;
* the maxima are taken at the accepted steps' ends, max |u| also at the top
  of each local peak that could raise it (the vertex of the parabola
  through the last three ends, on the cubic Hermite interpolant: one more
  right-hand side where such a peak is found; see
  :data:`~ehs_jax.simulation._monitored.REFINE_ABOVE`);
* an accepted step ends the run when the loop diverged (|e| beyond the
  threshold, a plant state beyond any physical range, an emptied chamber),
  when it ran away (:attr:`Status.RUNAWAY`: a current beyond
  :data:`RUNAWAY_CURRENT`, beyond any valve), at t_final, or when the step
  budget is spent (MAX_STEPS).

Saved points are interpolated on the accepted steps (cubic Hermite), so a
run's steps, hence its metrics, do not depend on what it saves.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..numerics._erk import PIState, Tableau, erk_step, pi_init, pi_update
from ..plant import PRESSURE_LIMIT_FRACTION
from ._adaptive import _ABS_U, _E2, _ESCAPE, _NQ, _V4, _closed_loop, _loop_rhs, _Maxima, _metrics, _scales, integrands
from ._loop import flatten_state
from ._monitored import _hermite, _vertex, _worth_refining
from ._solution import CaseMetrics, Status

__all__ = ["RUNAWAY_CURRENT", "Lane", "lane_init", "advance", "refine", "lane_metrics"]

RUNAWAY_CURRENT = 1.0
"""A current [A] beyond any physical servovalve (33x the benchmark valve's
rated 30 mA; the controllers' largest on the benchmarks is ~0.07 A).  A run
that applies more has left the valve model's validity, and it stops there
(:attr:`Status.RUNAWAY`).  It happens where the actuator runs into its force
limit: the law divides by the flow gain sqrt(P_s - |P_L|), which vanishes
there (up to 8e9 A commanded), and the solver would spend its step budget on
the approach."""


class Lane(NamedTuple):
    """One run on the fused engine (every leaf gains a leading axis in a batch)."""

    t: Array          # () time of the last accepted step's end [s]
    y: Array          # (N,) loop state and quadrature channels there
    f: Array          # (N,) d/dt there (FSAL), its e^2 channel for this step's window
    e: Array          # () tracking error there [m]
    h: Array          # () next trial step [s]
    pi: PIState
    best: _Maxima     # maxima so far
    tp: Array         # (2,) the last two accepted points, for the peak refinement
    yp: Array         # (2, N)
    fp: Array         # (2, N)
    vp: Array         # (2,) |u| there
    n_steps: Array    # int32 accepted
    n_rejected: Array  # int32
    status: Array     # int32 Status bits
    done: Array       # bool: the run has ended
    top: Array        # () the time of a peak found by the last step's advance (refine evaluates it)
    y_top: Array      # (N,) the interpolated state there
    peak: Array       # bool: refine has a peak to evaluate


class _Problem(NamedTuple):
    """What a step needs beyond the lane: the bound loop and its numerics (closed over, not carried)."""

    loop: object
    tab: Tableau
    num: object
    atol: Array   # (N,) absolute tolerance by component
    n: int        # loop state size (the error norm's components)
    nx: int
    scales: Array


def _problem(loop, num, tab: Tableau) -> _Problem:
    """What :func:`advance` needs of a bound loop (a batch builds one per lane)."""
    nx, dtype = loop.static.nx, loop.traced.x0.dtype
    scales = _scales(loop)
    atol = num.atol * jnp.concatenate([scales, jnp.ones(_NQ, dtype)])
    return _Problem(loop, tab, num, atol, scales.shape[0], nx, scales)


def _field(pr: _Problem):
    """f(t, y) -> (dy, record) with the quadrature channels (y: (N,)), where one evaluation is all a step needs."""
    static, traced = pr.loop.static, pr.loop.traced
    return lambda t, y: _closed_loop(static, t, y, traced)


# what the channels' integrands read of a stage's record (the rest is not carried out of the stages)
_UNUSED = dict(e1=None, x_ref=None, theta_hat=None, z=None, u_a=None, u_s=None)


def _state_field(pr: _Problem):
    """f(t, y) -> (d(loop state)/dt, the record's fields the channels read), on the loop state alone."""
    static, traced = pr.loop.static, pr.loop.traced

    def f(t, y):
        ds, rec = _loop_rhs(static, t, y, traced)
        return ds, rec._replace(**_UNUSED)

    return f


def _stages(pr: _Problem, late: Array, t: Array, x: Array, dx: Array, h: Array):
    """A step's stages on the loop state x (n,) from (t, x) with dx = d/dt there.

    Returns (x1, its error estimate, dx at (t + h, x1), the channels'
    integrands at stages 2..s (s - 1, _NQ), e and u at (t + h, x1)).  The
    integrands are computed after the stages, from the stages' records:
    computed inside each stage (as the ``diffeqsolve`` engine's vector field
    does), XLA:CPU fuses the law into every channel's computation again, and
    a lane-step costs 1.3x (unrolled) to 1.7x (scan) as much (docs/history.md).
    """
    loop, late = pr.loop, late.astype(x.dtype)
    x1, x_err, dx1, recs = erk_step(_state_field(pr), pr.tab, t, x, dx, h, stages=pr.num.stages, stage_aux=True)
    g = jax.vmap(lambda r: integrands(loop, r, late))(recs)
    return x1, x_err, dx1, g, recs.e[-1], recs.u[-1]


def _monitor(pr: _Problem, t, y, f) -> tuple[_Maxima, _Maxima]:
    loop = pr.loop
    x = loop.to_physical(y[:pr.nx])
    e = x[0] - loop.ref(t)[0]
    values = _Maxima(jnp.abs(e), f[pr.n + _ABS_U], loop.bound_ratio(t, f[pr.n + _V4]), loop.force_ratio(x))
    on = jnp.asarray(True)
    return values, _Maxima(t >= loop.traced.t_settle, on, on, on)


def _count(best: _Maxima, values: _Maxima, active: _Maxima) -> _Maxima:
    return jax.tree_util.tree_map(lambda b, v, a: jnp.where(a, jnp.maximum(b, v), b), best, values, active)


def _select(pred, a, b):
    """a where pred (a scalar bool of this lane), else b, leaf by leaf."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def lane_init(pr: _Problem, s0) -> Lane:
    """The lane of a run from its problem and initial loop state (one right-hand side)."""
    loop, num = pr.loop, pr.num
    dtype = pr.atol.dtype
    y0 = jnp.concatenate([flatten_state(s0), jnp.zeros(_NQ, dtype)])
    t0 = jnp.zeros((), dtype)
    f0, rec0 = _field(pr)(t0, y0)
    values, active = _monitor(pr, t0, y0, f0)
    best = jax.tree_util.tree_map(lambda v, a: jnp.where(a, v, jnp.zeros_like(v)), values, active)
    pair = lambda a: jnp.stack([a, a])  # noqa: E731
    zero_i = jnp.zeros((), jnp.int32)
    h0 = jnp.minimum(jnp.asarray(num.dt0, dtype), float(loop.static.t_final))
    return Lane(t0, y0, f0, rec0.e, h0, pi_init(dtype), best, pair(t0), pair(y0), pair(f0), pair(values.max_u),
                zero_i, zero_i, zero_i, jnp.zeros((), bool), t0, y0, jnp.zeros((), bool))


def advance(pr: _Problem, lane: Lane) -> Lane:
    """One trial step of a lane that has not ended (an ended lane comes back unchanged).

    Sets ``lane.peak`` where the accepted step's start is a local peak of
    |u| whose top :func:`refine` is to evaluate.
    """
    loop, num, traced = pr.loop, pr.num, pr.loop.traced
    n, nx = pr.n, pr.nx
    t, y = lane.t, lane.y
    t_final = float(loop.static.t_final)
    late = t >= traced.t_settle
    t1 = t + lane.h
    t1 = jnp.where(late, t1, jnp.minimum(t1, traced.t_settle))  # the window opens at a step end
    # diffrax's clip to the end: a step ending within 1e-10 s of it ends there (no sliver of a last step)
    t1 = jnp.where(t1 > t_final - (1e-10 if t.dtype == jnp.float64 else 1e-6), t_final, t1)
    h = t1 - t
    # the first stage's e^2 channel belongs to this step's window (the FSAL value, to the last step's)
    g0 = lane.f[n:].at[_E2].set(jnp.where(late, lane.e ** 2, 0.0))
    x1, x_err, dx1, g, e1, u1 = _stages(pr, late, t, y[:n], lane.f[:n], h)
    # the channels by the same weights as the loop state
    q1 = y[n:] + h * jnp.tensordot(jnp.asarray(pr.tab.b, y.dtype), jnp.concatenate([g0[None], g]), axes=1)
    y1, f1 = jnp.concatenate([x1, q1]), jnp.concatenate([dx1, g[-1]])
    # diffrax's error scale (a NaN trial state falls back to y0) and the norm over the loop state
    y1_scale = jnp.where(jnp.any(jnp.isnan(x1)), y[:n], x1)
    scaled = x_err / (pr.atol[:n] + jnp.maximum(jnp.abs(y[:n]), jnp.abs(y1_scale)) * num.rtol)
    finite = jnp.all(jnp.isfinite(scaled))
    error = jnp.where(finite, jnp.sqrt(jnp.mean(jnp.where(finite, scaled, 0.0) ** 2)), jnp.inf)
    accept, h_next, pi = pi_update(jax.lax.stop_gradient(error), h, lane.pi, pcoeff=num.pcoeff, icoeff=num.icoeff,
                                   error_order=pr.tab.error_order)

    # the accepted point: maxima, the peak test, saved points, the status checks
    values, active = _monitor(pr, t1, y1, f1)
    best = _count(lane.best, values, active)
    (ta, tb), (ya, yb), (fa, fb) = lane.tp, lane.yp, lane.fp
    is_peak, top, v_top = _vertex(ta, tb, t1, lane.vp[0], lane.vp[1], values.max_u)
    is_peak = _worth_refining(is_peak, v_top, best.max_u)
    top = jnp.where(is_peak, top, t1)
    y_top = jnp.where(top < tb, _hermite(top, ta, tb, ya, yb, fa, fb), _hermite(top, tb, t1, yb, y1, fb, f1))
    shift = lambda old, new: jnp.stack([old[1], new])  # noqa: E731
    escaped = jnp.any(jnp.abs(y1[:nx]) > _ESCAPE * pr.scales[:nx])
    emptied = loop.chamber_empty(y1[:nx])
    diverged = (jnp.abs(e1) > traced.e_max) | escaped | emptied
    runaway = ~diverged & (jnp.abs(u1) > RUNAWAY_CURRENT)
    status = (lane.status | jnp.where(diverged, int(Status.DIVERGED), 0) | jnp.where(emptied, int(Status.CHAMBER_EMPTY), 0)
              | jnp.where(runaway, int(Status.RUNAWAY), 0)).astype(jnp.int32)
    n_steps = lane.n_steps + 1
    ended = diverged | runaway | (t1 >= t_final)
    stepped = Lane(t1, y1, f1, e1, h_next, pi, best, shift(lane.tp, t1), shift(lane.yp, y1), shift(lane.fp, f1),
                   shift(lane.vp, values.max_u), n_steps, lane.n_rejected, status, ended, top, y_top, is_peak)
    rejected = lane._replace(h=h_next, pi=pi, n_rejected=lane.n_rejected + 1, peak=jnp.zeros((), bool))
    new = _select(accept, stepped, rejected)
    # the step budget counts accepted and rejected steps, as diffrax's max_steps
    out_of_budget = ~new.done & (new.n_steps + new.n_rejected >= num.max_steps)
    new = new._replace(done=new.done | out_of_budget,
                       status=new.status | jnp.where(out_of_budget, int(Status.MAX_STEPS), 0).astype(jnp.int32))
    return _select(lane.done, lane._replace(peak=jnp.zeros((), bool)), new)


def refine(pr: _Problem, lane: Lane) -> Lane:
    """max |u| at the top of the peak :func:`advance` found (the law's current there), where ``lane.peak``.

    The loop's right-hand side without the quadrature channels: only the
    current is refined (the other maxima are the step ends').
    """
    _, rec = _loop_rhs(pr.loop.static, lane.top, lane.y_top, pr.loop.traced)
    best = lane.best
    raised = jnp.where(lane.peak, jnp.maximum(best.max_u, jnp.abs(rec.u)), best.max_u)
    return lane._replace(best=best._replace(max_u=raised), peak=jnp.zeros((), bool))


def lane_metrics(pr: _Problem, lane: Lane) -> CaseMetrics:
    """:class:`CaseMetrics` of an ended lane."""
    loop = pr.loop
    x_end = loop.to_physical(lane.y[:pr.nx])
    final_e = jnp.abs(x_end[0] - loop.ref(lane.t)[0])
    status = (lane.status | jnp.where(lane.best.max_pressure >= PRESSURE_LIMIT_FRACTION, int(Status.PRESSURE_LIMIT), 0)
              ).astype(jnp.int32)
    return _metrics(loop, lane.y[pr.n:], lane.best, final_e, lane.t, status, lane.n_steps,
                    lane.n_rejected)
