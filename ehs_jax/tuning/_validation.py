"""Validation of tuned gains on held-out cases: back-off toward the start, and the best validated step."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..studies._batch import MATCHED, Scenario, counted_current, run_batch, summarize
from ..studies._setup import Setup, default_setup
from ..studies._cases import Cases
from ..simulation import CaseMetrics
from ..numerics._solvers import DEFAULT_ATOL, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER
from ._train import TuneResult

__all__ = ["heldout_summary", "Validation", "back_off", "select_validated"]


def heldout_summary(metrics: CaseMetrics) -> dict:
    """mean_rms_e, p95_rms_e, max_rms_e [m], max_u [A], max_sat_frac (the largest fraction of a run at or
    beyond the counted current) and max_pressure (max |P_L| / stall pressure, CaseMetrics) over the cases
    that reached t_final (None if none); n_diverged (DIVERGED), n_max_steps (stopped by the integrator's
    step budget), n_failed (every case that did not reach t_final), n."""
    s = summarize(metrics)
    return {"mean_rms_e": s["rms_e"]["mean"], "p95_rms_e": s["rms_e"]["p95"], "max_rms_e": s["rms_e"]["max"],
            "max_u": s["max_u"]["max"], "max_sat_frac": s["sat_frac"]["max"], "max_pressure": s["max_pressure"]["max"],
            "n_diverged": s["diverged"],
            "n_max_steps": s["max_steps"], "n_failed": int(np.sum(np.asarray(metrics.failed))), "n": s["n"]}


class Validation(NamedTuple):
    """The gains a validation batch chose (:func:`back_off`, :func:`select_validated`) and what each candidate gave.

    fraction: of the tuned step (back_off), or None.  step: the training step
    whose trial point was chosen (select_validated), or None.
    """

    gains: Any
    fraction: float | None
    tried: list  # [{fraction or step, **heldout_summary}]
    step: int | None = None


class _Run(NamedTuple):
    """How a validation batch is run: :func:`~ehs_jax.run_batch`'s options."""

    setup: Setup | None
    scenario: Scenario
    t_final: float | None
    t_settle: float | None
    solver: Any
    rtol: float
    atol: float
    dt: float | None
    max_steps: int
    progress: bool


def _validator(result: "TuneResult", cases: Cases, u_limit: float | None, allow_diverged: str,
               max_saturation: float, run: _Run, start_label: dict):
    """(evaluate(gains, **label) -> summary, holds(summary) -> bool, tried list, start summary or None).

    The starting gains are evaluated first, labelled ``start_label``, where
    ``allow_diverged="start"`` needs their failures.
    """
    u_limit = counted_current(u_limit, scenario=run.scenario, setup=default_setup() if run.setup is None else run.setup)
    if allow_diverged not in ("none", "start"):
        raise ValueError(f"allow_diverged must be 'none' or 'start', got {allow_diverged!r}")
    if not 0 <= max_saturation <= 1:
        raise ValueError(f"max_saturation must be a fraction of the run in [0, 1], got {max_saturation!r}")
    controller = result.controller
    tried = []

    def evaluate(gains, **label):
        res = run_batch(cases, controller, gains=gains, u_limit=u_limit, **run._asdict())
        tried.append({**label, **heldout_summary(res.metrics)})
        return tried[-1]

    start = evaluate(result.initial_gains, **start_label) if allow_diverged == "start" else None
    allowed = 0 if start is None else start["n_failed"]

    def holds(summary):
        # under a clip at u_limit, max |u| <= u_limit always holds: the time at the rail is what is left to check
        return (summary["n_failed"] <= allowed and summary["max_u"] is not None and summary["max_u"] <= u_limit
                and summary["max_sat_frac"] <= max_saturation)

    return evaluate, holds, tried, start


def back_off(result: "TuneResult", cases: Cases, *, fractions=(1.0, 0.9, 0.8, 0.7, 0.6, 0.5),
             u_limit: float | None = None, allow_diverged: str = "none", max_saturation: float = 0.0,
             setup: Setup | None = None, scenario: Scenario = MATCHED, t_final: float | None = None,
             t_settle: float | None = None, solver=DEFAULT_SOLVER, rtol: float = DEFAULT_RTOL,
             atol: float = DEFAULT_ATOL, dt: float | None = None, max_steps: int = DEFAULT_MAX_STEPS,
             progress: bool = False) -> Validation:
    """Step back from the tuned point toward the start until a validation batch holds.

    A finite training batch cannot reveal the rare case that the tuned gains
    make too stiff for dt.  For each fraction s (largest first) this runs
    ``cases`` (a validation batch disjoint from any held-out one) with the
    gains at p0 + s (p - p0) in the tuning space and returns the first with no
    DIVERGED case, max |u| <= u_limit (default
    :func:`~ehs_jax.counted_current`) and no case at or beyond u_limit for
    more than ``max_saturation`` of its run (0: never, for a positive time;
    under a clip at u_limit this is what tells a railing loop).  ``fraction`` is None (and ``gains``
    the starting gains) if none qualifies.  ``allow_diverged="start"`` tolerates as
    many DIVERGED validation cases as the starting gains have (a baseline
    that already fails on some plants), evaluated first and listed in
    ``tried`` as fraction 0.  setup, scenario, t_final, t_settle, the numerics
    and progress: how the batch runs, as in :func:`~ehs_jax.run_batch`.
    """
    run = _Run(setup, scenario, t_final, t_settle, solver, rtol, atol, dt, max_steps, progress)
    evaluate, holds, tried, _ = _validator(result, cases, u_limit, allow_diverged, max_saturation, run,
                                           {"fraction": 0.0})
    space, base = result.space, result.initial_gains
    p0, p1 = space.encode(base), {k: jnp.asarray(v) for k, v in result.params.items()}
    if all(np.array_equal(p0[k], p1[k]) for k in p0):
        fractions = tuple(fractions)[:1]  # no step was taken: every fraction is the start
    for s in fractions:
        gains = jax.device_get(space.decode({k: p0[k] + s * (p1[k] - p0[k]) for k in p0}, base))
        if holds(evaluate(gains, fraction=float(s))):
            return Validation(gains, float(s), tried)
    return Validation(base, None, tried)


def select_validated(result: "TuneResult", cases: Cases, *, n_best: int = 3, u_limit: float | None = None,
                     allow_diverged: str = "none", max_saturation: float = 0.0, setup: Setup | None = None,
                     scenario: Scenario = MATCHED, t_final: float | None = None, t_settle: float | None = None,
                     solver=DEFAULT_SOLVER, rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                     dt: float | None = None, max_steps: int = DEFAULT_MAX_STEPS, progress: bool = False) -> Validation:
    """Among the run's best trial points, the one a validation batch rates best.

    Fresh batches make the training loss noisy, and the peak-current terms
    make the last iterate wander, so the last point is not always the best
    one visited.  This validates the starting gains (step 0), the final
    accepted point and the ``n_best`` accepted trial points of lowest
    training loss on ``cases`` (a batch disjoint from the held-out one) and
    returns the one of lowest mean rms_e among those that hold (as in
    :func:`back_off`): step 0 and the starting gains where no step improves
    on them; ``gains`` is None if none holds.  ``tried`` lists each with its
    ``step``.  The batch runs as in :func:`back_off`.
    """
    if not isinstance(n_best, int) or n_best < 1:
        raise ValueError(f"n_best must be a positive int, got {n_best!r}")
    run = _Run(setup, scenario, t_final, t_settle, solver, rtol, atol, dt, max_steps, progress)
    evaluate, holds, tried, start = _validator(result, cases, u_limit, allow_diverged, max_saturation, run,
                                               {"step": 0, "fraction": 0.0})
    if start is None:
        start = evaluate(result.initial_gains, step=0, fraction=0.0)
    accepted = np.flatnonzero(result.accepted)
    order = accepted[np.argsort(result.loss[accepted], kind="stable")][:n_best]
    steps = list(dict.fromkeys([int(i) for i in order] + ([int(accepted[-1])] if accepted.size else [])))
    # step 0's trial point is the start itself (up to the space's round trip): validated once, as the start
    candidates = [(0, result.initial_gains, start)]
    for i in steps:
        if i != 0:
            gains = result.gains_at(i)
            candidates.append((i, gains, evaluate(gains, step=i)))
    held = [c for c in candidates if holds(c[2]) and c[2]["mean_rms_e"] is not None]
    step, gains, _ = min(held, key=lambda c: c[2]["mean_rms_e"], default=(None, None, None))
    return Validation(gains, None, tried, step)
