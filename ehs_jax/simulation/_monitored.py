"""A diffrax solver wrapper that carries the maxima of monitored values over the accepted steps."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array


class Peaks(NamedTuple):
    """Running maxima of nonnegative monitored values, and the last two accepted points."""

    best: Any   # pytree of maxima so far
    t: Array    # (2,) times of the last two accepted points
    y: Array    # (2, n) states there
    f: Array    # (2, n) vector field there
    v: Array    # (2,) the refined component's values there


REFINE_ABOVE = 0.9
"""A local peak of the refined value is evaluated at its top only where the
parabola through the last three step ends tops out at this fraction of the
maximum so far or above: below it, the top cannot raise the maximum unless
the value is far from smooth there (the parabola is exact to O(h^3) on a
smooth peak), and there no refinement is accurate.  Most peaks after a
run's transient are far below its maximum, so most steps skip the extra
right-hand side."""


def _vertex(t0, t1, t2, v0, v1, v2):
    """(is v1 a local maximum, the time of the top of the parabola through the three points, in [t0, t2],
    the parabola's value there)."""
    h1, h2 = t1 - t0, t2 - t1
    spaced = (h1 > 0) & (h2 > 0)
    h1s, h2s = jnp.where(spaced, h1, 1.0), jnp.where(spaced, h2, 1.0)
    d1, d2 = (v1 - v0) / h1s, (v2 - v1) / h2s
    c = (d2 - d1) / (h1s + h2s)
    peak = spaced & (v1 >= v0) & (v1 >= v2) & (c < 0)
    cs = jnp.where(peak, c, -1.0)
    t_top = jnp.clip(t1 - (d1 + cs * h1s) / (2.0 * cs), t0, t2)
    return peak, t_top, v0 + d1 * (t_top - t0) + cs * (t_top - t0) * (t_top - t1)


def _worth_refining(peak, v_top, best):
    """Whether a peak is refined (:data:`REFINE_ABOVE`): its parabola reaches REFINE_ABOVE x the maximum so far."""
    return peak & (v_top >= REFINE_ABOVE * best)


def _hermite(t, ta, tb, ya, yb, fa, fb):
    """The cubic Hermite interpolant of (y, y') at ta, tb, evaluated at t (error O(h^4))."""
    h = jnp.where(tb > ta, tb - ta, 1.0)
    s = jnp.clip((t - ta) / h, 0.0, 1.0)
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * ya + h10 * h * fa + h01 * yb + h11 * h * fb


class Monitored(dfx.AbstractAdaptiveSolver, dfx.AbstractWrappedSolver):
    """Wraps a diffrax solver; its state also carries the maxima of ``monitor``
    over the accepted steps (diffrax keeps a solver's state only from accepted steps).

    monitor(t, y, f) -> (values, active): pytrees of nonnegative scalars and
    of bools (whether a value counts at t); f is the vector field at (t, y),
    the FSAL evaluation where the solver has one, else evaluated here.

    Step ends sample a peak with an error O(h^2).  So where the leaf
    ``refine`` of the values has a local maximum at a step end that could
    raise its maximum (:data:`REFINE_ABOVE`), that value is also evaluated
    at the top of the parabola through the last three step ends, on the
    cubic Hermite interpolant of the solution there: a genuine sample of the
    function (the maximum never exceeds its values, up to the interpolant's
    O(h^4)).  The other values' maxima are those of the step ends.
    """

    solver: dfx.AbstractSolver
    monitor: Callable = eqx.field(static=True)
    refine: int | None = eqx.field(static=True, default=None)

    @property
    def term_structure(self):
        return self.solver.term_structure

    @property
    def interpolation_cls(self):  # pyright: ignore
        return self.solver.interpolation_cls

    @property
    def term_compatible_contr_kwargs(self):
        return self.solver.term_compatible_contr_kwargs

    @property
    def scan_kind(self):
        # read by diffrax's adjoints (which see the wrapped Runge-Kutta solver through isinstance)
        return getattr(self.solver, "scan_kind", "lax")

    @property
    def root_finder(self):
        # an implicit solver's (Kvaerno5's): isinstance(self, AbstractImplicitSolver) follows the wrapped
        # solver, and diffeqsolve then sets the root finder's tolerances from the step-size controller's
        return self.solver.root_finder

    def order(self, terms):
        return self.solver.order(terms)

    def error_order(self, terms):
        return self.solver.error_order(terms)

    def _vf_at(self, terms, t, y, args, state):
        # the FSAL solvers' state is (first_step, f(t, y)) at the step's end
        if isinstance(state, tuple) and len(state) == 2:
            return state[1]
        return self.solver.func(terms, t, y, args)

    def _count(self, best, t, y, f):
        values, active = self.monitor(t, y, f)
        new = jax.tree_util.tree_map(lambda b, v, a: jnp.where(a, jnp.maximum(b, v), b), best, values, active)
        return new, jax.tree_util.tree_leaves(values)

    def init(self, terms, t0, t1, y0, args):
        inner = self.solver.init(terms, t0, t1, y0, args)
        # evaluated, not read from the state: an FSAL solver's initial state holds zeros in its f slot
        # (diffrax fills it on the first step), which would leave |u(0)| and V4(0) out of the maxima
        f0 = self.solver.func(terms, t0, y0, args)
        values, active = self.monitor(t0, y0, f0)
        best = jax.tree_util.tree_map(lambda v, a: jnp.where(a, v, jnp.zeros_like(v)), values, active)
        if self.refine is None:
            return inner, best
        v0 = jax.tree_util.tree_leaves(values)[self.refine]
        pair = lambda a: jnp.stack([a, a])  # noqa: E731
        return inner, Peaks(best, pair(t0), pair(y0), pair(f0), pair(v0))

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        inner, peaks = solver_state
        y1, y_error, dense_info, inner, result = self.solver.step(terms, t0, t1, y0, args, inner, made_jump)
        f1 = self._vf_at(terms, t1, y1, args, inner)
        if self.refine is None:
            return y1, y_error, dense_info, (inner, self._count(peaks, t1, y1, f1)[0]), result
        best, leaves = self._count(peaks.best, t1, y1, f1)
        v1 = leaves[self.refine]
        (ta, tb), (ya, yb), (fa, fb) = peaks.t, peaks.y, peaks.f
        is_peak, t_top, v_top = _vertex(ta, tb, t1, peaks.v[0], peaks.v[1], v1)
        flat, treedef = jax.tree_util.tree_flatten(best)
        is_peak = _worth_refining(is_peak, v_top, flat[self.refine])
        t_top = jnp.where(is_peak, t_top, t1)
        before = t_top < tb
        y_top = jnp.where(before, _hermite(t_top, ta, tb, ya, yb, fa, fb), _hermite(t_top, tb, t1, yb, y1, fb, f1))
        values, active = self.monitor(t_top, y_top, self.solver.func(terms, t_top, y_top, args))
        at_top = jax.tree_util.tree_leaves(values)[self.refine]
        on = is_peak & jax.tree_util.tree_leaves(active)[self.refine]
        flat[self.refine] = jnp.where(on, jnp.maximum(flat[self.refine], at_top), flat[self.refine])
        best = jax.tree_util.tree_unflatten(treedef, flat)
        shift = lambda old, new: jnp.stack([old[1], new])  # noqa: E731
        peaks = Peaks(best, shift(peaks.t, t1), shift(peaks.y, y1), shift(peaks.f, f1), shift(peaks.v, v1))
        return y1, y_error, dense_info, (inner, peaks), result

    def func(self, terms, t0, y0, args):
        return self.solver.func(terms, t0, y0, args)


def best_of(state):
    """The maxima of a :class:`Monitored` solver's final state."""
    return state.best if isinstance(state, Peaks) else state
