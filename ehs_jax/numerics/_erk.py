"""One embedded explicit Runge-Kutta step and its PI step-size update, as straight-line code.

diffrax's ``diffeqsolve`` runs a step as nested loops (the stages, the jump-time
search, the event, the wrapper solver's bookkeeping).  Under ``vmap`` every
nested loop is a loop over the whole batch, and its fixed cost per iteration
dominates a right-hand side as small as this loop's.  Here the same step is
written out: the stages are unrolled Python (the tableau is static), the
error norm and the step-size update are a few scalar operations, so one
iteration of an engine's ``while_loop`` is one fused step.  The stages
may also run as a ``lax.scan`` over the tableau's rows (:func:`erk_step`'s
``stages``): the law then appears once in the program, for a shorter compile.

The tableaus are diffrax's own (:func:`tableau_of`), and :func:`pi_update`
is diffrax's ``PIDController`` rule term for term, so without jump times or
clipping the accepted steps are those of ``diffeqsolve`` (tested against it).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = ["Tableau", "tableau_of", "erk_step", "PIState", "pi_init", "pi_update", "SAFETY", "FACTOR_MIN",
           "FACTOR_MAX"]

SAFETY, FACTOR_MIN, FACTOR_MAX = 0.9, 0.2, 10.0
"""diffrax's PIDController defaults: the safety factor, and the smallest and
largest factor by which one step may change the next."""


class Tableau(NamedTuple):
    """An explicit, FSAL Butcher tableau (static: NumPy floats).

    c: (s - 1,) nodes of stages 2..s.  a: rows of the lower triangle, a[i] of
    length i + 1.  b: (s,) solution weights.  b_error: (s,) error weights
    (y_error = h sum b_error_i k_i).  error_order: the order the step-size
    controller scales the error with (the embedded pair's lower order + 1).
    """

    c: tuple
    a: tuple
    b: tuple
    b_error: tuple
    error_order: int
    name: str


def tableau_of(method: Any) -> Tableau | None:
    """The tableau of a diffrax explicit FSAL Runge-Kutta solver (a class or an instance), or None.

    None for any other solver (implicit, non-FSAL, or not a Runge-Kutta
    method): those run under ``diffeqsolve``.
    """
    import diffrax as dfx

    cls = method if isinstance(method, type) else type(method)
    if not issubclass(cls, dfx.AbstractERK):
        return None
    tab = getattr(cls, "tableau", None)
    if not isinstance(tab, dfx.ButcherTableau) or not (tab.fsal and tab.ssal) or tab.c[-1] != 1.0:
        return None
    solver = method if not isinstance(method, type) else method()
    f = lambda v: tuple(float(x) for x in np.asarray(v))  # noqa: E731
    return Tableau(f(tab.c), tuple(f(row) for row in tab.a_lower), f(tab.b_sol), f(tab.b_error),
                   int(solver.error_order(None)), cls.__name__.lower())


def _combine(weights, ks):
    """sum_i w_i k_i over the nonzero weights (k_i stacked (s, n) or a list)."""
    terms = [w * k for w, k in zip(weights, ks) if w != 0.0]
    total = terms[0]
    for term in terms[1:]:
        total = total + term
    return total


def erk_step(f: Callable, tab: Tableau, t0: Array, y0: Array, f0: Array, h: Array, stages: str = "unrolled",
             stage_aux: bool = False):
    """One step of y' = f(t, y) from (t0, y0) with f0 = f(t0, y0) (FSAL).

    ``f(t, y) -> (dy, aux)``.  Returns (y1, y_error, f1, aux1) with f1, aux1
    at (t0 + h, y1), the last stage (the tableau is FSAL and SSAL, so y1 is
    that stage's state and f1 is the next step's first stage).  With
    ``stage_aux`` aux1 is every evaluated stage's aux, stacked (leading axis
    s - 1, stages 2..s; the last row is at (t0 + h, y1)).

    stages: "unrolled" writes the stages out (XLA fuses across them: the
    fastest step), "scan" evaluates them in a ``lax.scan`` over the tableau's
    rows, so ``f`` appears once in the program (a several times shorter
    compile, for a loop of s - 1 iterations per step).  The two sum the
    stages in different orders, so they agree to round-off.
    """
    if stages == "scan":
        return _erk_scan(f, tab, t0, y0, f0, h, stage_aux)
    ks, yi, auxes = [f0], y0, []
    for ci, row in zip(tab.c, tab.a):
        yi = y0 + h * _combine(row, ks)
        ki, aux = f(t0 + ci * h, yi)
        ks.append(ki)
        auxes.append(aux)
    # SSAL: the last stage's state (its row of a is b) is the solution
    y_error = h * _combine(tab.b_error, ks)
    if stage_aux:
        return yi, y_error, ks[-1], jax.tree_util.tree_map(lambda *a: jnp.stack(a), *auxes)
    return yi, y_error, ks[-1], auxes[-1]


def _erk_scan(f, tab: Tableau, t0, y0, f0, h, stage_aux: bool):
    s, dtype = len(tab.b), y0.dtype
    rows = np.zeros((s - 1, s))
    for i, row in enumerate(tab.a):
        rows[i, :len(row)] = row
    # the stages so far, stacked; a stage's row weights only the filled ones (the rest are 0 * 0)
    ks0 = jnp.zeros((s,) + f0.shape, f0.dtype).at[0].set(f0)

    def stage(ks, x):
        i, ci, row = x
        yi = y0 + h * jnp.tensordot(row, ks, axes=1)
        ki, aux = f(t0 + ci * h, yi)
        return ks.at[i + 1].set(ki), (yi, aux)

    xs = (jnp.arange(s - 1), jnp.asarray(tab.c, dtype), jnp.asarray(rows, dtype))
    ks, (ys, auxes) = jax.lax.scan(stage, ks0, xs)
    y_error = h * jnp.tensordot(jnp.asarray(tab.b_error, dtype), ks, axes=1)
    return ys[-1], y_error, ks[-1], auxes if stage_aux else jax.tree_util.tree_map(lambda a: a[-1], auxes)


class PIState(NamedTuple):
    """diffrax's PID controller state: the inverse scaled errors of the last two accepted steps."""

    inv_err: Array
    prev_inv_err: Array


def pi_init(dtype) -> PIState:
    one = jnp.ones((), dtype)
    return PIState(one, one)


def pi_update(scaled_error: Array, h: Array, state: PIState, *, pcoeff: float, icoeff: float,
              error_order: int) -> tuple[Array, Array, PIState]:
    """(accept, next step, state) after a step of length h with RMS scaled error ``scaled_error``.

    diffrax's ``PIDController.adapt_step_size`` with dcoeff = 0, no dtmin or
    dtmax: accept when the error is below 1; the next step is
    h * clip(0.9 eps^-(p+i)/k eps_prev^(p/k), lo, hi) with k the error order,
    lo = 1 after an accepted step (0.2 after a rejected one) and hi = 10
    (0.9).  The factor carries no derivative (as in diffrax: the step
    sequence is not differentiated).
    """
    accept = scaled_error < 1
    inv = 1 / scaled_error
    coeff1 = (icoeff + pcoeff) / error_order
    coeff2 = -pcoeff / error_order
    factor = (inv ** coeff1) if coeff1 != 0 else 1.0
    if coeff2 != 0:
        factor = factor * state.inv_err ** coeff2
    lo = jnp.where(accept, 1.0, FACTOR_MIN)
    hi = jnp.where(accept, FACTOR_MAX, SAFETY)
    factor = jax.lax.stop_gradient(jnp.clip(SAFETY * factor, lo, hi))
    h_next = jax.lax.stop_gradient(h) * factor
    inv = jnp.where((inv == 0) | jnp.isinf(inv), 1.0, inv)
    state = PIState(jnp.where(accept, inv, state.inv_err), jnp.where(accept, state.inv_err, state.prev_inv_err))
    return accept, h_next, state
