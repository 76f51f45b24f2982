"""The training loop of :func:`ehs_jax.tune`: steps with backtracking, checkpoints and resume."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from jax import Array
from jax.typing import ArrayLike

from .._progress import progress_bar
from .._validation import positive_number
from ..studies._batch import Scenario, counted_current
from ..studies._setup import Setup, default_setup
from ..studies._cases import Cases
from ..devices import fetch
from ..distributed import is_main
from ..io import atomic_path
from ..numerics._solvers import DEFAULT_ATOL, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER
from ._gains_io import gains_to_dict
from ._loss import PeakScreen, TuneLoss
from ._program import SmoothedGradient, _decode, loss_program, resolve_gradient
from ._space import TUNING, GainSpace, gain_space, tuning_cases

__all__ = ["TuneResult", "tune"]


class TuneResult(NamedTuple):
    """Result of :func:`tune` (NumPy on the host).

    gains: the tuned gains (the last accepted point; never NaN).
    initial_gains: the starting gains.  params: {name: array} unconstrained.
    loss: (n_steps,) loss [um] of each step's batch at its trial point (NaN
      where the trial was rejected).  terms: {name: (n_steps,)} its parts.
    accepted: (n_steps,) bool.  n_rejected: rejected trials.
    grad_norm: (n_steps,) global norm of the gradient of log(loss).
    step_scale: (n_steps,) backtracking factor of each trial.
    gradient: "forward", "reverse" or "smoothed(sigma=..., directions=...)" (the training batch's).  wall_s: time of all steps, over every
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


def _evaluator(value_and_grad, screen_parts, sampler, key, batch_size: int, max_diverged: int, start,
               u_limit: float, max_saturation: float = 1.0, primal_parts=None):
    """evaluate(trial, step, incumbent) -> (loss, d loss / d trial, terms, trial accepted by the tolerances?).

    The step's batch is ``sampler(fold_in(key, step), batch_size)``; a
    :class:`PeakScreen` (screen_parts = (screen, run, value_and_grad)) adds
    its term on the top_k of ``sampler(fold_in(fold_in(key, step), 1), cases)``
    and tolerates as many DIVERGED screened cases as ``start`` (the starting
    point) has on the same pool, or the batch's tolerated fraction if more.
    With primal_parts (the primal passes of value_and_grad and of the
    screen's), a trial other than the incumbent (the accepted point) must
    also do no worse than the incumbent on the same batch and pool: the
    terms then hold "incumbent", the incumbent's loss there.
    """
    if screen_parts is not None:  # every program places its cases on its devices
        screen, screen_run, screen_grad = screen_parts
        allowed = (max_diverged * screen.cases) // batch_size  # the batch's tolerated fraction
    else:
        screen_grad = None

    def total(program, screen_program, flat, k):
        # the step's key: its batch, its screen pool (1) and a SmoothedGradient's directions (2, 3)
        value, grad, (terms, n_diverged, max_sat) = fetch(program(flat, sampler(k, batch_size),
                                                                  key=jax.random.fold_in(k, 2)))
        terms, ok = dict(terms), int(n_diverged) <= max_diverged and float(max_sat) <= max_saturation
        if screen_parts is None or not ok or not np.isfinite(value):  # a rejected trial needs no screen
            return value, grad, terms, ok
        pool = sampler(jax.random.fold_in(k, 1), screen.cases)
        m = fetch(screen_run(flat, pool))
        diverged = np.asarray(m.failed)
        # a pool of ~1000 plants reaches the corner of Omega_theta (heavy load, large |d_n|) where the
        # starting gains themselves diverge on a few: tuning may not add to those
        n_start = int(np.sum(fetch(screen_run(start, pool)).failed)) if np.any(diverged) else 0
        top = np.argsort(np.asarray(screen.score(m, u_limit)), kind="stable")[::-1][:screen.top_k]
        peak, peak_grad, _ = fetch(screen_program(flat, pool.take(top), key=jax.random.fold_in(k, 3)))
        terms["screen_peak"], terms["total"] = peak, terms["total"] + peak
        return (value + peak, None if grad is None else grad + peak_grad, terms,
                ok and int(np.sum(diverged)) <= max(allowed, n_start))

    def evaluate(trial, step, incumbent=None):
        k = jax.random.fold_in(key, step)
        value, grad, terms, ok = total(value_and_grad, screen_grad, trial, k)
        if primal_parts is None:
            return value, grad, terms, ok
        terms["incumbent"] = value
        if ok and np.isfinite(value) and incumbent is not None and not np.array_equal(trial, incumbent):
            reference, _, _, reference_ok = total(*primal_parts, incumbent, k)
            terms["incumbent"] = reference
            # an incumbent that breaks a tolerance on this batch (or has no finite loss) loses to any trial that holds
            ok = not (reference_ok and np.isfinite(reference)) or value <= reference
        return value, grad, terms, ok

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
    if isinstance(gradient, SmoothedGradient):
        gradient.validate()
    elif gradient not in ("auto", "forward", "reverse"):
        raise ValueError(f"gradient must be 'auto', 'forward', 'reverse' or a SmoothedGradient, got {gradient!r}")


def tune(key: ArrayLike, controller="arc", *, gains=None, setup: Setup | None = None,
         scenario: Scenario = TUNING, n_steps: int = 40, batch_size: int = 64,
         sampler: Callable[[Array, int], Cases] = tuning_cases, space: GainSpace | None = None,
         loss: TuneLoss = TuneLoss(), screen: PeakScreen | None = None, learning_rate: float = 0.1, lr_decay: float = 1.0, clip_norm: float = 1.0,
         optimizer: optax.GradientTransformation | None = None, gradient: str | SmoothedGradient = "auto",
         max_backtracks: int = 6, max_diverged: int = 0, max_saturation: float = 1.0, monotone: bool = False,
         t_final: float | None = None, solver=DEFAULT_SOLVER,
         rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
         max_steps: int = DEFAULT_MAX_STEPS, t_settle: float | None = None, u_limit: float | None = None, devices=None,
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
      loss: :class:`TuneLoss`.
      u_limit: the valve current [A] the loss' current terms are scaled by
        (default :func:`~ehs_jax.counted_current`: the scenario's u_max, else the setup's).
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
        for the training batch and the screen's top_k separately; or a
        :class:`SmoothedGradient`: the gradient of the loss averaged over
        gain changes of its sigma, from primal passes only (for a loop
        whose own derivative is of no use, e.g. one that rails), with fresh
        directions each step.
      max_backtracks: consecutive halvings of a rejected step before the
        update is dropped and the accepted point is re-evaluated on a new batch.
      max_diverged: a trial whose batch has more failed cases (DIVERGED, or
        stopped by the integrator: MAX_STEPS) than this is rejected (default 0; a baseline that already diverges on some plants
        at its starting gains needs a tolerance to move at all).
      max_saturation: a trial whose batch has a case (of those that finish)
        at or beyond u_limit for more than this fraction of its run is
        rejected (default 1.0: never).  Under a clip (a scenario's u_max) the
        clipped current has no gradient past the rail, so the loss cannot
        steer a railing trial back; this refuses it, as validation does
        (:func:`select_validated`'s ``max_saturation``).
      monotone: a trial is accepted only if its loss on the step's batch
        (and screen pool) is no larger than the accepted point's on the same
        cases, one primal pass of the accepted point per step (default
        False).  Where the loss is not smooth in the gains over the horizon
        (a sampled, clipped loop near its rail) one batch's gradient need
        not point downhill even on that batch; this keeps every accepted
        step a descent on the cases it was taken on.  The log's terms then
        hold "incumbent", the accepted point's loss on each step's batch.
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
    if not 0 <= max_saturation <= 1:
        raise ValueError(f"max_saturation must be a fraction of the run in [0, 1], got {max_saturation!r}")
    if not isinstance(monotone, bool):
        raise ValueError(f"monotone must be True or False, got {monotone!r}")
    # a rate <= 0 would ascend the loss (or stand still) without a word
    positive_number("learning_rate", learning_rate)
    positive_number("clip_norm", clip_norm)
    if isinstance(lr_decay, bool) or not isinstance(lr_decay, (int, float)) or not 0 < lr_decay <= 1:
        raise ValueError(f"lr_decay must be in (0, 1], got {lr_decay!r}")
    setup = default_setup() if setup is None else setup
    u_limit = counted_current(u_limit, scenario=scenario, setup=setup)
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
    lr = learning_rate if lr_decay == 1 else optax.cosine_decay_schedule(learning_rate, n_steps, alpha=lr_decay)
    opt = optimizer or optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(lr))

    primal_parts = None
    if monotone:  # the same programs without their gradient
        primal_parts = (value_and_grad._replace(mode="primal"),
                        None if screen is None else screen_parts[2]._replace(mode="primal"))
    evaluate = _evaluator(value_and_grad, screen_parts, sampler, key, batch_size, max_diverged, flat0,
                          u_limit, max_saturation, primal_parts)

    # the modes as resolved: "auto" resumes a run of the same explicit modes, and vice versa
    config = _config(controller, space, loss, batch_size, learning_rate, clip_norm, _mode_name(value_and_grad.mode), key,
                     t_final, numerics, scenario, base)
    config.update(max_diverged=max_diverged, max_saturation=max_saturation, monotone=monotone, lr_decay=lr_decay, n_steps_schedule=n_steps if lr_decay != 1 else None,
                  u_limit=u_limit, t_settle=t_settle, screen=None if screen is None else screen._asdict())
    if screen is not None:
        config["screen_gradient"] = _mode_name(screen_parts[2].mode)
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
                      gradient=_mode_name(value_and_grad.mode), wall_s=wall, space=space, controller=controller,
                      trials=np.asarray(log["trials"], dtype=float) if log.get("trials") else None)


def _mode_name(mode) -> str:
    """A gradient mode as recorded: "forward", "reverse", or "smoothed(sigma=..., directions=...)"."""
    if isinstance(mode, SmoothedGradient):
        return f"smoothed(sigma={mode.sigma!r}, directions={mode.directions!r})"
    return mode


def _project_flat(flat, space: GainSpace, unravel):
    return ravel_pytree(space.project(unravel(flat)))[0]


def _tune_step(state: _State, evaluate, opt, space, unravel, max_backtracks) -> _State:
    """Evaluate one trial point on the step's batch; accept it and take the next update, or backtrack.

    evaluate(trial, step, incumbent) -> (loss, d loss / d trial, terms,
    accepted by the tolerances?) (:func:`_evaluator`); the optimizer descends log(loss).
    """
    trial = _project_flat(state.p + state.scale * state.update, space, unravel)
    total, total_grad, terms, tolerated = evaluate(trial, state.step, state.p)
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
