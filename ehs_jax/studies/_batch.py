"""Batched robustness runs: one controller over thousands of uncertainty cases.

:func:`run_batch` runs the same closed loop as :func:`ehs_jax.simulate` for
every case of a :class:`~ehs_jax.Cases` batch.  The cases are processed in
chunks (bounded memory at any n); each chunk is one ``jit(vmap(...))`` call
whose case axis is split over the local devices, one independent program per
device (:func:`~ehs_jax.per_device`; several CPU devices through ``XLA_FLAGS=--xla_force_host_platform_device_count=N``,
or every GPU).  By default only per-case :class:`~ehs_jax.CaseMetrics` come
back; decimated trajectories are optional.

Across processes: after ``ej.distributed.initialize(...)`` on every process
(or ``jax.distributed.initialize``), the same call on every process, with
the same cases, splits each chunk over every process's devices and returns
the metrics of all cases, in order, on every process
(:mod:`ehs_jax.distributed`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .. import _tree
from .._progress import progress_bar
from ._setup import Setup, default_setup
from ._cases import Cases, case_count
from ..devices import fetch, place, per_device
from ._grouping import Pilot
from ..cylinder import CylinderParams, check_cylinder
from ..params import VALVE_CURRENT_LIMIT
from ..simulation._loop import PLANTS, Record, Static, Traced, bind, physical_x0
from ..simulation._refill import run_queue
from ..controllers._laws import resolve_controller
from ..simulation import CaseMetrics, Solution, Status
from ..simulation._problem import prepare
from ..simulation._simulate import run, solution
from ..numerics._solvers import DEFAULT_ATOL, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER, Adaptive, FixedStep, fixed_step_dt

__all__ = ["Scenario", "MATCHED", "REALISTIC", "BatchResult", "run_batch", "summarize", "UNROLL_CASE_STEPS",
           "counted_current", "prepare_batch"]

UNROLL_CASE_STEPS = 5e7
"""Batch size x plant steps from which ``run_batch(stages="auto")`` unrolls the
RK4 stages.  Unrolling adds a fixed compile time and saves a fixed time per
case-step, so it pays beyond a break-even number of case-steps; the threshold
sits above the measured break-even (docs/history.md), a margin for slower
compilers."""


class Scenario(NamedTuple):
    """How the true loop departs from the design model; static configuration.

    valve: "reduced" (5) or "full" (4, unmodeled third-order dynamics).
    plant: "paper" (the load-pressure model (6)) or "two-chamber" (chamber
      pressures, signed port flows, entrained air: :mod:`ehs_jax.cylinder`),
      with each case's :attr:`Cases.cylinder`.
    plant_friction: "stribeck" (default), "tanh", or "coulomb" (solver "rk4" only).
    u_max: valve current saturation [A], or None.
    control_dt: ZOH sampling period [s] of a digital controller, or None (continuous).
    position_noise, pressure_noise: RMS measurement noise on x_L [m] and P_L [Pa].
    """

    name: str = "matched"
    valve: str = "reduced"
    plant_friction: str = "stribeck"
    u_max: float | None = None
    control_dt: float | None = None
    position_noise: float = 0.0
    pressure_noise: float = 0.0
    plant: str = "paper"

    def options(self) -> dict:
        """The :func:`ehs_jax.simulate` options of this scenario (with the default cylinder)."""
        if self.plant not in PLANTS:
            raise ValueError(f"Scenario.plant must be one of {PLANTS}, got {self.plant!r}")
        opts = dict(valve=self.valve, plant_friction=self.plant_friction, u_max=self.u_max,
                    control_dt=self.control_dt, cylinder=CylinderParams() if self.plant == "two-chamber" else None)
        if self.position_noise or self.pressure_noise:
            opts["noise_std"] = (self.position_noise, 0.0, self.pressure_noise, 0.0)
        return opts


MATCHED = Scenario()
"""The paper's assumptions: reduced valve, continuous control, bounded d~
(the true plant's Stribeck friction within delta_d of the controller's model)."""
REALISTIC = Scenario("realistic", valve="full", plant_friction="stribeck", u_max=VALVE_CURRENT_LIMIT, control_dt=5e-4,
                     position_noise=1e-6, pressure_noise=7e3, plant="two-chamber")
"""The two-chamber cylinder with the full-order valve, Stribeck friction,
|u| <= 30 mA, 2 kHz ZOH control, 1 um RMS position noise and 0.1 % of
Ps = 7 kPa RMS pressure noise."""


def counted_current(u_limit: float | None, *, scenario: Scenario, setup: Setup) -> float:
    """The current [A] a study counts against: u_limit if given, else the scenario's clip u_max, else the setup's.

    One rule for every batched entry point (:func:`run_batch`, :func:`~ehs_jax.tune`,
    :func:`~ehs_jax.loss_program`, the validation of tuned gains): what
    ``sat_frac`` and ``u_excess`` count, what the tuning loss' current terms
    are scaled by, and what validated gains must not exceed.
    """
    if u_limit is not None:
        return float(u_limit)
    return float(scenario.u_max) if scenario.u_max is not None else float(setup.u_limit)


class BatchResult(NamedTuple):
    """Per-case results of :func:`run_batch` (NumPy arrays, leading axis n).

    metrics: :class:`~ehs_jax.CaseMetrics`.
    trajectories: a :class:`~ehs_jax.Solution` with a leading case axis
      (only the requested fields; the others are None), or None.
    controller, scenario: what ran.  wall_s: wall-clock time of the run [s].
    order: (n,) the cases hardest first, when a :class:`~ehs_jax.Pilot`
      ordered them; else None.
    lane_efficiency: on refilled lanes (the fused engine), the cases' steps
      over the lane-iterations the devices ran (1: no lane ever idled); else None.
    """

    controller: str
    scenario: Scenario
    metrics: CaseMetrics
    trajectories: Solution | None
    wall_s: float
    order: np.ndarray | None = None
    lane_efficiency: float | None = None

    @property
    def n(self) -> int:
        return int(self.metrics.status.shape[0])

    @property
    def diverged(self) -> np.ndarray:
        """(n,) bool: the case diverged (Status.DIVERGED)."""
        return np.asarray(self.metrics.diverged)

    def summary(self, percentiles=(50, 95, 100)) -> dict:
        """Percentiles of the metrics over the completed cases; see :func:`summarize`."""
        return summarize(self.metrics, percentiles)


def _percentiles(values: np.ndarray, percentiles) -> dict:
    names = {50: "p50", 95: "p95", 100: "max"}
    values = values[~np.isnan(values)]  # e.g. V4 ratios of PID
    if values.size == 0:
        return {**{names.get(q, f"p{q}"): None for q in percentiles}, "mean": None}
    finite = lambda v: float(v) if np.isfinite(v) else None  # noqa: E731  (strict JSON)
    return {**{names.get(q, f"p{q}"): finite(np.percentile(values, q)) for q in percentiles},
            "mean": finite(np.mean(values))}


def summarize(metrics: CaseMetrics, percentiles=(50, 95, 100)) -> dict:
    """{metric: {p50, p95, max, mean}} over the cases that reached t_final, plus the case counts.

    Cases that did not reach t_final are excluded from the statistics (their
    metrics describe a run cut short) and counted: ``diverged`` (DIVERGED:
    the closed loop), ``max_steps`` and ``step_failed`` (the integrator).
    ``force_limited`` counts cases whose |P_L| reached the stall pressure
    (:attr:`Status.FORCE_LIMITED`, a saturated actuator, not an unstable loop),
    ``runaway`` those stopped there for a current beyond any valve
    (:attr:`Status.RUNAWAY`, excluded as failed), ``chamber_empty`` those whose
    cylinder chamber emptied (also DIVERGED).  Non-finite
    statistics are None.
    """
    status = np.asarray(metrics.status)
    complete = ~np.asarray(metrics.failed)
    out = {name: _percentiles(np.asarray(getattr(metrics, name), dtype=float)[complete], percentiles)
           for name in CaseMetrics._fields if name != "status"}
    bit = lambda flag: int(np.sum((status & int(flag)) != 0))  # noqa: E731
    out.update(n=int(status.size), diverged=bit(Status.DIVERGED), max_steps=bit(Status.MAX_STEPS),
               step_failed=bit(Status.STEP_FAILED), force_limited=bit(Status.FORCE_LIMITED), runaway=bit(Status.RUNAWAY),
               chamber_empty=bit(Status.CHAMBER_EMPTY))
    return out


def case_traced(static: Static, traced: Traced, case: Cases) -> Traced:
    """The traced inputs of one case: the shared ones of traced with the case's own."""
    cylinder = case.cylinder if static.plant == "two-chamber" else None
    x0 = physical_x0(jnp.asarray(case.x0, traced.x0.dtype), static, case.plant, cylinder)
    return traced._replace(plant=case.plant, cylinder=cylinder, dist=_tree.partition(case.disturbance)[0], x0=x0,
                        theta_hat0=case.theta_hat0, beta_drift=case.beta_drift,
                        noise_key=case.noise_key if static.noisy else None)


def run_case(static: Static, init_trajectory: bool, traced: Traced, case: Cases):
    """(CaseMetrics, kept record or None) of one case of a prepared batch: what every batched path vmaps.

    ``case`` is one case of :class:`~ehs_jax.Cases` (no leading axis).
    """
    return run(static, init_trajectory, case_traced(static, traced, case))


def refills(static: Static) -> bool:
    """Whether a batch of this configuration runs on refilled lanes (:mod:`ehs_jax.simulation._refill`)."""
    return (static.lanes > 0 and static.solver.adaptive and static.n_sub == 0
            and static.solver.fused_tableau() is not None)


def run_cases(static: Static, init_trajectory: bool, inputs, traced_of):
    """(CaseMetrics, kept or None, loop counts (1, 3)) of every case, in order: refilled lanes where the
    engine allows, else vmap (counts 0; see :func:`~ehs_jax.simulation._refill.run_queue`).

    inputs: a pytree of per-case leaves (leading axis n); traced_of(one case's
    inputs) -> (Traced, Cases of that case): what a case runs with.
    """
    if not refills(static):
        def one(x):
            traced, case = traced_of(x)
            return run_case(static, init_trajectory, traced, case)

        metrics, kept = jax.vmap(one)(inputs)
        return metrics, kept, jnp.zeros((1, 3), jnp.int32)

    def bind_case(i):
        traced, case = traced_of(jax.tree_util.tree_map(lambda a: a[i], inputs))
        loop, s0 = bind(static, case_traced(static, traced, case), init_trajectory)
        return loop, jax.tree_util.tree_map(jnp.add, s0, _tree.anchored_zeros(s0, traced))

    n = jax.tree_util.tree_leaves(inputs)[0].shape[0]
    metrics, kept, counts = run_queue(bind_case, n, static.lanes, static.solver, static.solver.fused_tableau(),
                                      save_ts=static.save_ts, keep=static.keep)
    return metrics, kept, counts[None]


def batch_impl(static: Static, init_trajectory: bool, traced: Traced, cases: Cases):
    """:func:`run_cases` of a batch whose cases share ``traced``."""
    return run_cases(static, init_trajectory, cases, lambda case: (traced, case))


def batch_on(static: Static, init_trajectory: bool, mesh: Mesh | None, traced: Traced, cases: Cases):
    """:func:`batch_impl` with the cases split over mesh's devices, one program each (:func:`per_device`)."""
    return per_device(functools.partial(batch_impl, static, init_trajectory), mesh, shared=1)(traced, cases)


batch_program = jax.jit(batch_on, static_argnums=(0, 1, 2))
"""The jitted batch program, ``batch_program(static, init_trajectory, mesh, traced, cases) -> (CaseMetrics, kept,
counts)`` (counts: per device, the refilled loop's iterations, peak refinements and refills)
(static in its first three arguments): ``batch_program.lower(...).compile()`` gives its XLA executable."""


def prepare_batch(cases: Cases, controller="arc", *, gains=None, setup: Setup | None = None,
                  scenario: Scenario = MATCHED, t_final: float | None = None, solver=DEFAULT_SOLVER,
                  rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
                  max_steps: int = DEFAULT_MAX_STEPS, adjoint: str = "forward",
                  t_settle: float | None = None, u_limit: float | None = None, save_every: int | None = None,
                  save_dt: float | None = None, fields=None, init_trajectory: bool = True,
                  divergence_threshold: float = 1.0, checkpoint: bool = False, check_dt: bool = True,
                  partials: str = "sparse", stages: str = "scan", lanes: int = 0):
    """Validate a batch run and return (static config, init_trajectory flag, shared traced inputs).

    The three are :class:`ehs_jax.internal.Static`, a bool and
    :class:`ehs_jax.internal.Traced`.  The expensive part of :func:`run_batch`
    is ``ehs_jax.internal.batch_program(static, init_trajectory, mesh, traced, cases)``; tuning
    and worst-case search call it (or its gradient) directly.  ``stages``
    as in :func:`run_batch` ("auto" decides on this batch's case-steps);
    ``adjoint`` as in :func:`~ehs_jax.simulate` (default "forward": plain
    runs and ``jvp``; tuning's reverse mode passes "reverse").  With
    ``solver="rk4"`` and no dt the setup's dt is the fixed step.
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be an ehs_jax.Scenario, got {type(scenario).__name__}")
    n = case_count(cases)
    setup = default_setup() if setup is None else setup
    law, _ = resolve_controller(controller)
    if gains is None:
        gains = law.default_gains(setup)
    t_final = setup.t_final if t_final is None else t_final
    dt = fixed_step_dt(solver, dt, setup.dt)
    u_limit = counted_current(u_limit, scenario=scenario, setup=setup)
    c0 = cases.case(0)
    opts = scenario.options()
    if opts["cylinder"] is not None:
        if cases.cylinder is None:
            raise ValueError(f"scenario {scenario.name!r} simulates the two-chamber plant, but these Cases carry no "
                             "cylinder: draw them with ehs_jax.sample_cases, or set Cases.cylinder")
        check_cylinder(cases.cylinder, cases.plant)  # every case's
        opts["cylinder"] = c0.cylinder
    if "noise_std" in opts:
        opts["noise_key"] = c0.noise_key
    keep = () if save_every is None and save_dt is None else _trajectory_fields(fields)
    static, init_trajectory, traced = prepare(c0.plant, setup.model, gains, setup.bounds if law.uses_bounds else None, setup.ref,
                             t_final=t_final, theta_hat0=c0.theta_hat0, solver=solver, rtol=rtol, atol=atol, dt=dt,
                             max_steps=max_steps, adjoint=adjoint, disturbance=c0.disturbance, x0=c0.x0,
                             controller=controller, init_trajectory=init_trajectory, save_every=save_every,
                             save_dt=save_dt, divergence_threshold=divergence_threshold, beta_drift=c0.beta_drift,
                             t_settle=t_settle, u_limit=u_limit, check_dt=check_dt,
                             stages="scan" if stages == "auto" else stages, **opts)
    if partials not in ("sparse", "dense"):
        raise ValueError(f"partials must be 'sparse' or 'dense', got {partials!r}")
    numerics = static.solver
    if not isinstance(solver, (FixedStep, Adaptive)):  # an object's stages are its own
        # the batch's size in RK4 steps at the setup's dt (an adaptive run's own steps are not known yet)
        steps = static.n_control * max(static.n_sub, 1) if isinstance(numerics, FixedStep) else int(round(t_final / setup.dt))
        numerics = dataclasses.replace(numerics, stages=_pick_stages(stages, n * steps))
    if not isinstance(lanes, int) or lanes < 0:
        raise ValueError(f"lanes must be an int >= 0, got {lanes!r}")
    static = dataclasses.replace(static, keep=keep, checkpoint=checkpoint, partials=partials, solver=numerics,
                                 lanes=lanes)
    return static, init_trajectory, traced


def _trajectory_fields(fields) -> tuple:
    if fields is None:
        return Record._fields
    fields = tuple(fields)
    bad = [f for f in fields if f not in Record._fields]
    if bad or not fields:
        raise ValueError(f"fields must be a non-empty subset of {Record._fields}, got {fields!r}")
    return fields


def _pick_stages(stages: str, case_steps: int) -> str:
    if stages != "auto":
        return stages
    return "unrolled" if case_steps >= UNROLL_CASE_STEPS else "scan"


def _chunks(n: int, chunk_size: int, n_devices: int) -> list[np.ndarray]:
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    size = -(-min(chunk_size, n) // n_devices) * n_devices  # a multiple of the device count
    # pad the last chunk with copies of the last case: one compiled shape for every chunk
    return [np.minimum(np.arange(s, s + size), n - 1) for s in range(0, n, size)]


def run_batch(cases: Cases, controller="arc", *, gains=None, setup: Setup | None = None,
              scenario: Scenario = MATCHED, t_final: float | None = None, solver=DEFAULT_SOLVER,
              rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, dt: float | None = None,
              max_steps: int = DEFAULT_MAX_STEPS, t_settle: float | None = None, u_limit: float | None = None,
              chunk_size: int = 1024, devices=None, save_every: int | None = None, save_dt: float | None = None,
              fields=None, progress: bool = False, init_trajectory: bool = True, divergence_threshold: float = 1.0,
              stages: str = "auto", group: Pilot | None = Pilot()) -> BatchResult:
    """Run one controller on every case of a batch.

    Args:
      cases: :class:`~ehs_jax.Cases` (from :func:`~ehs_jax.sample_cases`).
      controller: "arc", "drc", "ac", "nominal", "arc-practical", "pid", an
        :class:`~ehs_jax.ARCConfig` or a :class:`~ehs_jax.Controller`.
      gains: the controller's gains (:class:`~ehs_jax.ARCGains` / :class:`~ehs_jax.PIDGains`);
        default the controller's ``default_gains(setup)``.
      setup: the shared model, bounds, reference and horizon
        (:class:`~ehs_jax.Setup`; default :func:`~ehs_jax.default_setup`).
        Its plant, disturbance and theta_hat0 are replaced by each case's.
      scenario: :class:`Scenario` (default :data:`MATCHED`).
      t_final: override the setup's horizon [s].
      solver, rtol, atol, dt, max_steps: the numerics, as in
        :func:`~ehs_jax.simulate` ("rk4" without dt takes the setup's dt).
      t_settle: metrics of e start here [s] (default t_final / 2).
      u_limit: the current [A] whose exceedance ``sat_frac`` counts (default
        :func:`counted_current`: the scenario's u_max, else the setup's u_limit).
      chunk_size: cases per compiled call (rounded up to a multiple of the
        device count); memory grows with it, not with n.
      devices: devices to shard each chunk over (default ``jax.devices()``:
        every process's, after ``jax.distributed.initialize``).
      save_dt, save_every: also return trajectories, one point every save_dt
        seconds (or every save_every control updates, "rk4" and sampled-data
        runs); default None: metrics only.
      fields: which trajectory fields to keep (default all); e.g. ("e", "u").
      progress: show a progress bar over chunks.
      init_trajectory, divergence_threshold: as in :func:`~ehs_jax.simulate`.
      stages: the Runge-Kutta stage layout (RK4's, or the fused adaptive
        engine's), "scan", "unrolled" or "auto" (default): unrolled from
        :data:`UNROLL_CASE_STEPS` case-steps (cases x t_final / the setup's
        dt) on, where its faster steps repay its longer compile.
      group: a :class:`~ehs_jax.Pilot` that orders the cases by difficulty
        and then chunks them in its smaller ``chunk_size`` (adaptive
        continuous-control runs of more cases than devices; one extra
        compile), or None: chunks of ``chunk_size`` in the given order.
    Returns:
      :class:`BatchResult`.  Failed cases are flagged in metrics.status, never dropped.
    Raises:
      ValueError: empty batch, leaves of different lengths, or a bad option.
    """
    n = case_count(cases)
    if group is not None and not isinstance(group, Pilot):
        raise ValueError(f"group must be an ehs_jax.Pilot or None, got {group!r}")
    if group is not None:
        group.validate()
    static, init_trajectory, traced = prepare_batch(cases, controller, gains=gains, setup=setup, scenario=scenario, t_final=t_final,
                                  solver=solver, rtol=rtol, atol=atol, dt=dt, max_steps=max_steps,
                                  t_settle=t_settle, u_limit=u_limit, save_every=save_every, save_dt=save_dt,
                                  fields=fields, init_trajectory=init_trajectory,
                                  divergence_threshold=divergence_threshold, stages=stages,
                                  lanes=(group or Pilot()).lanes)
    devices = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), ("cases",))
    shard, replicate = NamedSharding(mesh, PartitionSpec("cases")), NamedSharding(mesh, PartitionSpec())
    placed = place(traced, replicate)  # the programs' copy; traced itself stays process-local
    name = controller if isinstance(controller, str) else repr(controller)
    D = len(devices)

    start = time.perf_counter()
    refilled = refills(static)
    order = None
    # lockstep: chunks of similar cases; refilled lanes: a queue per device, hardest first
    size = chunk_size if refilled or group is None else min(chunk_size, group.chunk_size)
    few = n <= (D * static.lanes if refilled else size)
    if group is not None and static.solver.adaptive and static.n_sub == 0 and not few:
        pilot, _, _ = _run_chunks(group.static(static), init_trajectory, placed, cases, _chunks(n, chunk_size, D),
                               shard, None)
        order = group.order(pilot.n_steps, pilot.n_rejected)
    index = [(np.arange(n) if order is None else order)[i] for i in _chunks(n, size, D)]
    if refilled:  # device d runs every D-th case of a chunk, so that each device's queue is hardest first
        index = [np.concatenate([c[d::D] for d in range(D)]) for c in index]
    bar = progress_bar(len(index), f"{name} [{scenario.name}]", progress)
    metrics, record, iterations = _run_chunks(static, init_trajectory, placed, cases, index, shard, bar)
    bar.close()
    trajectories = None if record is None else solution(static, traced, metrics, record)
    efficiency = None
    if refilled:  # the cases' steps (padding included) over the lanes' iterations, a device's idle time counted
        steps = sum(int(np.sum(metrics.n_steps[i]) + np.sum(metrics.n_rejected[i])) for i in index)
        efficiency = steps / max(iterations * min(static.lanes, len(index[0]) // D) * D, 1)
    return BatchResult(name, scenario, metrics, trajectories, time.perf_counter() - start, order, efficiency)


def _run_chunks(static, init_trajectory, traced, cases, index, shard, bar):
    """(metrics, record or None) of every case, in the cases' own order, from the chunks of cases index[0], ...

    A case may appear in more than one chunk (the last chunk's padding): each copy runs the same case.
    """
    pending, done = None, []
    for i in range(len(index) + 1):
        # dispatch chunk i before collecting chunk i - 1, so that the host's
        # gather overlaps the devices' work
        launched = None
        if i < len(index):
            launched = batch_program(static, init_trajectory, shard.mesh, traced, place(cases.take(index[i]), shard))
        if pending is not None:
            done.append(fetch(pending))
            if bar is not None:
                bar.update(1)
        pending = launched
    metrics, record = _concatenate(done, np.concatenate(index), case_count(cases))
    # the iterations of each chunk's slowest device
    return metrics, record, int(sum(np.max(p[2][:, 0]) for p in done))


def _concatenate(parts, ids, n):
    """The chunks' results in case order: row k of their concatenation is case ids[k]."""
    def gather(*a):
        rows = np.concatenate(a)
        out = np.empty((n,) + rows.shape[1:], rows.dtype)
        out[ids] = rows
        return out

    metrics = jax.tree_util.tree_map(gather, *[p[0] for p in parts])
    if parts[0][1] is None:
        return metrics, None
    return metrics, jax.tree_util.tree_map(gather, *[p[1] for p in parts])
