"""The integration engines a simulation can run on, as static strategy objects.

Every entry point (``simulate``, ``run_batch``, ``tune``, ``loss_program``,
``worst_case_search``) takes ``solver=``, ``rtol=``, ``atol=``, ``dt=`` and
``max_steps=``.  :func:`resolve_solver` checks them once, before anything
runs, and returns one of two hashable strategies; the loop asks the strategy,
never the name:

* :class:`Adaptive` -- a diffrax Runge-Kutta solver ("tsit5", "dopri5",
  "dopri8", the stiff "kvaerno5", or any diffrax adaptive solver instance)
  under PI step-size control.  ``dt`` is the initial step (None: diffrax's
  estimate); the error of each step is measured component-wise against
  ``atol * scale + rtol * |y|``, with ``scale`` each state component's
  typical magnitude (:data:`~ehs_jax.STATE_SCALES`), so one
  tolerance fits the 16 decades of the SI state.
* :class:`FixedStep` -- classical RK4 at the fixed step ``dt`` ("rk4"), the
  first version's engine: it reproduces that version's results to round-off,
  and it is the one engine that takes the discontinuous Coulomb friction.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["SOLVERS", "DEFAULT_SOLVER", "DEFAULT_RTOL", "DEFAULT_ATOL", "DEFAULT_MAX_STEPS", "DEFAULT_DT0", "ADJOINTS",
           "Adaptive", "FixedStep", "resolve_solver"]

SOLVERS = ("tsit5", "dopri5", "dopri8", "kvaerno5", "rk4")
"""Solver names: four diffrax solvers under error control, and the fixed-step RK4."""

DEFAULT_SOLVER = "tsit5"
DEFAULT_RTOL = 1e-6
DEFAULT_ATOL = 1e-6
"""The default engine: Tsit5 at rtol = atol = 1e-6, the loosest tolerance at
which rms_e lies within 1e-3 of a Dopri8 reference on both benchmarks of
``experiments/convergence.py`` (64 cases each;
``results/convergence/convergence.json``, read in docs/engine.md, "Defaults")."""
DEFAULT_MAX_STEPS = 100_000
DEFAULT_DT0 = 1e-6
"""The initial step [s] of an adaptive run when dt is None.  The PI controller
grows a step at most tenfold per step, so the run reaches its working step
(10-100 us on the benchmarks) within a few steps.  (diffrax's own initial-step
estimate is not used: its reverse-mode derivative is NaN on this loop.)"""
ADJOINTS = ("reverse", "forward")
"""How gradients pass through an adaptive solve: "reverse" (checkpointed
reverse mode, memory O(log max_steps) states per case) or "forward"
(``jax.jvp``/``jacfwd``, one tangent per input).  Each supports only its own mode."""

from ._integrators import STAGES  # noqa: E402  (the RK4 stage layouts)


def _diffrax_solver(name: str):
    import diffrax as dfx

    return {"tsit5": dfx.Tsit5, "dopri5": dfx.Dopri5, "dopri8": dfx.Dopri8, "kvaerno5": dfx.Kvaerno5}[name]()


@dataclass(frozen=True)
class FixedStep:
    """Classical RK4 at a fixed step dt [s]; ``stages`` lays out its four stages
    ("scan": shortest compile; "unrolled": fused by XLA, faster per step)."""

    dt: float
    stages: str = "scan"

    name = "rk4"
    adaptive = False


@dataclass(frozen=True)
class Adaptive:
    """A diffrax solver under PI step-size control (static configuration).

    method: a name of :data:`SOLVERS` or a diffrax ``AbstractAdaptiveSolver`` instance.
    rtol, atol: relative tolerance, and absolute tolerance in units of each
      state component's typical magnitude.
    dt0: initial step [s] (default :data:`DEFAULT_DT0`).
    max_steps: step budget (accepted + rejected) over the horizon; with
      sampled-data control each control interval gets its share.
    pcoeff, icoeff: the step-size controller's PI coefficients.
    adjoint: :data:`ADJOINTS`.
    stages: the fused engine's stage layout (:data:`STAGES`): "scan"
      (default: the law appears once in the program, about half the
      compile) or "unrolled" (XLA fuses across the stages: ~1.6x faster per
      step in a refilled batch).  ``run_batch(stages="auto")`` picks by the
      batch's size; ``diffeqsolve`` lays out its own.
    """

    method: Any = DEFAULT_SOLVER
    rtol: float = DEFAULT_RTOL
    atol: float = DEFAULT_ATOL
    dt0: float = DEFAULT_DT0
    max_steps: int = DEFAULT_MAX_STEPS
    pcoeff: float = 0.4
    icoeff: float = 0.3
    adjoint: str = "reverse"
    stages: str = "scan"

    adaptive = True

    @property
    def name(self) -> str:
        return self.method if isinstance(self.method, str) else type(self.method).__name__.lower()

    def solver(self):
        """The diffrax solver instance, its Runge-Kutta stages laid out for this adjoint.

        Forward mode (and plain runs) loop over the stages with ``lax.while_loop``;
        reverse mode needs diffrax's checkpointed loop, which it differentiates.
        """
        import equinox as eqx

        solver = _diffrax_solver(self.method) if isinstance(self.method, str) else self.method
        if getattr(solver, "scan_kind", "unset") is None:
            kind = "lax" if self.adjoint == "forward" else "checkpointed"
            solver = eqx.tree_at(lambda s: s.scan_kind, solver, kind, is_leaf=lambda x: x is None)
        return solver

    def fused_tableau(self):
        """The tableau the fused engine steps with, or None where ``diffeqsolve`` runs.

        The fused engine (``ehs_jax.numerics._erk``) takes an explicit FSAL
        Runge-Kutta tableau ("tsit5", "dopri5", "dopri8", or such a diffrax
        solver) and forward-mode or no differentiation; reverse mode
        ("reverse") and other solvers run under ``diffeqsolve``.
        """
        if self.adjoint != "forward":
            return None
        from ._erk import tableau_of

        return tableau_of(_diffrax_solver(self.method) if isinstance(self.method, str) else self.method)

    def adjoint_object(self):
        import diffrax as dfx

        return dfx.ForwardMode() if self.adjoint == "forward" else dfx.RecursiveCheckpointAdjoint()


def _positive(name: str, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number > 0, got {value!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


def fixed_step_dt(solver: Any, dt: float | None, default: float) -> float | None:
    """The run's dt: ``default`` (a benchmark's fixed step) for an "rk4" run given none, else ``dt``."""
    if dt is None and isinstance(solver, str) and solver.lower() == "rk4":
        return default
    return dt


def resolve_solver(solver: Any = DEFAULT_SOLVER, *, rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                   dt: float | None = None, max_steps: int = DEFAULT_MAX_STEPS, t_final: float,
                   stages: str = "scan", adjoint: str = "reverse",
                   control_dt: float | None = None) -> Adaptive | FixedStep:
    """Check the numerics of a run and return its strategy.

    ``solver`` is a name of :data:`SOLVERS`, a diffrax adaptive solver
    instance (with rtol, atol, dt, max_steps, stages as given), or the
    numerics as one object: an :class:`Adaptive` or a :class:`FixedStep`,
    which carries its own tolerances, steps and budget (then rtol, atol, dt
    and max_steps must be left at their defaults; the adjoint is the
    caller's, which knows how the run is differentiated).

    Raises ValueError for an unknown solver, rtol or atol <= 0, an "rk4"
    without a dt, an rk4 dt that does not divide the horizon (checked by the
    caller), an adaptive step budget that cannot cover the horizon at the
    initial step dt, or numerics given both as an object and as keywords.
    """
    if isinstance(solver, (Adaptive, FixedStep)):
        given = [name for name, value, default in (("rtol", rtol, DEFAULT_RTOL), ("atol", atol, DEFAULT_ATOL),
                                                   ("dt", dt, None), ("max_steps", max_steps, DEFAULT_MAX_STEPS))
                 if value != default]
        if given:
            raise ValueError(f"solver={solver!r} carries its own numerics: leave {', '.join(given)} at their "
                             "defaults, or pass the solver by name")
        if isinstance(solver, FixedStep):
            return resolve_solver("rk4", dt=solver.dt, t_final=t_final, stages=solver.stages)
        # the default initial step is grown from, not a step the budget must cover
        first = None if solver.dt0 == DEFAULT_DT0 else solver.dt0
        resolved = resolve_solver(solver.method, rtol=solver.rtol, atol=solver.atol, dt=first,
                                  max_steps=solver.max_steps, t_final=t_final, adjoint=adjoint, control_dt=control_dt)
        if solver.stages not in STAGES:
            raise ValueError(f"Adaptive.stages must be one of {STAGES}, got {solver.stages!r}")
        return dataclasses.replace(resolved, pcoeff=float(solver.pcoeff), icoeff=float(solver.icoeff),
                                   stages=solver.stages)
    if isinstance(solver, str):
        name = solver.lower()
        if name not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS} or a diffrax adaptive solver, got {solver!r}")
    else:
        import diffrax as dfx

        if not isinstance(solver, dfx.AbstractAdaptiveSolver):
            raise ValueError(f"solver must be one of {SOLVERS} or a diffrax AbstractAdaptiveSolver instance, "
                             f"got {solver!r}")
        name = solver
    if stages not in STAGES:
        raise ValueError(f"stages must be one of {STAGES}, got {stages!r}")
    if name == "rk4":
        if dt is None:
            raise ValueError("solver='rk4' needs dt, its fixed step [s]")
        return FixedStep(_positive("dt", dt), stages)
    rtol, atol = _positive("rtol", rtol), _positive("atol", atol)
    if adjoint not in ADJOINTS:
        raise ValueError(f"adjoint must be one of {ADJOINTS}, got {adjoint!r}")
    if not isinstance(max_steps, (int, np.integer)) or isinstance(max_steps, bool) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    if dt is not None:
        dt0 = _positive("dt", dt)
        span = t_final if control_dt is None else control_dt
        budget = max_steps if control_dt is None else max_steps // max(int(round(t_final / control_dt)), 1)
        first = dt0 if control_dt is None else min(dt0, control_dt)
        if budget * first < span * (1 - 1e-12):
            where = "the horizon" if control_dt is None else "a control interval"
            raise ValueError(f"max_steps = {max_steps} cannot cover {where} ({span:g} s) at the initial step "
                             f"dt = {dt0:g} s ({budget} steps of it reach {budget * first:g} s); raise max_steps "
                             "or dt")
    return Adaptive(name, rtol, atol, DEFAULT_DT0 if dt is None else dt0, int(max_steps), adjoint=adjoint,
                    stages=stages)
