"""Worst-case search: projected gradient ascent of the tracking error over the uncertainty set.

The search moves, per start, six numbers scaled to the unit box q in [0, 1]^6:
theta = (1/m, d_n, 4 beta_e/Vt) over Omega_theta, and one disturbance tone
d~ = a sin(omega t + phi) with a in [0, a_max], omega in the band and phi in
[0, 2 pi).  Every point of the box satisfies the paper's assumptions, so the
worst case found is one the theorem covers.  Each iteration takes an optax
step on -rms_e and projects back (clip; phi wraps).  Many random starts run at
once under ``vmap``; the gradient of the whole simulation is forward mode
(six tangents), the cheaper mode for six inputs.

The search is compared with plain random sampling of the same box at the same
number of simulations.
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array
from jax.typing import ArrayLike

from .._progress import progress_bar
from .._validation import positive_number
from ._batch import MATCHED, Scenario, run_case, prepare_batch
from ._setup import Setup, default_setup
from ._cases import Cases, broadcast_cylinder
from ..cylinder import CylinderParams
from ..devices import case_sharding, fetch, per_device, place, replicate
from ..disturbances import MultisineDisturbance
from ..params import plant_with_theta, theta_from_plant, with_fields
from ..controllers._arc import ARCConfig
from ..controllers._laws import Controller, resolve_controller
from ..simulation import diverged, failed
from ..numerics._solvers import DEFAULT_ATOL, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER

__all__ = ["SearchBox", "WorstCase", "worst_case_search", "cases_from_unit"]

N_SEARCH = 6


class SearchBox(NamedTuple):
    """The box searched: theta in [theta_min, theta_max], a in [0, amplitude], omega in band."""

    theta_min: Array
    theta_max: Array
    amplitude: float
    band: tuple = (2.0, 20.0)


def _default_box(setup: Setup) -> SearchBox:
    b, p = setup.bounds, setup.model
    # keep |d~| + friction mismatch <= delta_d over the whole box (m >= 1/theta1max)
    a_max = float(b.delta_d) - float(p.friction_bound) * float(b.theta_max[0])
    if a_max <= 0:
        raise ValueError("delta_d leaves no room for a disturbance tone beyond the friction mismatch")
    return SearchBox(jnp.asarray(b.theta_min), jnp.asarray(b.theta_max), a_max)


def cases_from_unit(q: ArrayLike, box: SearchBox, setup: Setup) -> Cases:
    """Cases (leading axis n) from unit-box points q (n, 6); x0 = 0, theta_hat0 = the model's."""
    q = jnp.asarray(q)
    n = q.shape[0]
    lo, hi = jnp.asarray(box.theta_min), jnp.asarray(box.theta_max)
    theta = lo + (hi - lo) * q[:, :3]
    model = setup.model
    dtype = q.dtype
    plant = plant_with_theta(with_fields(model, **{f: jnp.full((n,), getattr(model, f), dtype)
                                                   for f in model.__dataclass_fields__}), theta)
    w_lo, w_hi = box.band
    dist = MultisineDisturbance(theta[:, 1], box.amplitude * q[:, 3:4], (w_lo + (w_hi - w_lo) * q[:, 4:5]),
                                2 * jnp.pi * q[:, 5:6])
    th0 = jnp.broadcast_to(theta_from_plant(model).astype(dtype), (n, 3))
    return Cases(plant, dist, jnp.zeros((n, 4), dtype), th0, jnp.zeros(n, dtype), jax.random.split(jax.random.key(0), n),
                 broadcast_cylinder(CylinderParams(), n))


def _project(q: ArrayLike) -> Array:
    return jnp.concatenate([jnp.clip(q[..., :5], 0.0, 1.0), jnp.mod(q[..., 5:], 1.0)], axis=-1)


class WorstCase(NamedTuple):
    """Result of :func:`worst_case_search` (NumPy).

    q: (6,) unit-box point of the worst case found; theta (3,), amplitude,
    omega, phase: its physical values; rms_e [m] and status there.
    history: (n_iters + 1, n_starts) rms_e of every iterate.
    random_rms: (n_random,) rms_e of uniform random samples at the same number
    of simulations; random_worst their max (inf if one diverged); ratio =
    rms_e / random_worst (NaN where either is a divergence).
    n_simulations: simulations used by the search (each with its gradient).
    search_s, random_s: wall times [s] (compile included).
    random_diverged: how many of the random samples diverged.
    """

    q: np.ndarray
    theta: np.ndarray
    amplitude: float
    omega: float
    phase: float
    rms_e: float
    status: int
    history: np.ndarray
    random_rms: np.ndarray
    random_worst: float
    ratio: float
    n_simulations: int
    search_s: float
    random_s: float
    random_diverged: int = 0

    def as_dict(self) -> dict:
        """JSON-ready summary; a diverged worst case has rms_e (and ratio) None and status DIVERGED."""
        finite = lambda v: float(v) if np.isfinite(v) else None  # noqa: E731
        return {"rms_e": finite(self.rms_e), "status": self.status, "theta": self.theta.tolist(),
                "disturbance": {"amplitude": self.amplitude, "omega": self.omega, "phase": self.phase},
                "random_worst_rms_e": finite(self.random_worst), "ratio_to_random": finite(self.ratio),
                "random_diverged": self.random_diverged,
                "n_simulations": self.n_simulations, "best_initial_rms_e": finite(np.nanmax(self.history[0])),
                # the search's budget against what it found: after k ascent steps, (k + 1) n_starts simulations
                "max_rms_e_by_iteration": [finite(np.nanmax(h)) for h in self.history],
                "search_s": self.search_s, "random_s": self.random_s}


def _rms(static, init_trajectory, traced, box, setup, q_one):
    case = jax.tree_util.tree_map(lambda a: a[0], cases_from_unit(q_one[None], box, setup))
    metrics, _ = run_case(static, init_trajectory, traced, case)
    return metrics.rms_e, metrics.status


def _with_config(traced, config):
    return traced if config is None else traced._replace(config=config)  # None: a law without variants


def _over_starts(one, mesh, traced, configs, box, setup, q):
    """one(loop inputs, box, setup, point (6,)) over (n_c, n, 6) points, row c on controller configs[c].

    The starts (axis 1) are split over mesh's devices, one program each (:func:`~ehs_jax.per_device`).
    """
    def run(traced, configs, box, setup, q):
        def family(config, q_c):
            d = _with_config(traced, config)
            return jax.vmap(lambda x: one(d, box, setup, x))(q_c)

        return jax.vmap(family)(configs, q)

    return per_device(run, mesh, shared=4, axis=1)(traced, configs, box, setup, q)


def _forward_impl(static, init_trajectory, mesh, traced, configs, box, setup, q):
    """(n_c, n, 6) points -> (rms_e, status), each (n_c, n); row c runs controller configs[c]."""
    return _over_starts(functools.partial(_rms, static, init_trajectory), mesh, traced, configs, box, setup, q)


def _value_and_grad_impl(static, init_trajectory, mesh, traced, configs, box, setup, q):
    """(n_c, n, 6) points -> (rms_e (n_c, n), status (n_c, n), d rms_e / d q (n_c, n, 6)), forward mode."""
    def one(d, box, setup, q_one):
        eye = jnp.eye(N_SEARCH, dtype=q_one.dtype)
        value, tangent, status = jax.vmap(
            lambda t: jax.jvp(lambda x: _rms(static, init_trajectory, d, box, setup, x), (q_one,), (t,), has_aux=True),
            out_axes=(None, 0, None))(eye)
        return value, status, tangent

    return _over_starts(one, mesh, traced, configs, box, setup, q)


# Module-level, with only the loop's structure and the devices static: the ARC
# family (ARC, DRC, AC, nominal differ in traced weights) shares one compilation
# per scenario, and several of them are searched at once along a leading controller axis.
_forward = jax.jit(_forward_impl, static_argnums=(0, 1, 2))
_value_and_grad = jax.jit(_value_and_grad_impl, static_argnums=(0, 1, 2))


def _stable(status):
    """Bool: the run reached t_final (its rms_e and gradient are usable)."""
    return ~failed(np.asarray(status))


def _score(rms, status):
    """What the search ranks: rms_e; +inf for a divergence (the worst case there is); -inf where the
    integrator stopped the run (MAX_STEPS: no verdict on the loop there)."""
    status = np.asarray(status)
    return np.where(diverged(status), np.inf, np.where(_stable(status), rms, -np.inf))


def _lanes(n: int, shared: tuple, devices) -> tuple:
    """(mesh, put, shared placed): n starts over the devices that divide n; put(q) places points (n_c, n, 6) there.

    The points stay process-local between iterations (the optimizer's state
    too); only the compiled programs see them split over the devices.
    """
    sharding = case_sharding(n, devices, axis=1)
    return sharding.mesh, lambda q: place(q, sharding), replicate(shared, sharding.mesh)


def _single(controllers) -> bool:
    return isinstance(controllers, (str, ARCConfig, Controller))


def _family(controllers) -> tuple[list, Any, Any]:
    """(names, the controller to prepare the batch with, stacked variants or None) of the controllers
    searched together: variants of one law on a leading axis, or one controller alone.

    The batch is prepared with the first controller, as ``run_batch`` prepares it (its variant traced):
    the search's runs replace that variant by each row's, and its fixed-step dt check is ``run_batch``'s.
    """
    items = [controllers] if _single(controllers) else list(controllers)
    if not items:
        raise ValueError("controller: give at least one controller")
    resolved = [resolve_controller(c) for c in items]
    names = [c if isinstance(c, str) else repr(c) for c in items]
    if len(items) == 1 and resolved[0][1] is None:
        return names, items[0], None
    if any(variant is None for _, variant in resolved) or len({law for law, _ in resolved}) > 1:
        raise ValueError(f"controllers searched together must be variants of one law (the ARC family), got {names}; "
                         "search a law without variants (PID) alone")
    if len(set(names)) != len(names):
        raise ValueError(f"controllers searched together must differ, got {names}")
    configs = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x, jnp.result_type(float)) for x in a]),
                                     *(variant for _, variant in resolved))
    return names, items[0], configs


def worst_case_search(key: ArrayLike, controller="arc", *, n_starts: int = 16, n_iters: int = 10,
                      learning_rate: float = 0.05, gains=None, setup: Setup | None = None,
                      scenario: Scenario = MATCHED, t_final: float | None = None, t_settle: float | None = None,
                      solver=DEFAULT_SOLVER, rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                      dt: float | None = None, max_steps: int = DEFAULT_MAX_STEPS,
                      box: SearchBox | None = None, devices=None, progress: bool = False):
    """Search the uncertainty box for the case of largest rms tracking error.

    Args:
      key: PRNG key (starts and the random baseline).
      controller: one controller (name or :class:`~ehs_jax.ARCConfig`), or a
        sequence of ARC-family controllers searched together in one compiled
        program (same starts, same random baseline, one leading controller
        axis: far cheaper than one search each, because a few lanes cost
        nearly as much as many).  PID is searched alone.
      gains, setup, scenario, t_final, t_settle: as in :func:`ehs_jax.run_batch`
        (gains shared by every controller of a sequence).
      solver, rtol, atol, dt, max_steps: the numerics, as in :func:`ehs_jax.simulate`.
      n_starts: random starts ascended at once.  n_iters: ascent steps.
      learning_rate: Adam step in unit-box coordinates.
      box: :class:`SearchBox` (default: Omega_theta and a tone amplitude that
        keeps |d~| <= delta_d including the friction mismatch).
      devices: the starts are sharded over these (default those of
        ``jax.devices()`` that divide n_starts: every process's, across processes).
    Returns:
      :class:`WorstCase` for one controller; {name: :class:`WorstCase`} for a
      sequence (search_s and random_s are then the joint wall times).  A start
      that diverges counts as the worst case (status DIVERGED); its gradient is not used, nor that of
      a start the integrator stopped (MAX_STEPS), which is no candidate.
    """
    for name, value in (("n_starts", n_starts), ("n_iters", n_iters)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    positive_number("learning_rate", learning_rate, " (the search ascends)")
    names, prepared, configs = _family(controller)
    n_c = len(names)
    setup = default_setup() if setup is None else setup
    box = _default_box(setup) if box is None else box
    k_start, k_random = jax.random.split(key)
    dtype = jnp.result_type(float)
    q0 = jax.random.uniform(k_start, (n_starts, N_SEARCH), dtype=dtype)
    static, init_trajectory, traced = prepare_batch(cases_from_unit(q0, box, setup), prepared,
                                  gains=gains, setup=setup, scenario=scenario, t_final=t_final, t_settle=t_settle,
                                  solver=solver, rtol=rtol, atol=atol, dt=dt, max_steps=max_steps, adjoint="forward")
    q = jnp.broadcast_to(q0, (n_c, n_starts, N_SEARCH))
    mesh, put, shared = _lanes(n_starts, (traced, configs, box, setup), devices)

    opt = optax.adam(learning_rate)
    opt_state = opt.init(q)
    history, statuses, points = [], [], []
    start = time.perf_counter()
    bar = progress_bar(n_iters + 1, f"worst-case search {'+'.join(names)}", progress)
    for it in range(n_iters + 1):
        value, status, grad = fetch(_value_and_grad(static, init_trajectory, mesh, *shared, put(q)))
        history.append(value)
        statuses.append(status)
        points.append(np.asarray(q))
        bar.set_postfix_str(f"max rms_e {np.nanmax(value) * 1e6:.1f} um")
        bar.update(1)
        if it == n_iters:
            break
        usable = np.isfinite(grad) & _stable(status)[..., None]
        ascent = jnp.asarray(np.where(usable, -grad, 0.0))  # optax minimises; Adam is invariant to the scale
        with jax.numpy_dtype_promotion("standard"):  # optax mixes Python floats and int32 counts
            updates, opt_state = opt.update(ascent, opt_state, q)
        q = _project(optax.apply_updates(q, updates))
    bar.close()
    search_s = time.perf_counter() - start

    n_random = n_starts * (n_iters + 1)
    start = time.perf_counter()
    q_random = jax.random.uniform(k_random, (n_random, N_SEARCH), dtype=dtype)
    mesh_r, put_r, shared_r = _lanes(n_random, (traced, configs, box, setup), devices)
    random_rms, random_status = fetch(_forward(static, init_trajectory, mesh_r, *shared_r,
                                               put_r(jnp.broadcast_to(q_random, (n_c,) + q_random.shape))))
    random_s = time.perf_counter() - start

    hist, stat, pts = np.stack(history, axis=1), np.stack(statuses, axis=1), np.stack(points, axis=1)
    results = {name: _result(hist[c], stat[c], pts[c], random_rms[c], random_status[c], box, n_random,
                             search_s, random_s) for c, name in enumerate(names)}
    return results[names[0]] if _single(controller) else results


def _result(hist, stat, pts, random_rms, random_status, box, n_random, search_s, random_s) -> WorstCase:
    """One controller's WorstCase from its (n_iters + 1, n_starts) history."""
    score = _score(hist, stat)
    i, j = np.unravel_index(np.argmax(np.nan_to_num(score, nan=-np.inf)), score.shape)
    best_q = pts[i, j]
    lo, hi = np.asarray(box.theta_min), np.asarray(box.theta_max)
    random_score = _score(random_rms, random_status)
    random_worst = float(np.max(random_score))
    best = float(hist[i, j]) if np.isfinite(score[i, j]) else (float("inf") if score[i, j] > 0 else float("nan"))
    return WorstCase(q=best_q, theta=lo + (hi - lo) * best_q[:3], amplitude=float(box.amplitude * best_q[3]),
                     omega=float(box.band[0] + (box.band[1] - box.band[0]) * best_q[4]),
                     phase=float(2 * np.pi * best_q[5]), rms_e=best, status=int(stat[i, j]), history=hist,
                     random_rms=random_rms, random_worst=random_worst,
                     # a ratio to a divergence (either side) is no number: None in as_dict
                     ratio=best / random_worst if np.isfinite(best) and np.isfinite(random_worst) and random_worst > 0
                     else float("nan"),
                     n_simulations=n_random, search_s=search_s, random_s=random_s,
                     random_diverged=int(np.sum(diverged(np.asarray(random_status)))))
