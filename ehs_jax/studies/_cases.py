"""Random uncertainty cases: true plants, disturbances, initial states and estimates.

:func:`sample_cases` draws a :class:`Cases` pytree whose every leaf has a
leading case axis of length n, ready for :func:`ehs_jax.run_batch` (which
``vmap`` s over it) or for indexing one case out with :meth:`Cases.case`.

The parametric uncertainty is the paper's: theta = (1/m, d_n, 4 beta_e/Vt)
uniform over Omega_theta (:class:`~ehs_jax.Bounds`).  The uncertain
nonlinearity d~ = d - d_n is a bounded time function whose amplitude budget
keeps Assumption 1, |d~| <= delta_d, true including the friction mismatch
(the plant's Stribeck or Coulomb law against the controller's tanh model: at
most max(F_brk, Fc)/m, :attr:`~ehs_jax.PlantParams.friction_bound`).
"""

from __future__ import annotations

from typing import NamedTuple

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from .. import _validation as v
from ..cylinder import CylinderParams
from ..disturbances import MultisineDisturbance
from ..params import Bounds, PlantParams, plant_with_theta, theta_from_plant, with_fields

__all__ = ["Cases", "Spreads", "CylinderSpreads", "sample_cases", "DISTURBANCE_KINDS", "case_count",
           "broadcast_cylinder"]

DISTURBANCE_KINDS = ("constant", "sinusoid", "multisine", "mixed")


class Spreads(NamedTuple):
    """Relative half-widths of uniform spreads of the true plant around the model.

    E.g. b = 0.2 draws the true damping in [0.8, 1.2] x the model's.  These
    parameters are not adapted; with nonzero spreads the cases leave the
    paper's matched setting (their effect is not bounded by delta_d).
    """

    b: float = 0.0
    Ctm: float = 0.0
    kq: float = 0.0
    Fc: float = 0.0
    Ps: float = 0.0


class CylinderSpreads(NamedTuple):
    """Relative half-widths of the two-chamber cylinder's uniform spreads (:class:`~ehs_jax.CylinderParams`).

    split: the chambers' volumes at the centre, V1_0 + s V and V2_0 - s V
      about the nominal ones, with s uniform in [-split, split] and V the
      nominal (V1_0 + V2_0)/2: the total, hence the paper's
      theta3 = 4 beta_e / Vt, stays the drawn one; the asymmetry is unmodeled.
    C_in, C_ext, air_fraction: e.g. 0.5 draws each in [0.5, 1.5] x nominal.
    alpha: the area ratio, alpha (1 + [-alpha, alpha]) (default 0: the paper's double rod).

    Defaults: +-10 % volume split, leakages and air content within a factor
    [0.5, 1.5] of nominal (seal wear, oil condition), alpha exact.
    """

    split: float = 0.1
    C_in: float = 0.5
    C_ext: float = 0.5
    air_fraction: float = 0.5
    alpha: float = 0.0


class Cases(NamedTuple):
    """A batch of n uncertainty cases (leading axis n on every leaf).

    plant: true :class:`PlantParams`, fields (n,).
    disturbance: :class:`MultisineDisturbance`, offset (n,), tones (n, K).
    x0: (n, 4) initial plant state (x_L [m], v [m/s], P_L [Pa], x_v [m]).
    theta_hat0: (n, 3) initial estimates.
    beta_drift: (n,) relative drift rate of beta_e [1/s] (beta_e(t) = beta_e (1 + beta_drift t)).
    noise_key: (n,) PRNG keys of the measurement noise.
    cylinder: :class:`~ehs_jax.CylinderParams`, fields (n,): the two-chamber
      cylinder, used by scenarios with ``plant="two-chamber"`` (None: none drawn).
    """

    plant: PlantParams
    disturbance: MultisineDisturbance
    x0: Array
    theta_hat0: Array
    beta_drift: Array
    noise_key: Array
    cylinder: CylinderParams | None = None

    @property
    def n(self) -> int:
        return case_count(self)

    @property
    def theta(self) -> Array:
        """(n, 3) true parameters (1/m, d_n, 4 beta_e/Vt)."""
        return theta_from_plant(self.plant, self.disturbance.offset)

    def case(self, i: int) -> "Cases":
        """Case i, without the leading axis."""
        return jax.tree_util.tree_map(lambda a: a[i], self)

    def take(self, index) -> "Cases":
        """The sub-batch cases[index] (an int array or slice)."""
        return jax.tree_util.tree_map(lambda a: a[index], self)


def case_count(cases: Cases) -> int:
    """The common leading length of every leaf; ValueError if the leaves disagree or are empty."""
    if not isinstance(cases, Cases):
        raise ValueError(f"expected ehs_jax.Cases (from sample_cases), got {type(cases).__name__}")
    leaves = jax.tree_util.tree_leaves(cases)
    lengths = {np.shape(leaf)[0] if np.ndim(leaf) else None for leaf in leaves}
    if None in lengths:
        raise ValueError("every leaf of Cases needs a leading case axis; found a scalar leaf")
    if len(lengths) != 1:
        raise ValueError(f"Cases leaves disagree on the number of cases: leading lengths {sorted(lengths)}")
    (n,) = lengths
    if n == 0:
        raise ValueError("empty batch: Cases holds no case")
    return int(n)


def broadcast_cylinder(cyl: CylinderParams, n: int) -> CylinderParams:
    """cyl with every field broadcast to (n,)."""
    dtype = jnp.result_type(float)
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a, dtype), (n,)), cyl)


def _sample_cylinder(key, n, cyl: CylinderParams, sp: CylinderSpreads) -> CylinderParams:
    k_split, k_in, k_ext, k_air, k_alpha = jax.random.split(key, 5)
    shift = 0.5 * (jnp.asarray(cyl.V1_0) + jnp.asarray(cyl.V2_0)) * _uniform(k_split, n, -sp.split, sp.split)
    drawn = dict(V1_0=cyl.V1_0 + shift, V2_0=cyl.V2_0 - shift, C_in=_spread(k_in, n, cyl.C_in, sp.C_in),
                 C_ext=_spread(k_ext, n, cyl.C_ext, sp.C_ext),
                 air_fraction=_spread(k_air, n, cyl.air_fraction, sp.air_fraction),
                 alpha=_spread(k_alpha, n, cyl.alpha, sp.alpha))
    return dataclasses.replace(broadcast_cylinder(cyl, n), **drawn)


def _uniform(key, n, lo, hi):
    return jax.random.uniform(key, (n,), minval=lo, maxval=hi, dtype=jnp.result_type(float))


def _spread(key, n, nominal, rel):
    return nominal * (1.0 + _uniform(key, n, -rel, rel))


def _tones(key, n, n_tones, kind, budget, band):
    """Amplitudes, frequencies and phases (n, K) of d~ for one disturbance kind per case."""
    k_kind, k_amp, k_w, k_ph, k_split, k_level = jax.random.split(key, 6)
    dtype = jnp.result_type(float)
    omega = jax.random.uniform(k_w, (n, n_tones), minval=band[0], maxval=band[1], dtype=dtype)
    phase = jax.random.uniform(k_ph, (n, n_tones), maxval=2 * np.pi, dtype=dtype)
    level = budget * jax.random.uniform(k_level, (n,), dtype=dtype)  # sum |a_k| in [0, budget)
    weights = jax.random.uniform(k_split, (n, n_tones), minval=0.5, maxval=1.0, dtype=dtype)
    multisine = level[:, None] * weights / jnp.sum(weights, axis=1, keepdims=True)
    single = jnp.zeros((n, n_tones), dtype).at[:, 0].set(level)
    choice = {"constant": 0, "sinusoid": 1, "multisine": 2}
    if kind == "mixed":
        which = jax.random.randint(k_kind, (n,), 0, 3)
    else:
        which = jnp.full((n,), choice[kind])
    amplitude = jnp.where((which == 0)[:, None], 0.0, jnp.where((which == 1)[:, None], single, multisine))
    return amplitude, omega, phase


def _check_options(n, disturbance, n_tones, band, spreads, x0_spread, theta_hat0, drift, cylinder_spreads):
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if disturbance not in DISTURBANCE_KINDS:
        raise ValueError(f"disturbance must be one of {DISTURBANCE_KINDS}, got {disturbance!r}")
    if not isinstance(n_tones, int) or n_tones < 1:
        raise ValueError(f"n_tones must be a positive int, got {n_tones!r}")
    lo, hi = (float(b) for b in band)
    if not 0 < lo < hi:
        raise ValueError(f"band must be (omega_min, omega_max) with 0 < min < max [rad/s], got {band!r}")
    for kind, sp in (("Spreads", spreads), ("CylinderSpreads", cylinder_spreads)):
        for name, rel in sp._asdict().items():
            if not 0 <= rel < 1:
                raise ValueError(f"{kind}.{name} must be in [0, 1), got {rel!r}")
    v.nonnegative("x0_spread", x0_spread)
    v.shape("x0_spread", x0_spread, (4,))
    v.nonnegative("drift", drift)
    if isinstance(theta_hat0, str) and theta_hat0 not in ("nominal", "random"):
        raise ValueError(f"theta_hat0 must be 'nominal', 'random' or a (3,) array, got {theta_hat0!r}")


def sample_cases(key: ArrayLike, n: int, *, model: PlantParams | None = None, bounds: Bounds | None = None,
                 disturbance: str = "mixed", n_tones: int = 8, band=(2.0, 20.0),
                 amplitude: float | None = None, spreads: Spreads = Spreads(),
                 x0_spread=(2e-3, 0.02, 2e5, 0.0), theta_hat0="random", drift: float = 0.0,
                 cylinder: CylinderParams | None = None,
                 cylinder_spreads: CylinderSpreads = CylinderSpreads()) -> Cases:
    """Draw n uncertainty cases.

    Args:
      key: a JAX PRNG key.  n: number of cases (>= 1).
      model: the controller's nominal plant (default :class:`PlantParams`);
        the true plant is this with m and beta_e replaced (theta1 = 1/m and
        theta3 = 4 beta_e/Vt uniform over Omega_theta) and the optional spreads.
      bounds: the uncertainty set (default :class:`Bounds`).
      disturbance: the shape of d~: "constant" (d~ = 0: d = d_n), "sinusoid"
        (one tone), "multisine" (n_tones tones of random phase in the band:
        band-limited noise) or "mixed" (each case draws one of the three).
        d_n = theta2 is uniform over [theta2min, theta2max] in every case.
      n_tones: tones per case (K).  band: (omega_min, omega_max) [rad/s].
      amplitude: the budget of sum |a_k| [m/s^2]; each case draws its level
        uniformly in [0, budget).  Default: delta_d - max over the cases of
        max(F_brk, Fc)/m,
        so that |d~| including the friction mismatch stays <= delta_d.
      spreads: :class:`Spreads` of the unadapted plant parameters.
      x0_spread: (4,) half-widths of a uniform initial state around rest
        (x_L [m], v [m/s], P_L [Pa], x_v [m]).
      theta_hat0: "random" (uniform over Omega_theta), "nominal" (the model's
        theta with d_n = 0) or a (3,) array used for every case.
      drift: half-width of the uniform relative drift rate of beta_e [1/s]
        (oil temperature); 0 keeps beta_e constant.
      cylinder: the nominal two-chamber cylinder (default
        :class:`~ehs_jax.CylinderParams`); each case draws its own by
        ``cylinder_spreads`` (:class:`CylinderSpreads`), on a stream of its
        own: the other fields are the same with or without it.
    Returns:
      :class:`Cases` with leading axis n.
    Raises:
      ValueError: for a bad option, or a disturbance budget that Assumption 1 leaves no room for.
    """
    model = PlantParams() if model is None else model
    bounds = Bounds() if bounds is None else bounds
    _check_options(n, disturbance, n_tones, band, spreads, x0_spread, theta_hat0, drift, cylinder_spreads)
    cylinder = CylinderParams() if cylinder is None else cylinder
    if not isinstance(cylinder, CylinderParams):
        raise ValueError(f"cylinder must be an ehs_jax.CylinderParams, got {type(cylinder).__name__}")
    n = int(n)
    keys = jax.random.split(key, 13)
    lo, hi = jnp.asarray(bounds.theta_min), jnp.asarray(bounds.theta_max)
    theta = jnp.stack([_uniform(keys[i], n, lo[i], hi[i]) for i in range(3)], axis=1)
    sp = spreads
    fields = {name: _spread(keys[3 + i], n, getattr(model, name), getattr(sp, name))
              for i, name in enumerate(Spreads._fields)}
    fc_ratio = fields["Fc"] / model.Fc if float(model.Fc) > 0 else 1.0
    fields.update(F_brk=model.F_brk * fc_ratio)  # the breakaway force spreads with Fc
    others = {f: jnp.full((n,), getattr(model, f), jnp.result_type(float))
              for f in PlantParams.__dataclass_fields__ if f not in fields}
    plant = plant_with_theta(with_fields(model, **fields, **others), theta)

    friction_gap = jnp.maximum(plant.F_brk, plant.Fc) / plant.m
    if amplitude is None:
        budget = float(bounds.delta_d) - float(jnp.max(friction_gap))
        if budget <= 0:
            raise ValueError(f"delta_d = {bounds.delta_d} leaves no room for d~ beyond the friction mismatch "
                             f"max(F_brk, Fc)/m up to {float(jnp.max(friction_gap)):.3g} m/s^2; pass amplitude "
                             "explicitly")
    else:
        v.nonnegative("amplitude", amplitude)
        budget = float(amplitude)
    amp, omega, phase = _tones(keys[8], n, n_tones, disturbance, budget, band)
    dist = MultisineDisturbance(theta[:, 1], amp, omega, phase)

    half = jnp.asarray(x0_spread, jnp.result_type(float))
    x0 = half * jax.random.uniform(keys[9], (n, 4), minval=-1.0, maxval=1.0, dtype=half.dtype)
    if isinstance(theta_hat0, str) and theta_hat0 == "random":
        th0 = lo + (hi - lo) * jax.random.uniform(keys[10], (n, 3), dtype=half.dtype)
    elif isinstance(theta_hat0, str):
        th0 = jnp.broadcast_to(theta_from_plant(model), (n, 3))
    else:
        v.shape("theta_hat0", theta_hat0, (3,))
        th0 = jnp.broadcast_to(jnp.asarray(theta_hat0, half.dtype), (n, 3))
    beta_drift = _uniform(keys[11], n, -drift, drift) if drift > 0 else jnp.zeros(n, half.dtype)
    noise_key = jax.random.split(keys[12], n)
    cyl = _sample_cylinder(jax.random.fold_in(key, 13), n, cylinder, cylinder_spreads)
    return Cases(plant, dist, x0, th0, beta_drift, noise_key, cyl)
