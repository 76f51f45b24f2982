"""The compiled loss program: the loss, its gradient by forward or checkpointed reverse mode, the screen."""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jax import Array
from jax.sharding import Mesh

from ..studies._batch import Scenario, batch_on, counted_current, prepare_batch, run_cases
from ..studies._grouping import Pilot
from ..studies._setup import Setup, default_setup
from ..studies._cases import Cases, case_count
from ..controllers._laws import resolve_controller
from ..devices import case_sharding, per_device, place, replicate
from ..params import ARCGains, PIDGains
from ..simulation import CaseMetrics
from ..simulation._loop import Static, Traced
from ..numerics._solvers import DEFAULT_ATOL, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER
from ._loss import PeakScreen, TuneLoss
from ._space import TUNING, GainSpace, gain_space

__all__ = ["GRADIENT_MODES", "REVERSE_FROM_CASES", "SmoothedGradient", "smoothing_directions", "resolve_gradient",
           "LossProgram", "loss_program"]


class SmoothedGradient(NamedTuple):
    """The gradient of the Gaussian-smoothed loss, estimated from primal passes only.

    ``g = 1 / (2 sigma P) sum_i (L(x + sigma u_i) - L(x - sigma u_i)) u_i`` over
    P = ``directions`` standard normal directions u_i in the tuning space
    (:func:`smoothing_directions`; fresh ones each step), x the flat
    parameters: an unbiased estimate of the gradient of
    ``E[L(x + sigma u)]``, the loss averaged over relative gain changes of
    about ``sigma``.  It needs no derivative of the loop, so it holds where
    the loop's own derivative is of no use: a sampled, clipped loop that
    rails, whose loss is not smooth in the gains below that scale
    (docs/results/campaign.md).  Costs 2 P + 1 primal passes of the batch
    per step.  Pass it as :func:`~ehs_jax.tune`'s ``gradient``.
    """

    sigma: float = 0.03  # the smoothing scale in the tuning space (a relative change of the gains)
    directions: int = 12  # antithetic pairs per estimate

    def validate(self) -> None:
        if not (isinstance(self.sigma, (int, float)) and self.sigma > 0 and float(self.sigma) < float("inf")):
            raise ValueError(f"SmoothedGradient.sigma must be a finite number > 0, got {self.sigma!r}")
        if not isinstance(self.directions, int) or isinstance(self.directions, bool) or self.directions < 1:
            raise ValueError(f"SmoothedGradient.directions must be an int >= 1, got {self.directions!r}")


def smoothing_directions(key: Array, directions: int, n_params: int, dtype=jnp.float64) -> Array:
    """(directions, n_params) standard normal directions of a :class:`SmoothedGradient` estimate from key."""
    return jax.random.normal(key, (directions, n_params), dtype)


def _decode(space: GainSpace, base, flat):
    """The gains at flat (raveled) tuning parameters, the untuned fields those of base."""
    _, unravel = ravel_pytree(space.encode(base))
    return space.decode(unravel(flat), base)


def _loss_fn(static, init_trajectory, space: GainSpace, loss, mesh, traced, base, flat, cases: Cases):
    """The loss at flat parameters over a batch, and (terms, number of failed cases, their max sat_frac).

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
        return run_cases(static, init_trajectory, (c, f), lambda cf: (d._replace(gains=_decode(space, b, cf[1])), cf[0]))[0]

    metrics = per_device(run, mesh, shared=2)(traced, base, cases, copies)
    terms = loss.terms(metrics, gains, base, traced.u_limit)
    # a count (a sum), not an OR of status bits: CPU collectives of sharded batches have no OR
    n_diverged = jnp.sum(metrics.failed.astype(jnp.int32))
    # the longest time at the counted current among the cases that finished: under a clip the
    # clipped current has no gradient past the rail, so a railing trial is told by this count
    max_sat = jnp.max(jnp.where(metrics.failed, 0.0, metrics.sat_frac))
    return terms["total"], (terms, n_diverged, max_sat)


def _value_and_grad_impl(static, init_trajectory, space, loss, gradient, mesh, traced, base, flat, cases, key):
    """(loss, d loss / d flat, (terms, n_diverged, max_sat_frac)) by forward or reverse mode; no gradient (None) for "primal".

    A :class:`SmoothedGradient` estimates it from primal passes at ``flat +- sigma u_i``, the
    directions drawn from key; the loss and aux are those at flat.

    Reverse mode leaves the cases to XLA's automatic partitioning: diffrax's
    checkpointed loop cannot be traced inside ``shard_map`` (equinox's
    closure conversion rejects the per-device avals), so there the devices
    step in lockstep.
    """
    split = None if gradient == "reverse" else mesh
    fn = lambda f: _loss_fn(static, init_trajectory, space, loss, split, traced, base, f, cases)  # noqa: E731
    if gradient == "primal":
        value, aux = fn(flat)
        return value, None, aux
    if isinstance(gradient, SmoothedGradient):
        u = smoothing_directions(key, gradient.directions, flat.shape[0], flat.dtype)
        # one pass at a time: the memory of a primal pass, one compiled body for all 2 P + 1 points
        points = jnp.concatenate([flat[None], flat + gradient.sigma * u, flat - gradient.sigma * u])
        values, auxes = jax.lax.map(fn, points)
        plus, minus = values[1:1 + gradient.directions], values[1 + gradient.directions:]
        grad = jnp.mean(((plus - minus) / (2.0 * gradient.sigma))[:, None] * u, axis=0)
        return values[0], grad, jax.tree_util.tree_map(lambda a: a[0], auxes)
    if gradient == "reverse":
        (value, aux), grad = jax.value_and_grad(fn, has_aux=True)(flat)
        return value, grad, aux
    eye = jnp.eye(flat.shape[0], dtype=flat.dtype)
    # one jvp per parameter direction, batched: the forward-mode gradient
    return jax.vmap(lambda t: jax.jvp(fn, (flat,), (t,), has_aux=True), out_axes=(None, 0, None))(eye)


# static: the loop, the space, the loss, the mode and the devices; a second tune() with the same ones reuses the compilation
_value_and_grad = jax.jit(_value_and_grad_impl, static_argnums=(0, 1, 2, 3, 4, 5))


def _screen_impl(static, init_trajectory, space: GainSpace, mesh, traced, base, flat, cases: Cases) -> CaseMetrics:
    """Every case's metrics at flat parameters: :class:`PeakScreen`'s primal pass."""
    return batch_on(static, init_trajectory, mesh, traced._replace(gains=_decode(space, base, flat)), cases)[0]


_screen = jax.jit(_screen_impl, static_argnums=(0, 1, 2, 3))


GRADIENT_MODES = ("primal", "forward", "reverse")


REVERSE_FROM_CASES = 64
"""Batch size from which ``gradient="auto"`` takes reverse mode.  Forward mode
carries one tangent per parameter, so its cost per case-step stays put while
reverse mode's falls with the batch (and reverse mode compiles longer); the
threshold is where reverse mode overtakes forward mode for the 14 ARC
parameters on the RK4 engine (experiments/benchmark.py; docs/history.md)."""


def resolve_gradient(gradient, n_cases: int):
    """The gradient mode for a batch of n_cases: "forward", "reverse" or a :class:`SmoothedGradient` as given;
    "auto" picks forward or reverse mode by batch size."""
    if gradient == "auto":
        return "reverse" if n_cases >= REVERSE_FROM_CASES else "forward"
    return gradient


class LossProgram(NamedTuple):
    """The batch loss of one tuning configuration, or its gradient, as :func:`tune` evaluates it.

    ``program(flat, cases, key=None) -> (loss, d loss / d flat, (terms, n_diverged, max_sat_frac))``
    with flat (n_params,) the raveled :class:`GainSpace` parameters
    (``flat0`` at the base gains), cases a batch of the size it was built
    for, loss the scalar of ``loss.terms(...)["total"]``, terms that dict,
    n_diverged the number of failed cases (DIVERGED, or stopped by the
    integrator), max_sat_frac the largest fraction of a run at or beyond
    the counted current among the others; the gradient is None in mode
    "primal", and estimated from the directions of ``key`` for a
    :class:`SmoothedGradient` (which needs one).  ``program.metrics(flat, cases)`` gives every case's
    :class:`CaseMetrics` at flat, ``program.lower(flat, cases)`` the
    lowered program (e.g. for ``.compile().memory_analysis()``).  One
    compilation per configuration (loop, space, loss, mode) and batch shape.
    """

    static: Static           # the loop's static configuration
    init_trajectory: bool    # trajectory initialization
    space: GainSpace
    loss: TuneLoss | PeakScreen
    mode: str | SmoothedGradient  # "primal", "forward", "reverse" or a SmoothedGradient
    mesh: Mesh | None        # the devices the cases are split over
    traced: Traced           # the loop's traced inputs
    base: ARCGains | PIDGains  # the base gains (those at flat0; the fields outside the space stay these)
    flat0: Array
    unravel: Callable

    def _placed(self, flat, cases, *shared) -> tuple:
        """(the mesh of the devices that divide this batch, (traced, base, flat, *shared) replicated there, the cases split)."""
        sharding = case_sharding(case_count(cases), self.mesh)
        return sharding.mesh, replicate((self.traced, self.base, flat, *shared), sharding.mesh), place(cases, sharding)

    def _call(self, program, flat, cases, key):
        if isinstance(self.mode, SmoothedGradient) and key is None:
            raise ValueError("a SmoothedGradient program needs a key for its directions")
        key = key if isinstance(self.mode, SmoothedGradient) else None  # the other modes draw nothing
        mesh, (traced, base, flat, key), cases = self._placed(flat, cases, key)
        return program(self.static, self.init_trajectory, self.space, self.loss, self.mode, mesh, traced, base, flat, cases,
                       key)

    def __call__(self, flat, cases, key=None):
        return self._call(_value_and_grad, flat, cases, key)

    def lower(self, flat, cases, key=None):
        return self._call(_value_and_grad.lower, flat, cases, key)

    def metrics(self, flat, cases) -> CaseMetrics:
        """Every case's metrics at flat, for a batch of any size (split over the devices that divide it)."""
        mesh, (traced, base, flat), cases = self._placed(flat, cases)
        return _screen(self.static, self.init_trajectory, self.space, mesh, traced, base, flat, cases)


def loss_program(cases: Cases, controller="arc", mode: str = "reverse", *, gains=None,
                 setup: Setup | None = None, scenario: Scenario = TUNING, space: GainSpace | None = None,
                 loss: TuneLoss = TuneLoss(), t_final: float | None = None, solver=DEFAULT_SOLVER,
                 rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
                 max_steps: int = DEFAULT_MAX_STEPS, t_settle: float | None = None, u_limit: float | None = None,
                 stages: str = "scan", devices=None) -> LossProgram:
    """The tuning loss over batches shaped like ``cases``, or its gradient: what each :func:`tune` step runs.

    Args:
      cases: a batch (only its size and structure are used; call the
        program on any batch like it).
      controller, gains, setup, scenario, space, loss, t_final, solver, rtol, atol, dt, max_steps, t_settle, u_limit: as in :func:`tune`
        (gains: the base gains, the fields outside the space; default the setup's).
      mode: "primal" (the loss only), "forward" (one jvp per parameter),
        "reverse" (checkpointed reverse mode, memory bounded in the horizon)
        or a :class:`SmoothedGradient` (primal passes only).
      stages: the Runge-Kutta stage layout, as in :func:`~ehs_jax.run_batch`.
      devices: the cases are split over these, one program each (default
        those of ``jax.devices()`` that divide the batch size, every process's
        across processes: :func:`~ehs_jax.devices_dividing`).
    Raises:
      ValueError: for a bad mode, a space of the other controller kind or a bad loss.
    """
    if isinstance(mode, SmoothedGradient):
        mode.validate()
    elif mode not in GRADIENT_MODES:
        raise ValueError(f"mode must be one of {GRADIENT_MODES} or a SmoothedGradient, got {mode!r}")
    setup = default_setup() if setup is None else setup
    u_limit = counted_current(u_limit, scenario=scenario, setup=setup)
    space = gain_space(controller) if space is None else space
    law, _ = resolve_controller(controller)
    if space.law != law:
        raise ValueError(f"space is for {space.law.name!r} gains but controller is {controller!r}")
    loss.validate(law)
    base = gains if gains is not None else law.default_gains(setup)
    space.check(base)
    # sparse partials (prepare_batch's default) in both modes: reverse mode through them is
    # also cheaper than through the dense ones (docs/history.md)
    static, init_trajectory, traced = prepare_batch(cases, controller, gains=base, setup=setup, scenario=scenario, t_final=t_final,
                                  solver=solver, rtol=rtol, atol=atol, dt=dt, max_steps=max_steps,
                                  adjoint="reverse" if mode == "reverse" else "forward", t_settle=t_settle,
                                  u_limit=u_limit, checkpoint=mode == "reverse", check_dt=False, stages=stages,
                                  lanes=Pilot().lanes)
    flat0, unravel = ravel_pytree(space.encode(base))
    mesh = case_sharding(case_count(cases), devices).mesh
    return LossProgram(static, init_trajectory, space, loss, mode, mesh, traced, base, flat0, unravel)
