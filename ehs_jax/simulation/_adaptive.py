"""The closed loop under diffrax's error-controlled solvers.

One run is one ``diffrax.diffeqsolve`` (continuous-time control), or a scan
over the control instants with one plant solve per interval (sampled-data
control: the law, xi, theta_hat and the noise update at the instants, the ZOH
input is constant, hence smooth, in between).

Metrics are exact, not sampled:

* RMS-type metrics are quadrature states integrated with the loop by the
  same Runge-Kutta weights (left out of the error norm: their accuracy
  follows from the state's).  t_settle is a jump time of the step-size
  controller (under sampled-data control, in local time, of the interval
  it falls in: a t_settle on the control grid is an interval boundary), so
  no step straddles it and the late-time indicator is constant on every
  step.
* Maxima are taken over the accepted steps' end points, by a wrapper solver
  (:class:`~ehs_jax.simulation._monitored.Monitored`) whose state carries them: diffrax keeps a solver's
  state only from accepted steps.  The current and V4 at a step's end come
  from the quadrature channels of the vector field there, which an FSAL
  solver has already evaluated.
* A case is DIVERGED when |x_L - x_Ld| passes the threshold, a plant
  state leaves any physical range or a chamber of the two-chamber cylinder
  empties (also CHAMBER_EMPTY) (a terminating event), MAX_STEPS when
  the solver uses up its step budget: an integrator that cannot keep up is
  never reported as an unstable loop.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import diffrax as dfx
import jax
import jax.numpy as jnp
from jax import Array

from ..plant import PRESSURE_LIMIT_FRACTION
from ._loop import flatten_state, make_loop, unflatten_state
from ._metrics import at_force_limit, case_metrics, current_channels, safe_sqrt
from ._monitored import Monitored, best_of
from ._scan import segment_length, segmented_scan
from ._solution import CaseMetrics, Status

__all__ = ["STATE_SCALES", "run_adaptive"]


STATE_SCALES = {
    "x_L": 1e-2, "v": 1e-1, "P_L": 1e6, "Q_L": 2e-5, "x_v": 1e-5, "x_v'": 1e-2, "x_v''": 1e1,
    "xi": 1e-3, "ed": (1e-2, 1e-1, 1.0, 10.0),
}
"""Typical magnitudes of the integrated state [SI]: the absolute tolerance of
a component is ``atol`` times its scale (theta_hat's scale is the width of
Omega_theta).  x_L 1 cm, v 0.1 m/s, P_L 1 MPa; the reduced valve's Q_L
(= A x 0.1 m/s) or the full valve's x_v 10 um, x_v' and x_v''; xi 1 mm s;
the planning error e_d and its derivatives."""

# A plant state beyond this many times its typical magnitude (STATE_SCALES) has
# left any physical range: the loop has diverged (v 1e7 m/s, P_L 1e13 Pa).
_ESCAPE = 1e8


# quadrature channels appended to the loop state: their integrals and, read at a
# step's end, their integrands (|u| and V4 for the maxima)
_E2, _U2, _EXCESS2, _SAT, _ABS_U, _V4, _FORCE = range(7)
_NQ = 7


class _Maxima(NamedTuple):
    max_e: Array         # |e| over t >= t_settle [m]
    max_u: Array         # |u| [A]
    max_ratio: Array     # V4 / Theorem 1 A bound
    max_pressure: Array  # |P_L| / P_stall


def _scales(loop) -> Array:
    """(n,) typical magnitudes of the raveled loop state (see :data:`STATE_SCALES`)."""
    sc, dtype = STATE_SCALES, loop.traced.x0.dtype
    pressures = [sc["P_L"]] * (2 if loop.static.plant == "two-chamber" else 1)  # P_L, or P1 and P2
    x = [sc["x_L"], sc["v"], *pressures] + ([sc["x_v"], sc["x_v'"], sc["x_v''"]] if loop.static.valve == "full"
                                            else [sc["Q_L"]])
    b = loop.traced.bounds
    width = (jnp.asarray(b.theta_max) - jnp.asarray(b.theta_min)) if b is not None else jnp.ones(3, dtype)
    return jnp.concatenate([jnp.asarray(x, dtype), jnp.asarray([sc["xi"]], dtype), jnp.asarray(width, dtype),
                            jnp.asarray(sc["ed"], dtype)])


def _norm(n: int):
    """The RMS of the scaled error over the loop state (the quadrature channels carry no error control).

    A non-finite error (a trial step that blew up) counts as infinite, which
    diffrax rejects with its smallest step factor; a NaN would poison the
    next step size instead.  The norm's derivative is finite everywhere
    (zero and non-finite errors included), so that a zero cotangent through
    it stays zero rather than 0 * inf = NaN.
    """
    def norm(err):
        state = err[:n]
        finite = jnp.all(jnp.isfinite(state))
        mean_sq = jnp.mean(jnp.where(finite, state, 0.0) ** 2)
        return jnp.where(finite, safe_sqrt(mean_sq), jnp.inf)

    return norm


def _controller(num, loop, atol: Array, n: int, opens=None):
    """The step-size controller; ``opens`` (default t_settle) the time the late window opens at, a jump time."""
    pid = dfx.PIDController(rtol=num.rtol, atol=atol, pcoeff=num.pcoeff, icoeff=num.icoeff, norm=_norm(n))
    # a jump time: no step straddles it, so the late-time indicator is constant on each step
    opens = loop.traced.t_settle if opens is None else opens
    return dfx.ClipStepSizeController(pid, jump_ts=jnp.reshape(opens, (1,)))


def _opens_in_interval(t_settle, t0, Ts: float):
    """The local time in [0, Ts] at which the late window [t_settle, t_final] opens in the interval [t0, t0 + Ts].

    0 where it opened by t0, Ts where it opens at the interval's end or later.  Within 1e-9 Ts of an end
    it snaps to it: a t_settle on the control grid is an interval boundary, whatever k * Ts rounds to.
    """
    opens = t_settle - t0
    snap = 1e-9 * Ts
    return jnp.where(opens <= snap, 0.0, jnp.where(opens >= Ts - snap, Ts, opens))


def _status(sol, maxima: _Maxima) -> Array:
    res = sol.result
    flags = jnp.where(res == dfx.RESULTS.event_occurred, int(Status.DIVERGED), 0)
    flags = flags | jnp.where(res == dfx.RESULTS.max_steps_reached, int(Status.MAX_STEPS), 0)
    other = (res != dfx.RESULTS.successful) & (res != dfx.RESULTS.event_occurred) & (
        res != dfx.RESULTS.max_steps_reached)
    flags = flags | jnp.where(other, int(Status.STEP_FAILED), 0)
    flags = flags | jnp.where(maxima.max_pressure >= PRESSURE_LIMIT_FRACTION, int(Status.PRESSURE_LIMIT), 0)
    return flags.astype(jnp.int32)


def _metrics(loop, q, maxima: _Maxima, final_e, t_end, status, n_steps, n_rejected) -> CaseMetrics:
    tiny = jnp.finfo(t_end.dtype).tiny
    return case_metrics(law=loop.static.law, e2=q[_E2], late=jnp.maximum(t_end - loop.traced.t_settle, tiny),
                        u2=q[_U2], excess2=q[_EXCESS2], sat=q[_SAT], force=q[_FORCE], span=jnp.maximum(t_end, tiny),
                        max_e=maxima.max_e, final_e=final_e, max_u=maxima.max_u, max_ratio=maxima.max_ratio,
                        max_pressure=maxima.max_pressure, V4_0=loop.V4_0, n_steps=n_steps, n_rejected=n_rejected,
                        t_end=t_end, status=status)


def _hold_after_end(ts, ys, t_end, y_end):
    """Saved rows after a failed run's end hold its last state (diffrax leaves them inf)."""
    after = (ts > t_end)[:, None]
    return jnp.where(after, y_end[None], ys)


@functools.partial(jax.jit, static_argnums=0)
def _closed_loop(static, t, y, traced):
    """(dy/dt with the quadrature channels, record) of the continuous-time loop at (t, y).

    A jitted function of (t, y, traced), static in the loop's structure: diffrax
    traces a solver step several times (shape inference, the stage loop, the
    peak refinement), and every trace then reuses one trace of the law.
    """
    ds, rec = _loop_rhs(static, t, y, traced)
    late = (t >= traced.t_settle).astype(y.dtype)
    return jnp.concatenate([ds, integrands(make_loop(static, traced), rec, late)]), rec


@functools.partial(jax.jit, static_argnums=0)
def _loop_rhs(static, t, y, traced):
    """(d(loop state)/dt, record) at (t, y): :func:`_closed_loop` without its quadrature channels.

    y: the loop state (n,), or longer (the entries past it are not read).
    """
    loop = make_loop(static, traced)
    ds, rec = loop.rhs(t, unflatten_state(y, traced.x0.shape[0]))
    return flatten_state(ds), rec


def saved_records(loop, ts: Array, ys: Array, keep: tuple) -> dict:
    """The kept record fields {field: (n_save, ...)} of a run's saved points ys (n_save, N) at the times ts."""
    static, traced = loop.static, loop.traced
    rec = jax.vmap(lambda t, y: _closed_loop(static, t, y, traced)[1])(ts, ys)
    return {f: getattr(rec, f) for f in keep}


def integrands(loop, rec, late) -> Array:
    """(_NQ,) the quadrature channels' integrands from a record (late: 1.0 in the late window, else 0.0)."""
    V4 = loop.V4(rec.V4)
    u2, excess2, sat, abs_u = current_channels(rec.u, rec.u_cmd, loop.traced.u_limit)
    return jnp.stack([late * rec.e ** 2, u2, excess2, sat, abs_u, V4, at_force_limit(loop, rec.x)])


def run_continuous(loop, s0, num, save_ts: tuple, keep: tuple):
    """(CaseMetrics, {field: (n_save, ...)} or None) of one continuous-control run."""
    static, traced = loop.static, loop.traced
    flat0 = flatten_state(s0)
    n, dtype, nx = flat0.shape[0], flat0.dtype, s0.x.shape[0]

    def vf(t, y, args):
        return _closed_loop(static, t, y, args)[0]

    def monitor(t, y, f):
        x = loop.to_physical(y[:nx])
        e = x[0] - loop.ref(t)[0]
        values = _Maxima(jnp.abs(e), f[n + _ABS_U], loop.bound_ratio(t, f[n + _V4]), loop.force_ratio(x))
        on = jnp.asarray(True)
        return values, _Maxima(t >= traced.t_settle, on, on, on)

    scales = _scales(loop)

    def diverging(t, y, args, **kwargs):
        # or the plant's state escapes: an unstable fast mode (the valve) can run away
        # long before x_L leaves the reference, and would otherwise exhaust the step budget
        escaped = jnp.any(jnp.abs(y[:nx]) > _ESCAPE * scales[:nx])
        return (jnp.abs(y[0] - loop.ref(t)[0]) > traced.e_max) | escaped | loop.chamber_empty(y[:nx])

    atol = num.atol * jnp.concatenate([scales, jnp.ones(_NQ, dtype)])
    y0 = jnp.concatenate([flat0, jnp.zeros(_NQ, dtype)])
    ts = jnp.asarray(save_ts, dtype) if keep else None
    # the current's peaks are refined (the valve's limit is checked against them)
    solver = Monitored(num.solver(), monitor, refine=1)
    # static limits: diffrax checks them at trace time, so a run that saves no points has no
    # host callback and JAX's persistent cache (use_compilation_cache) can store it
    sol = dfx.diffeqsolve(dfx.ODETerm(vf), solver, 0.0, float(static.t_final), num.dt0, y0, args=traced,
                          saveat=dfx.SaveAt(ts=ts, t1=True, solver_state=True),
                          stepsize_controller=_controller(num, loop, atol, n), adjoint=num.adjoint_object(),
                          event=dfx.Event(diverging), max_steps=num.max_steps, throw=False)
    # the end of the last accepted step, also where the run stopped early (diffrax leaves a
    # failed run's saved t1 at inf)
    peaks = sol.solver_state[1]
    y_end, t_end = peaks.y[1], peaks.t[1]
    maxima = best_of(peaks)
    x_end = loop.to_physical(y_end[:nx])
    final_e = jnp.abs(x_end[0] - loop.ref(t_end)[0])
    status = _status(sol, maxima) | jnp.where(loop.chamber_empty(y_end[:nx]), int(Status.CHAMBER_EMPTY), 0)
    metrics = _metrics(loop, y_end[n:], maxima, final_e, t_end, status.astype(jnp.int32),
                       sol.stats["num_accepted_steps"], sol.stats["num_rejected_steps"])
    if not keep:
        return metrics, None
    ys = _hold_after_end(ts, sol.ys[:-1], t_end, y_end)
    return metrics, saved_records(loop, ts, ys, keep)


class _Carry(NamedTuple):
    s: Any            # LoopState
    maxima: _Maxima
    q: Array          # (_NQ,) quadratures
    status: Array     # int32
    n_steps: Array
    n_rejected: Array
    t_end: Array


def run_sampled(loop, s0, num, save_every: int, keep: tuple):
    """(CaseMetrics, {field: (n_save + 1, ...)} or None) of one sampled-data run (ZOH at loop.control_dt).

    The scan runs n_control // S + 1 segments of S instants (S = save_every
    when saving); instants k >= n_control hold the state, and k = n_control
    records the point at t_final (one trace of the law serves both).
    """
    dtype = s0.xi.dtype
    traced, static = loop.traced, loop.static
    n_control, Ts = static.n_control, loop.control_dt
    nx = s0.x.shape[0]
    budget = max(num.max_steps // n_control, 1)
    atol = num.atol * jnp.concatenate([_scales(loop)[:nx], jnp.ones(2, dtype)])
    solver, adjoint = num.solver(), num.adjoint_object()
    dt0 = min(num.dt0, Ts)
    failed_bits = int(Status.DIVERGED | Status.MAX_STEPS | Status.STEP_FAILED)

    def plant_solve(t0, x0, u):
        # the interval is solved on local time s = t - t0 in [0, Ts]: with static limits
        # diffrax checks them at trace time, so the program has no host callback and
        # JAX's persistent cache (use_compilation_cache) can store it
        opens = _opens_in_interval(traced.t_settle, t0, Ts)
        # the late window in local time, one predicate for the quadrature and the maxima; none of it
        # where it opens at the interval's end (the end stages of Tsit5 and Dopri carry weight, so a
        # t0 + Ts that rounds past t_settle would count the last step's integrand, and the maxima
        # would count the end point of every interval before t_settle)
        in_window = opens < Ts

        def late(s):
            return (s >= opens) & in_window

        def vf(s, y, args):
            t = t0 + s
            x = y[:nx]
            physical = loop.to_physical(x)
            e = physical[0] - loop.ref(t)[0]
            return jnp.concatenate([loop.plant_rhs(t, x, u), jnp.stack([late(s).astype(dtype) * e ** 2,
                                                                         at_force_limit(loop, physical)])])

        def monitor(s, y, f):
            t = t0 + s
            x = loop.to_physical(y[:nx])
            zero, on = jnp.zeros((), dtype), jnp.asarray(True)
            values = _Maxima(jnp.abs(x[0] - loop.ref(t)[0]), zero, zero, loop.force_ratio(x))
            return values, _Maxima(late(s), on, on, on)

        return dfx.diffeqsolve(dfx.ODETerm(vf), Monitored(solver, monitor), 0.0, Ts, dt0,
                               jnp.concatenate([x0, jnp.zeros(2, dtype)]),
                               saveat=dfx.SaveAt(t1=True, solver_state=True),
                               stepsize_controller=_controller(num, loop, atol, nx, opens), adjoint=adjoint,
                               max_steps=budget, throw=False)

    def instant(c: _Carry, k):
        s = c.s
        t = jnp.asarray(k, dtype) * Ts
        r = loop.r(t, s.ed)
        meas = loop.measure(s.x) + loop.noise(k)
        u, thd, law = loop.control(meas, s.xi, s.theta_hat, r)
        rec = loop.record(t, s, r, u, law)
        sol = plant_solve(t, s.x, u)
        y_end = sol.ys[-1]
        s_new = s._replace(x=y_end[:nx], xi=s.xi + Ts * (meas[0] - r[0]), theta_hat=s.theta_hat + Ts * thd,
                           ed=loop.transition @ s.ed)
        V4 = loop.V4(rec.V4)
        u2, excess2, sat, abs_u = current_channels(u, rec.u_cmd, loop.traced.u_limit)
        interval = jnp.stack([y_end[nx], u2 * Ts, excess2 * Ts, sat * Ts, abs_u * Ts, V4 * Ts, y_end[nx + 1]])
        at_instant = _Maxima(jnp.where(t >= traced.t_settle, jnp.abs(rec.e), 0.0), abs_u, loop.bound_ratio(t, V4),
                             loop.force_ratio(rec.x))
        live = (k < n_control) & ((c.status & failed_bits) == 0)
        emptied = loop.chamber_empty(y_end[:nx])
        diverged = ~jnp.all(jnp.isfinite(y_end)) | (jnp.abs(rec.e) > traced.e_max) | emptied
        ok = sol.result == dfx.RESULTS.successful
        flags = (jnp.where(diverged, int(Status.DIVERGED), 0) | jnp.where(emptied, int(Status.CHAMBER_EMPTY), 0)
                 | jnp.where(~diverged & (sol.result == dfx.RESULTS.max_steps_reached), int(Status.MAX_STEPS), 0)
                 | jnp.where(~diverged & ~ok & (sol.result != dfx.RESULTS.max_steps_reached),
                             int(Status.STEP_FAILED), 0))
        advance = live & ~diverged & ok
        # the instant's own point counts from a live run and at t_final (k = n_control); the interval's
        # accepted steps only if it was integrated to its end
        counted = (k <= n_control) & ((c.status & failed_bits) == 0)
        maxima = jax.tree_util.tree_map(lambda a, b: jnp.where(counted, jnp.maximum(a, b), a), c.maxima, at_instant)
        maxima = jax.tree_util.tree_map(lambda a, b: jnp.where(advance, jnp.maximum(a, b), a), maxima,
                                        best_of(sol.solver_state[1]))
        carry = _Carry(jax.tree_util.tree_map(lambda a, b: jnp.where(advance, a, b), s_new, s), maxima,
                       jnp.where(advance, c.q + interval, c.q),
                       c.status | jnp.where(live, flags, 0).astype(jnp.int32),
                       c.n_steps + jnp.where(live, sol.stats["num_accepted_steps"], 0).astype(jnp.int32),
                       c.n_rejected + jnp.where(live, sol.stats["num_rejected_steps"], 0).astype(jnp.int32),
                       jnp.where(advance, t + Ts, c.t_end))
        return carry, rec

    zero = jnp.zeros((), dtype)

    def kept0_of(carry):
        zero_rec = loop.record(zero, carry.s, loop.r(zero, carry.s.ed), zero, (zero, jnp.zeros(3, dtype), zero, zero, zero))
        return {f: jnp.zeros_like(getattr(zero_rec, f)) for f in keep}

    c0 = _Carry(s0, _Maxima(zero, zero, zero, zero), jnp.zeros(_NQ, dtype), jnp.zeros((), jnp.int32),
                jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), zero)
    every = save_every if keep else segment_length(n_control)
    c, kept = segmented_scan(instant, c0, n_updates=n_control, every=every, kept0=kept0_of,
                             checkpoint=static.checkpoint)
    x_end = loop.to_physical(c.s.x)
    final_e = jnp.abs(x_end[0] - loop.ref(c.t_end)[0])
    status = c.status | jnp.where(c.maxima.max_pressure >= PRESSURE_LIMIT_FRACTION, int(Status.PRESSURE_LIMIT),
                                  0).astype(jnp.int32)
    metrics = _metrics(loop, c.q, c.maxima, final_e, c.t_end, status, c.n_steps, c.n_rejected)
    return metrics, (kept if keep else None)


def run_adaptive(loop, s0, num, *, save_ts: tuple, save_every: int, keep: tuple):
    """The run's (CaseMetrics, kept trajectories or None) on an :class:`~ehs_jax.Adaptive` solver.

    Continuous control on an explicit FSAL tableau, not differentiated in
    reverse mode, runs on the fused engine (:mod:`._fused`); the rest under
    ``diffeqsolve``.
    """
    if loop.sampled:
        return run_sampled(loop, s0, num, save_every, keep)
    tab = num.fused_tableau()
    if tab is not None:  # one lane of the refilled batch's loop: a run steps as it would in any batch
        from ._refill import run_queue

        metrics, kept, _ = run_queue(lambda i: (loop, s0), 1, 1, num, tab, save_ts=save_ts, keep=keep)
        return jax.tree_util.tree_map(lambda a: a[0], (metrics, kept))
    return run_continuous(loop, s0, num, save_ts, keep)
