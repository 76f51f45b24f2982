"""The per-case metrics of a run (:class:`~ehs_jax.CaseMetrics`), one definition for every engine.

Each engine keeps running totals over the run -- the fixed-step engine sums
over its control updates (:class:`Totals`), the adaptive engines integrate
quadrature channels with the state -- and :func:`case_metrics` turns the
totals into the metrics: a mean is a total over its measure (a count of
updates, or a time span [s]).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ..plant import PRESSURE_LIMIT_FRACTION
from ._solution import CaseMetrics


def rms(signal: ArrayLike, t: ArrayLike, t_start: ArrayLike = 0.0) -> Array:
    """Root mean square of ``signal`` (..., n) over the samples with t >= t_start (t: (n,) [s]).

    For saved trajectories.  A run's own rms_e and rms_u (:class:`CaseMetrics`)
    are exact over the whole run, not sampled: prefer them.
    """
    mask = jnp.asarray(t) >= t_start
    count = jnp.maximum(jnp.sum(mask), 1).astype(jnp.result_type(signal))
    return jnp.sqrt(jnp.sum(jnp.where(mask, signal, 0.0) ** 2, axis=-1) / count)


def safe_sqrt(x: Array) -> Array:
    """sqrt with a zero (not infinite) derivative at 0: u_excess is 0 wherever u stays in range."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def current_channels(u: Array, u_cmd: Array, u_limit: Array) -> tuple[Array, Array, Array, Array]:
    """The integrands of the current's metrics at one instant: (u^2, (|u_cmd| - u_limit)_+^2, [|u| >= u_limit], |u|).

    u is the applied current, u_cmd the law's before any clip: under a clip
    the applied current stops at the rail and has no derivative beyond it,
    while the demand past the rail is what the gains can reduce.
    """
    abs_u = jnp.abs(u)
    over = jnp.maximum(jnp.abs(u_cmd) - u_limit, 0.0)
    return u ** 2, over ** 2, (abs_u >= u_limit).astype(u.dtype), abs_u


def at_force_limit(loop, x: Array) -> Array:
    """1.0 where the physical plant state x is at the force limit (:attr:`Status.FORCE_LIMITED`), else 0.0."""
    return (loop.force_ratio(x) >= PRESSURE_LIMIT_FRACTION).astype(x.dtype)


def case_metrics(*, law, e2: Array, late: Array, u2: Array, excess2: Array, sat: Array, force: Array, span: Array,
                 max_e: Array, final_e: Array, max_u: Array, max_ratio: Array, max_pressure: Array, V4_0: Array,
                 n_steps: Array, n_rejected: Array, t_end: Array, status: Array) -> CaseMetrics:
    """:class:`CaseMetrics` from a run's totals.

    e2 is the total of e^2 after t_settle over its measure ``late`` (> 0);
    u2, excess2, sat and force are totals over the whole run's measure ``span``
    (see :func:`current_channels`, :func:`at_force_limit`).  max_V4_ratio is NaN
    for a law without a Lyapunov function.
    """
    ratio = max_ratio if law.has_lyapunov else jnp.full_like(max_ratio, jnp.nan)
    return CaseMetrics(rms_e=safe_sqrt(e2 / late), max_e=max_e, final_e=final_e, max_u=max_u,
                       rms_u=safe_sqrt(u2 / span), sat_frac=sat / span, u_excess=safe_sqrt(excess2 / span),
                       max_V4_ratio=ratio, max_pressure=max_pressure, force_limit_frac=force / span, V4_0=V4_0,
                       n_steps=jnp.asarray(n_steps, jnp.int32), n_rejected=jnp.asarray(n_rejected, jnp.int32),
                       t_end=t_end, status=status)


class Totals(NamedTuple):
    """The fixed-step engine's running sums and maxima over its control updates."""

    sum_e2: Array
    n_late: Array
    max_e: Array
    max_u: Array
    sum_u2: Array
    n_sat: Array
    sum_excess2: Array
    n_all: Array
    max_ratio: Array
    max_pressure: Array
    n_force: Array
    last_e: Array


def accumulate(acc: Totals, rec, t: Array, loop) -> Totals:
    """The totals after one more control update at time t [s] with record ``rec``."""
    late = t >= loop.traced.t_settle
    abs_e = jnp.abs(rec.e)
    u2, excess2, sat, abs_u = current_channels(rec.u, rec.u_cmd, loop.traced.u_limit)
    return Totals(acc.sum_e2 + jnp.where(late, rec.e ** 2, 0.0), acc.n_late + late.astype(abs_e.dtype),
                  jnp.maximum(acc.max_e, jnp.where(late, abs_e, 0.0)), jnp.maximum(acc.max_u, abs_u),
                  acc.sum_u2 + u2, acc.n_sat + sat, acc.sum_excess2 + excess2, acc.n_all + 1.0,
                  jnp.maximum(acc.max_ratio, loop.bound_ratio(t, rec.V4)),
                  jnp.maximum(acc.max_pressure, loop.force_ratio(rec.x)), acc.n_force + at_force_limit(loop, rec.x),
                  abs_e)


def from_totals(acc: Totals, *, law, status: Array, t_end: Array, n_steps: Array, V4_0: Array) -> CaseMetrics:
    """:class:`CaseMetrics` of a fixed-step run (no rejected steps)."""
    return case_metrics(law=law, e2=acc.sum_e2, late=jnp.maximum(acc.n_late, 1.0), u2=acc.sum_u2,
                        excess2=acc.sum_excess2, sat=acc.n_sat, force=acc.n_force, span=acc.n_all, max_e=acc.max_e,
                        final_e=acc.last_e, max_u=acc.max_u, max_ratio=acc.max_ratio,
                        max_pressure=acc.max_pressure, V4_0=V4_0, n_steps=n_steps,
                        n_rejected=jnp.zeros_like(n_steps), t_end=t_end, status=status)
