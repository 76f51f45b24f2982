"""Gradient-based gain tuning against batches of uncertain plants.

:func:`tune` runs optax gradient descent on the closed-loop loss of
:class:`TuneLoss` over fresh mini-batches of uncertain cases (one batch per
step, drawn from a key stream), with the gradient taken through the whole
simulation by forward mode (``jvp`` over the ~15 tuning parameters) or by
checkpointed reverse mode.

Parameterization (:class:`GainSpace`): in SI the balanced ARC gains span some
40 decades (w3 ~ 1e-16, gamma3 ~ 1e22), so each positive gain g is tuned as
p = log(g / scale) around a scale of its own magnitude; a gain whose initial
value may be 0 (k_I, the PID's k_d) is tuned linearly, g = scale * p, and
projected onto p >= 0 after each step.

Stiffness: gains that make the loop too stiff for dt diverge (design notes
§3).  A step whose batch diverges or whose loss or gradient is not finite is
rejected and retried from the last accepted point with half the step (a
backtracking line search along the optimizer's update; after an accepted
step the scale doubles back toward 1), so the tuned gains are always ones
that ran.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from ._progress import progress_bar
from .batch import Scenario, _batch_on, _run_case, prepare_batch, summarize
from .benchmark import Benchmark, default_benchmark
from .cases import Cases, case_count, sample_cases
from .devices import case_sharding, fetch, per_device, place, replicate
from .distributed import is_main
from .io import atomic_path, params_to_dict, write_json_atomic
from .controller import Controller, resolve_controller
from .params import ARCGains, PIDGains
from .solvers import DEFAULT_ATOL, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER
from .loop import _with_fields
from .solution import CaseMetrics

__all__ = ["GainSpace", "gain_space", "GRADIENT_MODES", "REVERSE_FROM_CASES", "LossProgram",
           "loss_program", "BackOff", "back_off", "select_validated", "TuneLoss", "PeakScreen", "TuneResult", "tune", "tuning_cases", "TUNING",
           "gains_to_dict", "gains_from_dict", "save_gains", "load_gains", "heldout_summary"]

Array = Any


TUNING = Scenario("tuning")
"""The tuning benchmark's loop: reduced valve, Coulomb friction in the true
plant, continuous control and no clipping, so that |u| <= u_max is a property
of the gains (penalized in the loss, checked on held-out cases), not of a clip."""


def tuning_cases(key: Array, n: int, *, amplitude: float = 1.4, band=(2.0, 20.0), **kw) -> Cases:
    """The tuning benchmark's cases: theta uniform over Omega_theta, d = d_n + a sin(w t + phi).

    a uniform in [0, amplitude) [m/s^2], w uniform in ``band`` [rad/s], phi
    uniform; the plant starts at rest with theta_hat(0) the model's.  Other
    keywords go to :func:`~ehs_jax.sample_cases`.
    """
    kw = {"x0_spread": (0.0, 0.0, 0.0, 0.0), "theta_hat0": "nominal", **kw}
    return sample_cases(key, n, disturbance="sinusoid", n_tones=1, amplitude=amplitude, band=band, **kw)


# ------------------------------------------------------------------ parameters

@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Which gains are tuned and how; static (hashable) configuration.

    law: the :class:`~ehs_jax.Controller` whose gains these are (its ``gains_type``).
    specs: ((name, scale, log), ...): gain = scale * exp(p) when log, else
      scale * p with p >= 0.  Gains not named are frozen at their base values.
    """

    law: Controller
    specs: tuple

    @property
    def names(self) -> tuple:
        return tuple(name for name, _, _ in self.specs)

    def encode(self, gains) -> dict:
        """Unconstrained parameters {name: array} of ``gains`` (traceable; see :meth:`check`)."""
        p = {}
        for name, scale, log in self.specs:
            value = jnp.asarray(getattr(gains, name), jnp.result_type(float)) / jnp.asarray(scale)
            p[name] = jnp.log(value) if log else value
        return p

    def check(self, gains) -> None:
        """Raise ValueError if a log-parameterized gain of ``gains`` is not > 0."""
        for name, _, log in self.specs:
            if log and not np.all(np.asarray(getattr(gains, name)) > 0):
                raise ValueError(f"{name} = {getattr(gains, name)!r} is log-parameterized and must be > 0; "
                                 f"tune it linearly (scales/params of gain_space) or start it above 0")

    def decode(self, p: dict, base):
        """``base`` with the tuned fields replaced by those of p (traceable, no validation)."""
        changes = {name: (jnp.exp(p[name]) if log else p[name]) * jnp.asarray(scale)
                   for name, scale, log in self.specs}
        return _with_fields(base, **changes)

    def project(self, p: dict) -> dict:
        """Linear parameters clipped to p >= 0 (the gains they encode are nonnegative)."""
        return {name: (p[name] if log else jnp.maximum(p[name], 0.0)) for name, _, log in self.specs}


def gain_space(controller="arc", *, params=None, freeze=(), scales: dict | None = None) -> GainSpace:
    """The tuning space of a controller (name, :class:`~ehs_jax.ARCConfig` or :class:`~ehs_jax.Controller`),
    from its ``tunable`` table.

    Args:
      params: the gains to tune (default the controller's ``default_tuned``:
        ARC's kp, kI, k2-k4, w2-w4, eps2-eps4 and gamma; PID's kp, ki, kd,
        kff); ``filter_pole`` and the practical robust gains k2s-k4s may be
        added for ARC.
      freeze: names removed from ``params``.
      scales: {name: scale} overriding the default scale (the magnitude around
        which a gain is tuned).
    """
    law, _ = resolve_controller(controller)
    table, default = law.tunable, law.default_tuned
    names = tuple(default if params is None else params)
    for name in (*names, *freeze, *(scales or {})):
        if name not in table:
            raise ValueError(f"{name!r} is not a tunable {law.name.upper()} gain; choose from {sorted(table)}")
    names = tuple(n for n in names if n not in set(freeze))
    if not names:
        raise ValueError("nothing to tune: every parameter is frozen")
    scales = scales or {}
    specs = tuple((n, _hashable(scales.get(n, table[n][0])), table[n][1]) for n in names)
    return GainSpace(law, specs)


def _hashable(scale):
    return tuple(float(s) for s in np.ravel(scale)) if np.ndim(scale) else float(scale)


# ------------------------------------------------------------------ loss

def _check_pressure_limit(owner: str, limit) -> None:
    if limit is not None and not 0 < limit < 1:
        raise ValueError(f"{owner}.pressure_limit must be in (0, 1) (a fraction of the stall pressure), got {limit!r}")


def _pressure_excess(m: CaseMetrics, limit: float) -> Array:
    """(n,) max(max_pressure - limit, 0) / (1 - limit): 1 where |P_L| reached P_s; 0 for DIVERGED cases."""
    return jnp.where(m.failed, 0.0, jnp.maximum(m.max_pressure - limit, 0.0) / (1.0 - limit))


class TuneLoss(NamedTuple):
    """The tuning loss over a batch of cases, in micrometres of tracking error.

    loss = R(rms_e) / e_scale + e_scale-free penalties, with
      reduction R: "mean", "cvar" (mean of the worst 1 - alpha fraction of
        cases) or "max" over the batch of rms_e after t_settle;
      effort * mean(rms_u / u_limit);
      saturation * mean(u_excess / u_limit), u_excess the RMS of
        max(|u| - u_limit, 0) (zero while u stays in range);
      bound * log(eps_V / lambda_V relative to the initial gains): Theorem 1's
        ultimate bound on V4, tightened along with the measured error (ARC only);
      peak * max over the batch of max(max|u| - u_limit, 0) / u_limit: the
        worst case's peak current, which the RMS-type saturation term lets
        through (it is brief);
      pressure * mean(max(max_pressure - pressure_limit, 0) / (1 - pressure_limit)),
        max_pressure the run's max |P_L| / stall pressure (P_s for the paper's plant): keeps the actuator's force
        headroom (near P_s the loop stiffens and diverges at the benchmark's dt).
    A failed case (DIVERGED, or stopped by the integrator: MAX_STEPS,
    STEP_FAILED) enters R with rms_e = ``diverged_rms`` [m], a constant (no
    gradient: its truncated run says nothing about the gains); whether a step
    with such cases is accepted at all is :func:`tune`'s ``max_diverged``.
    The optimizer descends log(loss), so its gradients are scale-free.
    """

    reduction: str = "mean"
    alpha: float = 0.9
    effort: float = 0.0
    saturation: float = 1e3
    bound: float = 0.0
    e_scale: float = 1e-6
    peak: float = 0.0
    diverged_rms: float = 1e-2
    pressure: float = 0.0
    pressure_limit: float = 0.9

    def validate(self, controller="arc") -> None:
        """Raise ValueError for a bad option, or a term the controller (name or object) does not define."""
        if self.reduction not in ("mean", "cvar", "max"):
            raise ValueError(f"TuneLoss.reduction must be 'mean', 'cvar' or 'max', got {self.reduction!r}")
        if not 0 <= self.alpha < 1:
            raise ValueError(f"TuneLoss.alpha must be in [0, 1), got {self.alpha!r}")
        for name in ("effort", "saturation", "bound", "peak", "pressure"):
            if getattr(self, name) < 0:
                raise ValueError(f"TuneLoss.{name} must be >= 0, got {getattr(self, name)!r}")
        _check_pressure_limit("TuneLoss", self.pressure_limit)
        for name in ("e_scale", "diverged_rms"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TuneLoss.{name} must be > 0, got {getattr(self, name)!r}")
        law, _ = resolve_controller(controller)
        if self.bound and not law.has_lyapunov:
            raise ValueError(f"TuneLoss.bound applies to laws with Theorem 1's bound (the ARC family); "
                             f"{law.name!r} has none")

    def reduce(self, rms_e: Array) -> Array:
        """R(rms_e) over the case axis."""
        if self.reduction == "mean":
            return jnp.mean(rms_e)
        if self.reduction == "max":
            return jnp.max(rms_e)
        k = max(1, int(np.ceil((1 - self.alpha) * rms_e.shape[0])))
        return jnp.mean(jax.lax.top_k(rms_e, k)[0])

    def terms(self, m: CaseMetrics, gains, gains0, u_limit: float) -> dict:
        """{name: scalar} of the loss's parts; "total" is their sum."""
        diverged = m.failed
        rms_e = jnp.where(diverged, jnp.asarray(self.diverged_rms, m.rms_e.dtype), m.rms_e)
        out = {"error": self.reduce(rms_e) / self.e_scale}
        if self.effort:
            out["effort"] = self.effort * jnp.mean(m.rms_u) / u_limit
        if self.saturation:
            out["saturation"] = self.saturation * jnp.mean(m.u_excess) / u_limit
        if self.peak:
            out["peak"] = self.peak * jnp.max(jnp.maximum(m.max_u - u_limit, 0.0)) / u_limit
        if self.pressure:
            out["pressure"] = self.pressure * jnp.mean(_pressure_excess(m, self.pressure_limit))
        if self.bound:
            ratio = (gains.eps_V / gains.lambda_V) / (gains0.eps_V / gains0.lambda_V)
            out["bound"] = self.bound * jnp.log(ratio)
        out["total"] = sum(out.values())
        return out


class PeakScreen(NamedTuple):
    """The worst start-up peaks of many cases, as a term of :func:`tune`'s loss.

    The held-out requirement max |u| <= u_max is a maximum over ~1000 plants,
    and in the tuning benchmark the peaks occur in the first ~0.1 s (the
    plant starts at rest, unloaded, against d_n and the model mismatch;
    docs/history.md, "Gain tuning").  The largest peak of a training batch
    of n cases sits near the n/(n + 1) quantile of the peaks, far below the
    held-out maximum for a small batch.  So each step also runs
    ``cases`` fresh cases over ``t_final`` (primal only, cheap at this
    horizon), and the ``top_k`` cases of largest score
    max|u| / u_limit + pressure excess enter the loss, with gradient, as

      weight * mean over the top_k of [max(max|u| - u_limit, 0) / u_limit
                                       + max(max_pressure - pressure_limit, 0) / (1 - pressure_limit)].

    The pressure part (``pressure_limit`` None: none) watches the same
    start-up from the actuator's side: at the heavy-load, large-|d_n| corner
    of Omega_theta the planned catch-up of trajectory initialization can ask
    for more force than A P_s; there |P_L| -> P_s, the law's inversion of
    the valve's vanishing flow gain stiffens the loop, and the run diverges
    at the benchmark's dt.

    Screened cases that diverge reject the trial (as the batch's do), beyond
    a tolerance: as many as the starting gains have on the same pool (a pool
    of ~1000 plants reaches that corner, where the design notes' gains
    themselves diverge on a few), or ``max_diverged``'s fraction of the
    batch, if more.
    """

    cases: int = 1024
    t_final: float = 0.1
    top_k: int = 8
    weight: float = 100.0
    pressure_limit: float | None = 0.9

    def validate(self) -> None:
        """Raise ValueError for a bad option (the screen's terms fit every controller)."""
        for name in ("cases", "top_k"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"PeakScreen.{name} must be a positive int, got {value!r}")
        if self.top_k > self.cases:
            raise ValueError(f"PeakScreen.top_k = {self.top_k} exceeds its {self.cases} screened cases")
        if not self.t_final > 0:
            raise ValueError(f"PeakScreen.t_final must be > 0 [s], got {self.t_final!r}")
        if self.weight < 0:
            raise ValueError(f"PeakScreen.weight must be >= 0, got {self.weight!r}")
        _check_pressure_limit("PeakScreen", self.pressure_limit)

    def _pressure(self, m: CaseMetrics):
        return 0.0 if self.pressure_limit is None else _pressure_excess(m, self.pressure_limit)

    def score(self, m: CaseMetrics, u_limit: float) -> Array:
        """(n,) what ranks the pool: max|u| / u_limit + pressure excess; -inf for DIVERGED cases."""
        return jnp.where(m.failed, -jnp.inf, m.max_u / u_limit + self._pressure(m))

    def terms(self, m: CaseMetrics, gains, gains0, u_limit: float) -> dict:
        """{"screen_peak", "total"} on the top_k cases' metrics (a diverged run's peaks count 0)."""
        current = jnp.where(m.failed, 0.0, jnp.maximum(m.max_u - u_limit, 0.0)) / u_limit
        value = self.weight * jnp.mean(current + self._pressure(m))
        return {"screen_peak": value, "total": value}


# ------------------------------------------------------------------ gains I/O

def gains_to_dict(gains) -> dict:
    """{field: float (gamma: list of 3)} of :class:`ARCGains` or :class:`PIDGains`."""
    return params_to_dict(gains)


def gains_from_dict(data: dict):
    """:class:`ARCGains` or :class:`PIDGains` (told apart by their keys) from :func:`gains_to_dict`'s mapping."""
    arc = {f.name for f in dataclasses.fields(ARCGains)}
    pid = {f.name for f in dataclasses.fields(PIDGains)}
    keys = set(data)
    if keys and keys <= pid and keys - arc:
        cls = PIDGains
    elif keys and keys <= arc:
        cls = ARCGains
    else:
        raise ValueError(f"not a mapping of ARCGains or PIDGains fields: {sorted(keys)}")
    return cls(**{k: (np.asarray(v, float) if isinstance(v, list) else float(v)) for k, v in data.items()})


def save_gains(path, gains) -> None:
    """Write gains as JSON (atomically); :func:`load_gains` reads them back."""
    write_json_atomic(Path(path), {"type": type(gains).__name__, "gains": gains_to_dict(gains)})


def load_gains(path):
    """:class:`ARCGains` / :class:`PIDGains` from :func:`save_gains`' file or a tune.json gains mapping."""
    data = json.loads(Path(path).read_text())
    return gains_from_dict(data["gains"] if "type" in data else data)


def heldout_summary(metrics: CaseMetrics) -> dict:
    """mean_rms_e, p95_rms_e, max_rms_e [m], max_u [A] and max_pressure (max |P_L| / stall pressure, CaseMetrics) over the cases
    that reached t_final (None if none); n_unstable (DIVERGED), n_max_steps (stopped by the integrator's
    step budget), n_failed (every case that did not reach t_final), n."""
    s = summarize(metrics)
    return {"mean_rms_e": s["rms_e"]["mean"], "p95_rms_e": s["rms_e"]["p95"], "max_rms_e": s["rms_e"]["max"],
            "max_u": s["max_u"]["max"], "max_pressure": s["max_pressure"]["max"], "n_unstable": s["unstable"],
            "n_max_steps": s["max_steps"], "n_failed": int(np.sum(np.asarray(metrics.failed))), "n": s["n"]}


# ------------------------------------------------------------------ safety back-off

class BackOff(NamedTuple):
    """Result of :func:`back_off` / :func:`select_validated`: the gains chosen and what each candidate gave.

    fraction: of the tuned step (back_off), or None.  step: the training step
    whose trial point was chosen (select_validated), or None.
    """

    gains: Any
    fraction: float | None
    tried: list  # [{fraction or step, **heldout_summary}]
    step: int | None = None


def _validator(result: "TuneResult", cases: Cases, u_limit: float, unstable: str, run_batch_kw: dict):
    """(evaluate(gains, **label) -> summary, holds(summary) -> bool, tried list) on a validation batch."""
    from .batch import run_batch

    if unstable not in ("none", "start"):
        raise ValueError(f"unstable must be 'none' or 'start', got {unstable!r}")
    controller = result.controller
    tried = []

    def evaluate(gains, **label):
        res = run_batch(cases, controller, gains=gains, u_limit=u_limit, **run_batch_kw)
        tried.append({**label, **heldout_summary(res.metrics)})
        return tried[-1]

    allowed = evaluate(result.initial_gains, fraction=0.0)["n_failed"] if unstable == "start" else 0

    def holds(summary):
        return summary["n_failed"] <= allowed and summary["max_u"] is not None and summary["max_u"] <= u_limit

    return evaluate, holds, tried


def back_off(result: "TuneResult", cases: Cases, *, fractions=(1.0, 0.9, 0.8, 0.7, 0.6, 0.5),
             u_limit: float = 0.03, unstable: str = "none", **run_batch_kw) -> BackOff:
    """Step back from the tuned point toward the start until a validation batch holds.

    A finite training batch cannot reveal the rare case that the tuned gains
    make too stiff for dt.  For each fraction s (largest first) this runs
    ``cases`` (a validation batch disjoint from any held-out one) with the
    gains at p0 + s (p - p0) in the tuning space and returns the first with no
    DIVERGED case and max |u| <= u_limit.  ``fraction`` is None (and ``gains``
    the starting gains) if none qualifies.  ``unstable="start"`` tolerates as
    many DIVERGED validation cases as the starting gains have (a baseline
    that already fails on some plants), evaluated first and listed in
    ``tried`` as fraction 0.  Keywords go to :func:`~ehs_jax.run_batch`
    (scenario, t_final, dt, ...).
    """
    evaluate, holds, tried = _validator(result, cases, u_limit, unstable, run_batch_kw)
    space, base = result.space, result.initial_gains
    p0, p1 = space.encode(base), {k: jnp.asarray(v) for k, v in result.params.items()}
    for s in fractions:
        gains = jax.device_get(space.decode({k: p0[k] + s * (p1[k] - p0[k]) for k in p0}, base))
        if holds(evaluate(gains, fraction=float(s))):
            return BackOff(gains, float(s), tried)
    return BackOff(base, None, tried)


def select_validated(result: "TuneResult", cases: Cases, *, n_best: int = 3, u_limit: float = 0.03,
                     unstable: str = "none", **run_batch_kw) -> BackOff:
    """Among the run's best trial points, the one a validation batch rates best.

    Fresh batches make the training loss noisy, and the peak-current terms
    make the last iterate wander, so the last point is not always the best
    one visited.  This validates the final accepted point and the
    ``n_best`` accepted trial points of lowest training loss on ``cases``
    (a batch disjoint from the held-out one) and returns the one of lowest
    mean rms_e among those that hold (as in :func:`back_off`); ``gains`` is
    None if none holds.  ``tried`` lists each with its ``step``.
    """
    if not isinstance(n_best, int) or n_best < 1:
        raise ValueError(f"n_best must be a positive int, got {n_best!r}")
    evaluate, holds, tried = _validator(result, cases, u_limit, unstable, run_batch_kw)
    accepted = np.flatnonzero(result.accepted)
    order = accepted[np.argsort(result.loss[accepted], kind="stable")][:n_best]
    steps = list(dict.fromkeys([int(i) for i in order] + ([int(accepted[-1])] if accepted.size else [])))
    best, best_step, best_rms = None, None, np.inf
    for i in steps:
        gains = result.gains_at(i)
        summary = evaluate(gains, step=i)
        if holds(summary) and summary["mean_rms_e"] is not None and summary["mean_rms_e"] < best_rms:
            best, best_step, best_rms = gains, i, summary["mean_rms_e"]
    return BackOff(best, None, tried, best_step)


# ------------------------------------------------------------------ the tuner

class TuneResult(NamedTuple):
    """Result of :func:`tune` (NumPy on the host).

    gains: the tuned gains (the last accepted point; never NaN).
    initial_gains: the starting gains.  params: {name: array} unconstrained.
    loss: (n_steps,) loss [um] of each step's batch at its trial point (NaN
      where the trial was rejected).  terms: {name: (n_steps,)} its parts.
    accepted: (n_steps,) bool.  n_rejected: rejected trials.
    grad_norm: (n_steps,) global norm of the gradient of log(loss).
    step_scale: (n_steps,) backtracking factor of each trial.
    gradient: "forward" or "reverse" (the training batch's).  wall_s: time of all steps, over every
    resumed call (compile included; runs checkpointed before this was
    recorded count from their resume).  space: the :class:`GainSpace`.
    """

    gains: Any
    initial_gains: Any
    params: dict
    loss: np.ndarray
    terms: dict
    accepted: np.ndarray
    n_rejected: int
    grad_norm: np.ndarray
    step_scale: np.ndarray
    gradient: str
    wall_s: float
    space: GainSpace
    trials: np.ndarray | None = None  # (n_steps, n_params) flat trial point of each step
    controller: Any = "arc"  # what was tuned (name, ARCConfig or Controller): what validation runs

    def gains_at(self, step: int):
        """The gains of step ``step``'s trial point (accepted or not)."""
        if self.trials is None or not 0 <= step < len(self.trials):
            raise ValueError(f"no trial point recorded for step {step!r}")
        return jax.device_get(_decode(self.space, self.initial_gains, jnp.asarray(self.trials[step])))


class _State(NamedTuple):
    """Everything a resumed run needs: the last accepted point and the pending update."""

    step: int
    p: dict
    opt_state: Any
    update: dict
    scale: float
    backtracks: int
    log: dict  # {loss, accepted, grad_norm, step_scale, term_*: list}


def _decode(space: GainSpace, base, flat):
    """The gains at flat (raveled) tuning parameters, the untuned fields those of base."""
    _, unravel = ravel_pytree(space.encode(base))
    return space.decode(unravel(flat), base)


def _loss_fn(st, init, space: GainSpace, loss, mesh, dyn, base, flat, cases: Cases):
    """The loss at flat parameters over a batch, and (terms, number of DIVERGED cases).

    loss: a :class:`TuneLoss` or :class:`PeakScreen` (anything whose
    ``terms(metrics, gains, gains0, u_limit)`` gives a dict with "total").
    The cases run on mesh's devices, one program each (:func:`~ehs_jax.per_device`).
    """
    gains = _decode(space, base, flat)
    # every case decodes its own copy of the parameters: in reverse mode the
    # cotangent of a parameter shared by a sharded batch would be summed
    # across devices at every step (a collective per step); per-case copies
    # sum once, after the loop
    copies = jnp.broadcast_to(flat, (jax.tree_util.tree_leaves(cases)[0].shape[0],) + flat.shape)

    def run(d, b, c, f):
        return jax.vmap(lambda cc, ff: _run_case(st, init, d._replace(gains=_decode(space, b, ff)), cc)[0])(c, f)

    metrics = per_device(run, mesh, shared=2)(dyn, base, cases, copies)
    terms = loss.terms(metrics, gains, base, dyn.u_limit)
    # a count (a sum), not an OR of status bits: CPU collectives of sharded batches have no OR
    n_diverged = jnp.sum(metrics.failed.astype(jnp.int32))
    return terms["total"], (terms, n_diverged)


def _value_and_grad_impl(st, init, space, loss, gradient, mesh, dyn, base, flat, cases):
    """(loss, d loss / d flat, (terms, n_diverged)) by forward or reverse mode; no gradient (None) for "primal".

    Reverse mode leaves the cases to XLA's automatic partitioning: diffrax's
    checkpointed loop cannot be traced inside ``shard_map`` (equinox's
    closure conversion rejects the per-device avals), so there the devices
    step in lockstep.
    """
    split = None if gradient == "reverse" else mesh
    fn = lambda f: _loss_fn(st, init, space, loss, split, dyn, base, f, cases)  # noqa: E731
    if gradient == "primal":
        value, aux = fn(flat)
        return value, None, aux
    if gradient == "reverse":
        (value, aux), grad = jax.value_and_grad(fn, has_aux=True)(flat)
        return value, grad, aux
    eye = jnp.eye(flat.shape[0], dtype=flat.dtype)
    # one jvp per parameter direction, batched: the forward-mode gradient
    return jax.vmap(lambda t: jax.jvp(fn, (flat,), (t,), has_aux=True), out_axes=(None, 0, None))(eye)


# static: the loop, the space, the loss, the mode and the devices; a second tune() with the same ones reuses the compilation
_value_and_grad = jax.jit(_value_and_grad_impl, static_argnums=(0, 1, 2, 3, 4, 5))


def _screen_impl(st, init, space: GainSpace, mesh, dyn, base, flat, cases: Cases) -> CaseMetrics:
    """Every case's metrics at flat parameters: :class:`PeakScreen`'s primal pass."""
    return _batch_on(st, init, mesh, dyn._replace(gains=_decode(space, base, flat)), cases)[0]


_screen = jax.jit(_screen_impl, static_argnums=(0, 1, 2, 3))

GRADIENT_MODES = ("primal", "forward", "reverse")

REVERSE_FROM_CASES = 64
"""Batch size from which ``gradient="auto"`` takes reverse mode.  Forward mode
carries one tangent per parameter, so its cost per case-step stays put while
reverse mode's falls with the batch (and reverse mode compiles longer); the
threshold is where reverse mode overtakes forward mode for the 14 ARC
parameters on the RK4 engine (experiments/benchmark.py; docs/history.md)."""


def resolve_gradient(gradient: str, n_cases: int) -> str:
    """The gradient mode for a batch of n_cases: "forward" or "reverse" as given; "auto" picks by batch size."""
    if gradient == "auto":
        return "reverse" if n_cases >= REVERSE_FROM_CASES else "forward"
    return gradient


class LossProgram(NamedTuple):
    """The batch loss of one tuning configuration, or its gradient, as :func:`tune` evaluates it.

    ``program(flat, cases) -> (loss, d loss / d flat, (terms, n_diverged))``
    with flat (n_params,) the raveled :class:`GainSpace` parameters
    (``flat0`` at the base gains), cases a batch of the size it was built
    for, loss the scalar of ``loss.terms(...)["total"]``, terms that dict,
    n_diverged the number of DIVERGED cases; the gradient is None in mode
    "primal".  ``program.metrics(flat, cases)`` gives every case's
    :class:`CaseMetrics` at flat, ``program.lower(flat, cases)`` the
    lowered program (e.g. for ``.compile().memory_analysis()``).  One
    compilation per configuration (loop, space, loss, mode) and batch shape.
    """

    st: Any           # the loop's static configuration
    init: bool        # trajectory initialization
    space: GainSpace
    loss: Any         # TuneLoss or PeakScreen
    mode: str         # "primal", "forward" or "reverse"
    mesh: Any         # the devices the cases are split over (a jax.sharding.Mesh)
    dyn: Any          # the loop's traced inputs
    base: Any         # the base gains (those at flat0; the fields outside the space stay these)
    flat0: Array
    unravel: Callable

    def _placed(self, flat, cases) -> tuple:
        """(the mesh of the devices that divide this batch, (dyn, base, flat) replicated there, the cases split)."""
        sharding = case_sharding(case_count(cases), self.mesh)
        return sharding.mesh, replicate((self.dyn, self.base, flat), sharding.mesh), place(cases, sharding)

    def _call(self, program, flat, cases):
        mesh, (dyn, base, flat), cases = self._placed(flat, cases)
        return program(self.st, self.init, self.space, self.loss, self.mode, mesh, dyn, base, flat, cases)

    def __call__(self, flat, cases):
        return self._call(_value_and_grad, flat, cases)

    def lower(self, flat, cases):
        return self._call(_value_and_grad.lower, flat, cases)

    def metrics(self, flat, cases) -> CaseMetrics:
        """Every case's metrics at flat, for a batch of any size (split over the devices that divide it)."""
        mesh, (dyn, base, flat), cases = self._placed(flat, cases)
        return _screen(self.st, self.init, self.space, mesh, dyn, base, flat, cases)


def loss_program(cases: Cases, controller="arc", mode: str = "reverse", *, gains=None,
                 setup: Benchmark | None = None, scenario: Scenario = TUNING, space: GainSpace | None = None,
                 loss: TuneLoss = TuneLoss(), t_final: float | None = None, solver=DEFAULT_SOLVER,
                 rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
                 max_steps: int = DEFAULT_MAX_STEPS, t_settle: float | None = None, u_limit: float = 0.03,
                 stages: str = "scan", devices=None) -> LossProgram:
    """The tuning loss over batches shaped like ``cases``, or its gradient: what each :func:`tune` step runs.

    Args:
      cases: a batch (only its size and structure are used; call the
        program on any batch like it).
      controller, gains, setup, scenario, space, loss, t_final, solver, rtol, atol, dt, max_steps, t_settle, u_limit: as in :func:`tune`
        (gains: the base gains, the fields outside the space; default the setup's).
      mode: "primal" (the loss only), "forward" (one jvp per parameter) or
        "reverse" (checkpointed reverse mode, memory bounded in the horizon).
      stages: the RK4 stage layout, as in :func:`~ehs_jax.run_batch`.
      devices: the cases are split over these, one program each (default
        those of ``jax.devices()`` that divide the batch size, every process's
        across processes: :func:`~ehs_jax.devices_dividing`).
    Raises:
      ValueError: for a bad mode, a space of the other controller kind or a bad loss.
    """
    if mode not in GRADIENT_MODES:
        raise ValueError(f"mode must be one of {GRADIENT_MODES}, got {mode!r}")
    setup = default_benchmark() if setup is None else setup
    space = gain_space(controller) if space is None else space
    law, _ = resolve_controller(controller)
    if space.law != law:
        raise ValueError(f"space is for {space.law.name!r} gains but controller is {controller!r}")
    loss.validate(law)
    base = gains if gains is not None else law.default_gains(setup)
    space.check(base)
    # sparse partials (prepare_batch's default) in both modes: reverse mode through them is
    # also cheaper than through the dense ones (docs/history.md)
    st, init, dyn = prepare_batch(cases, controller, gains=base, setup=setup, scenario=scenario, t_final=t_final,
                                  solver=solver, rtol=rtol, atol=atol, dt=dt, max_steps=max_steps,
                                  adjoint="reverse" if mode == "reverse" else "forward", t_settle=t_settle,
                                  u_limit=u_limit, checkpoint=mode == "reverse", check_dt=False, stages=stages)
    flat0, unravel = ravel_pytree(space.encode(base))
    mesh = case_sharding(case_count(cases), devices).mesh
    return LossProgram(st, init, space, loss, mode, mesh, dyn, base, flat0, unravel)


def _evaluator(value_and_grad, screen_parts, sampler, key, batch_size: int, max_diverged: int, start,
               u_limit: float):
    """evaluate(trial, step) -> (loss, d loss / d trial, terms, divergence within tolerance?).

    The step's batch is ``sampler(fold_in(key, step), batch_size)``; a
    :class:`PeakScreen` (screen_parts = (screen, run, value_and_grad)) adds
    its term on the top_k of ``sampler(fold_in(fold_in(key, step), 1), cases)``
    and tolerates as many DIVERGED screened cases as ``start`` (the starting
    point) has on the same pool, or the batch's tolerated fraction if more.
    """
    if screen_parts is not None:  # every program places its cases on its devices
        screen, screen_run, screen_grad = screen_parts
        allowed = (max_diverged * screen.cases) // batch_size  # the batch's tolerated fraction

    def evaluate(trial, step):
        k = jax.random.fold_in(key, step)
        value, grad, (terms, n_diverged) = fetch(value_and_grad(trial, sampler(k, batch_size)))
        terms, ok = dict(terms), int(n_diverged) <= max_diverged
        if screen_parts is None or not ok or not np.isfinite(value):  # a rejected trial needs no screen
            return value, grad, terms, ok
        pool = sampler(jax.random.fold_in(k, 1), screen.cases)
        m = fetch(screen_run(trial, pool))
        diverged = np.asarray(m.failed)
        # a pool of ~1000 plants reaches the corner of Omega_theta (heavy load, large |d_n|) where the
        # starting gains themselves diverge on a few: tuning may not add to those
        n_start = int(np.sum(fetch(screen_run(start, pool)).failed)) if np.any(diverged) else 0
        top = np.argsort(np.asarray(screen.score(m, u_limit)), kind="stable")[::-1][:screen.top_k]
        peak, peak_grad, _ = fetch(screen_grad(trial, pool.take(top)))
        terms["screen_peak"], terms["total"] = peak, terms["total"] + peak
        return value + peak, grad + peak_grad, terms, ok and int(np.sum(diverged)) <= max(allowed, n_start)

    return evaluate


def _config(controller, space, loss, batch_size, learning_rate, clip_norm, gradient, key, t_final, numerics: dict,
            scenario, gains0) -> dict:
    """What a checkpoint must match to be resumed."""
    return {"controller": controller if isinstance(controller, str) else repr(controller),
            "space": [list(s) if not isinstance(s, tuple) else [s[0], s[1], s[2]] for s in space.specs],
            "loss": loss._asdict(), "batch_size": batch_size, "learning_rate": learning_rate,
            "clip_norm": clip_norm, "gradient": gradient, "t_final": t_final, "numerics": numerics,
            "scenario": scenario._asdict(), "initial_gains": gains_to_dict(gains0),
            "key": np.asarray(jax.random.key_data(key)).tolist()}


def _save_checkpoint(path: Path, state: _State, config: dict) -> None:
    leaves = jax.tree_util.tree_leaves((state.p, state.opt_state, state.update))
    arrays = {f"leaf_{i}": np.asarray(a) for i, a in enumerate(leaves)}
    meta = {"config": config, "step": state.step, "scale": state.scale, "backtracks": state.backtracks,
            "log": state.log}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, meta=np.asarray(json.dumps(meta)), **arrays)


def _load_checkpoint(path: Path, template: _State, config: dict) -> _State:
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        leaves = [jnp.asarray(data[f"leaf_{i}"]) for i in range(len(data.files) - 1)]
    if meta["config"] != json.loads(json.dumps(config)):
        raise ValueError(f"checkpoint {path} was written by a different tuning configuration; "
                         f"remove it or pass resume=False")
    treedef = jax.tree_util.tree_structure((template.p, template.opt_state, template.update))
    p, opt_state, update = jax.tree_util.tree_unflatten(treedef, leaves)
    return _State(meta["step"], p, opt_state, update, meta["scale"], meta["backtracks"], meta["log"])


def _check(n_steps, batch_size, gradient, checkpoint_every):
    for name, value in (("n_steps", n_steps), ("batch_size", batch_size), ("checkpoint_every", checkpoint_every)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if gradient not in ("auto", "forward", "reverse"):
        raise ValueError(f"gradient must be 'auto', 'forward' or 'reverse', got {gradient!r}")


def tune(key: Array, controller="arc", *, gains=None, setup: Benchmark | None = None,
         scenario: Scenario = TUNING, n_steps: int = 40, batch_size: int = 64,
         sampler: Callable[[Array, int], Cases] = tuning_cases, space: GainSpace | None = None,
         loss: TuneLoss = TuneLoss(), screen: PeakScreen | None = None, learning_rate: float = 0.1, lr_decay: float = 1.0, clip_norm: float = 1.0,
         optimizer: optax.GradientTransformation | None = None, gradient: str = "auto",
         max_backtracks: int = 6, max_diverged: int = 0, t_final: float | None = None, solver=DEFAULT_SOLVER,
         rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
         max_steps: int = DEFAULT_MAX_STEPS, t_settle: float | None = None, u_limit: float = 0.03, devices=None,
         checkpoint_path=None, checkpoint_every: int = 5, resume: bool = False,
         progress: bool = True) -> TuneResult:
    """Tune controller gains by gradient descent on a batch loss over uncertain plants.

    Args:
      key: PRNG key of the training stream; step s trains on
        ``sampler(fold_in(key, s), batch_size)``.  Validate on cases drawn from
        a different key.
      controller: "arc" (or another name of the ARC family, e.g. "drc"), "pid", an
        :class:`~ehs_jax.ARCConfig` or a :class:`~ehs_jax.Controller`.
      gains: starting gains (default the controller's ``default_gains(setup)``:
        the design notes' balanced ARC gains, or :class:`PIDGains`).
      setup, scenario, t_final, t_settle: the simulated loop, as in
        :func:`~ehs_jax.run_batch` (default the tuning benchmark: 2 s,
        errors after 1 s, :data:`TUNING`).
      solver, rtol, atol, dt, max_steps: the numerics, as in :func:`~ehs_jax.simulate`.
      n_steps: gradient evaluations (accepted or rejected).
      sampler: (key, n) -> :class:`~ehs_jax.Cases`; default :func:`tuning_cases`.
      space: :class:`GainSpace` (default :func:`gain_space` of the controller).
      loss: :class:`TuneLoss`.  u_limit: the valve's current range [A].
      screen: a :class:`PeakScreen` adds the worst start-up current peaks of
        many more cases per step to the loss (default None: off).
      learning_rate, lr_decay, clip_norm: of the default optimizer,
        ``optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(lr))``
        on the gradient of log(loss), with lr a cosine decay from
        learning_rate to lr_decay * learning_rate over n_steps (1.0:
        constant); or pass ``optimizer``.  The batches are fresh and the max
        or peak terms noisy, so a decay lets the last steps settle.
      gradient: "forward" (jvp over the parameters; faster for small
        batches), "reverse" (checkpointed scan, memory bounded in the
        horizon; faster for large batches, but slower to compile) or
        "auto" (default): reverse mode for a batch of at
        least :data:`REVERSE_FROM_CASES` cases, forward mode below, decided
        for the training batch and the screen's top_k separately.
      max_backtracks: consecutive halvings of a rejected step before the
        update is dropped and the accepted point is re-evaluated on a new batch.
      max_diverged: a trial whose batch has more failed cases (DIVERGED, or
        stopped by the integrator: MAX_STEPS) than this is rejected (default 0; a baseline that already diverges on some plants
        at its starting gains needs a tolerance to move at all).
      devices: the batch is sharded over these (default those of
        ``jax.devices()`` that divide batch_size: every process's, across processes).
        Across processes every process holds the same gains after every step,
        and process 0 alone writes the checkpoint.
      checkpoint_path: an .npz file written atomically every
        ``checkpoint_every`` steps and at the end; with ``resume=True`` a run
        continues from it exactly (same batches, same optimizer state).
      progress: show a progress bar with the loss.
    Returns:
      :class:`TuneResult`.
    Raises:
      ValueError: for a bad option or a checkpoint of another configuration.
    """
    _check(n_steps, batch_size, gradient, checkpoint_every)
    if not isinstance(max_diverged, int) or max_diverged < 0:
        raise ValueError(f"max_diverged must be an int >= 0, got {max_diverged!r}")
    setup = default_benchmark() if setup is None else setup
    space = gain_space(controller) if space is None else space
    if screen is not None:
        if not isinstance(screen, PeakScreen):
            raise ValueError(f"screen must be a PeakScreen or None, got {screen!r}")
        screen.validate()  # before its sizes are used
    t_final = setup.t_final if t_final is None else t_final
    numerics = {"solver": solver if isinstance(solver, str) else repr(solver), "rtol": rtol, "atol": atol, "dt": dt,
                "max_steps": max_steps}

    def prepare(n, objective, horizon, settle):
        return loss_program(sampler(jax.random.fold_in(key, 0), n), controller, resolve_gradient(gradient, n),
                            gains=gains, setup=setup, scenario=scenario, space=space, loss=objective,
                            t_final=horizon, solver=solver, rtol=rtol, atol=atol, dt=dt, max_steps=max_steps,
                            t_settle=settle, u_limit=u_limit, devices=devices)

    value_and_grad = prepare(batch_size, loss, t_final, t_settle)
    base, flat0, unravel = value_and_grad.base, value_and_grad.flat0, value_and_grad.unravel
    screen_parts = None
    if screen is not None:
        screened = prepare(screen.top_k, screen, screen.t_final, None)
        screen_parts = (screen, screened.metrics, screened)
    if not 0 < lr_decay <= 1:
        raise ValueError(f"lr_decay must be in (0, 1], got {lr_decay!r}")
    lr = learning_rate if lr_decay == 1 else optax.cosine_decay_schedule(learning_rate, n_steps, alpha=lr_decay)
    opt = optimizer or optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(lr))

    evaluate = _evaluator(value_and_grad, screen_parts, sampler, key, batch_size, max_diverged, flat0,
                          u_limit)

    # the modes as resolved: "auto" resumes a run of the same explicit modes, and vice versa
    config = _config(controller, space, loss, batch_size, learning_rate, clip_norm, value_and_grad.mode, key,
                     t_final, numerics, scenario, base)
    config.update(max_diverged=max_diverged, lr_decay=lr_decay, n_steps_schedule=n_steps if lr_decay != 1 else None,
                  u_limit=u_limit, t_settle=t_settle, screen=None if screen is None else screen._asdict())
    if screen is not None:
        config["screen_gradient"] = screen_parts[2].mode
    state = _State(0, flat0, opt.init(flat0), jnp.zeros_like(flat0), 1.0, 0,
                   {"loss": [], "accepted": [], "grad_norm": [], "step_scale": [], "terms": {}})
    path = None if checkpoint_path is None else Path(checkpoint_path)
    if resume and path is not None and path.exists():
        state = _load_checkpoint(path, state, config)

    start = time.perf_counter() - state.log.get("wall_s", 0.0)  # continue the clock of a resumed run
    bar = progress_bar(n_steps, f"tune {controller}", progress)
    bar.update(min(state.step, n_steps))
    while state.step < n_steps:
        state = _tune_step(state, evaluate, opt, space, unravel, max_backtracks)
        state.log["wall_s"] = time.perf_counter() - start
        last = state.log["loss"][-1]
        bar.set_postfix_str(f"loss {last:.4g} um" if last is not None else "rejected")
        bar.update(1)
        # one writer across processes: every process holds the same state
        if path is not None and is_main() and (state.step % checkpoint_every == 0 or state.step == n_steps):
            _save_checkpoint(path, state, config)
    bar.close()
    wall = time.perf_counter() - start

    p = unravel(state.p)
    log = state.log
    as_array = lambda xs: np.array([np.nan if x is None else x for x in xs], dtype=float)  # noqa: E731
    return TuneResult(gains=jax.device_get(space.decode(p, base)), initial_gains=base,
                      params={k: np.asarray(v) for k, v in p.items()}, loss=as_array(log["loss"]),
                      terms={k: as_array(v) for k, v in log["terms"].items()},
                      accepted=np.asarray(log["accepted"], dtype=bool),
                      n_rejected=int(np.sum(~np.asarray(log["accepted"], dtype=bool))),
                      grad_norm=as_array(log["grad_norm"]), step_scale=as_array(log["step_scale"]),
                      gradient=value_and_grad.mode, wall_s=wall, space=space, controller=controller,
                      trials=np.asarray(log["trials"], dtype=float) if log.get("trials") else None)


def _project_flat(flat, space: GainSpace, unravel):
    return ravel_pytree(space.project(unravel(flat)))[0]


def _tune_step(state: _State, evaluate, opt, space, unravel, max_backtracks) -> _State:
    """Evaluate one trial point on the step's batch; accept it and take the next update, or backtrack.

    evaluate(trial, step) -> (loss, d loss / d trial, terms, divergence
    tolerated?) (:func:`_evaluator`); the optimizer descends log(loss).
    """
    trial = _project_flat(state.p + state.scale * state.update, space, unravel)
    total, total_grad, terms, tolerated = evaluate(trial, state.step)
    with np.errstate(divide="ignore", invalid="ignore"):
        value, grad = np.log(total), np.asarray(total_grad) / total  # the gradient of log(loss): scale-free
    ok = bool(np.isfinite(value)) and bool(np.all(np.isfinite(grad))) and bool(tolerated)
    log = {k: (list(v) if isinstance(v, list) else {n: list(s) for n, s in v.items()} if isinstance(v, dict) else v)
           for k, v in state.log.items()}
    log["accepted"].append(bool(ok))
    log.setdefault("trials", []).append(np.asarray(trial, dtype=float).tolist())
    log["step_scale"].append(float(state.scale))
    log["grad_norm"].append(float(np.linalg.norm(grad)) if ok else None)
    log["loss"].append(float(np.exp(value)) if ok else None)
    for name, v in terms.items():
        if name != "total":
            log["terms"].setdefault(name, [None] * (len(log["loss"]) - 1)).append(float(v) if ok else None)
    if ok:
        with jax.numpy_dtype_promotion("standard"):  # optax mixes Python floats and int32 counts
            update, opt_state = opt.update(jnp.asarray(grad), state.opt_state, trial)
        # the step that was accepted only after halving grows back gradually (x2 per accepted
        # step), instead of retrying the full update that just failed
        return _State(state.step + 1, trial, opt_state, update, min(1.0, 2.0 * state.scale), 0, log)
    if state.backtracks + 1 >= max_backtracks:  # give up this direction: re-evaluate the accepted point
        return _State(state.step + 1, state.p, state.opt_state, jnp.zeros_like(state.update), 1.0, 0, log)
    return _State(state.step + 1, state.p, state.opt_state, state.update, 0.5 * state.scale,
                  state.backtracks + 1, log)
