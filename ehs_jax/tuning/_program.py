"""The compiled loss program: the loss, its gradient by forward or checkpointed reverse mode, the screen."""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jax import Array
from jax.sharding import Mesh

from ..studies._batch import Scenario, batch_on, counted_current, prepare_batch, run_case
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

__all__ = ["GRADIENT_MODES", "REVERSE_FROM_CASES", "resolve_gradient", "LossProgram", "loss_program"]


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
        return jax.vmap(lambda cc, ff: run_case(static, init_trajectory, d._replace(gains=_decode(space, b, ff)), cc)[0])(c, f)

    metrics = per_device(run, mesh, shared=2)(traced, base, cases, copies)
    terms = loss.terms(metrics, gains, base, traced.u_limit)
    # a count (a sum), not an OR of status bits: CPU collectives of sharded batches have no OR
    n_diverged = jnp.sum(metrics.failed.astype(jnp.int32))
    # the longest time at the counted current among the cases that finished: under a clip the
    # clipped current has no gradient past the rail, so a railing trial is told by this count
    max_sat = jnp.max(jnp.where(metrics.failed, 0.0, metrics.sat_frac))
    return terms["total"], (terms, n_diverged, max_sat)


def _value_and_grad_impl(static, init_trajectory, space, loss, gradient, mesh, traced, base, flat, cases):
    """(loss, d loss / d flat, (terms, n_diverged, max_sat_frac)) by forward or reverse mode; no gradient (None) for "primal".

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


def resolve_gradient(gradient: str, n_cases: int) -> str:
    """The gradient mode for a batch of n_cases: "forward" or "reverse" as given; "auto" picks by batch size."""
    if gradient == "auto":
        return "reverse" if n_cases >= REVERSE_FROM_CASES else "forward"
    return gradient


class LossProgram(NamedTuple):
    """The batch loss of one tuning configuration, or its gradient, as :func:`tune` evaluates it.

    ``program(flat, cases) -> (loss, d loss / d flat, (terms, n_diverged, max_sat_frac))``
    with flat (n_params,) the raveled :class:`GainSpace` parameters
    (``flat0`` at the base gains), cases a batch of the size it was built
    for, loss the scalar of ``loss.terms(...)["total"]``, terms that dict,
    n_diverged the number of failed cases (DIVERGED, or stopped by the
    integrator), max_sat_frac the largest fraction of a run at or beyond
    the counted current among the others; the gradient is None in mode
    "primal".  ``program.metrics(flat, cases)`` gives every case's
    :class:`CaseMetrics` at flat, ``program.lower(flat, cases)`` the
    lowered program (e.g. for ``.compile().memory_analysis()``).  One
    compilation per configuration (loop, space, loss, mode) and batch shape.
    """

    static: Static           # the loop's static configuration
    init_trajectory: bool    # trajectory initialization
    space: GainSpace
    loss: TuneLoss | PeakScreen
    mode: str                # "primal", "forward" or "reverse"
    mesh: Mesh | None        # the devices the cases are split over
    traced: Traced           # the loop's traced inputs
    base: ARCGains | PIDGains  # the base gains (those at flat0; the fields outside the space stay these)
    flat0: Array
    unravel: Callable

    def _placed(self, flat, cases) -> tuple:
        """(the mesh of the devices that divide this batch, (traced, base, flat) replicated there, the cases split)."""
        sharding = case_sharding(case_count(cases), self.mesh)
        return sharding.mesh, replicate((self.traced, self.base, flat), sharding.mesh), place(cases, sharding)

    def _call(self, program, flat, cases):
        mesh, (traced, base, flat), cases = self._placed(flat, cases)
        return program(self.static, self.init_trajectory, self.space, self.loss, self.mode, mesh, traced, base, flat, cases)

    def __call__(self, flat, cases):
        return self._call(_value_and_grad, flat, cases)

    def lower(self, flat, cases):
        return self._call(_value_and_grad.lower, flat, cases)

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
                                  u_limit=u_limit, checkpoint=mode == "reverse", check_dt=False, stages=stages)
    flat0, unravel = ravel_pytree(space.encode(base))
    mesh = case_sharding(case_count(cases), devices).mesh
    return LossProgram(static, init_trajectory, space, loss, mode, mesh, traced, base, flat0, unravel)
