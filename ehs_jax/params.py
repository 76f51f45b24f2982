"""Parameter pytrees: the plant, the ARC gains, the PID gains, the uncertainty bounds.

All are frozen dataclasses registered as JAX pytrees, so every field can be a
traced value (``jit``/``vmap``/``grad`` reach each parameter) and
``dataclasses.replace(p, m=60.0)`` makes a perturbed copy.  Concrete values are
validated at construction and raise ``ValueError``; traced values are never
checked (see :mod:`ehs_jax._validation`).

Defaults are the benchmark set of the design notes (SI units): a laboratory
double-rod actuator typical of the follow-up ARC literature, and the paper's
servovalve (eq. (4)-(5)).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from . import _validation as v

__all__ = ["PlantParams", "ARCGains", "PIDGains", "Bounds", "theta_from_plant", "default_bounds", "replace",
           "VALVE_CURRENT_LIMIT", "plant_with_theta", "with_fields"]

VALVE_CURRENT_LIMIT = 0.03
"""The servovalve's rated current [A] (the design notes' u_max): the current a study counts against
and the realistic scenario's clip."""


def _pytree(cls):
    """Frozen dataclass + pytree whose *unflatten bypasses __init__*.

    Users' construction runs ``__post_init__`` validation; JAX's own
    reconstruction (tracers, cotangents from ``grad``, optax updates via
    ``tree_map``) must not, since those leaves are not parameter values.
    """
    cls = dataclass(frozen=True)(cls)
    names = tuple(f.name for f in dataclasses.fields(cls))
    keys = tuple(jax.tree_util.GetAttrKey(n) for n in names)

    def flatten_with_keys(obj):
        return tuple(zip(keys, (getattr(obj, n) for n in names))), None

    def unflatten(_, leaves):
        obj = object.__new__(cls)
        for n, leaf in zip(names, leaves):
            object.__setattr__(obj, n, leaf)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten,
                                            lambda obj: (tuple(getattr(obj, n) for n in names), None))
    return cls


@_pytree
class PlantParams:
    """Electro-hydraulic plant, eq. (1)-(6).  All SI.

    Fields:
      m [kg] load mass; A [m^2] ram area; b [N s/m] viscous damping;
      Fc [N] Coulomb friction; v_s [m/s] tanh smoothing velocity of the controller's
      friction model Fc tanh(v/v_s); F_brk [N] breakaway force and v_brk [m/s]
      breakaway velocity of the true plant's Stribeck friction (F_brk >= Fc);
      Vt [m^3] total volume; beta_e [Pa] bulk modulus; Ctm [m^3/(s Pa)] leakage;
      kq [m^2/(s sqrt(Pa))] = C_d w / sqrt(rho); Ps [Pa] supply pressure;
      tau [s], K [m/A]: reduced first-order valve (5);
      valve_b0, valve_a2, valve_a1, valve_a0: full third-order valve (4),
      x_v/i = b0 / (s^3 + a2 s^2 + a1 s + a0).
    Any field may carry leading batch axes (one value per case).
    """

    m: ArrayLike = 40.0
    A: ArrayLike = 2e-4
    b: ArrayLike = 80.0
    Fc: ArrayLike = 10.0
    v_s: ArrayLike = 0.01
    F_brk: ArrayLike = 12.0
    v_brk: ArrayLike = 1e-3
    Vt: ArrayLike = 2e-4
    beta_e: ArrayLike = 2e8
    Ctm: ArrayLike = 5e-12
    kq: ArrayLike = 3.9e-4
    Ps: ArrayLike = 7e6
    tau: ArrayLike = 0.00636
    K: ArrayLike = 0.0324
    valve_b0: ArrayLike = 1.31e8
    valve_a2: ArrayLike = 4092.0
    valve_a1: ArrayLike = 2.62e7
    valve_a0: ArrayLike = 4.03e9

    def __post_init__(self):
        for name in ("m", "A", "Vt", "beta_e", "kq", "Ps", "tau", "K", "v_s", "v_brk",
                     "valve_b0", "valve_a2", "valve_a1", "valve_a0"):
            v.positive(f"PlantParams.{name}", getattr(self, name))
        for name in ("b", "Fc", "Ctm", "F_brk"):
            v.nonnegative(f"PlantParams.{name}", getattr(self, name))
        fc, brk = v.concrete(self.Fc), v.concrete(self.F_brk)
        if fc is not None and brk is not None and not np.all(brk >= fc):
            raise ValueError(f"PlantParams.F_brk (breakaway force) must be >= Fc, got F_brk={self.F_brk!r}, "
                             f"Fc={self.Fc!r}")

    @property
    def friction_bound(self):
        """max over v of |F_plant - F_model| [N] for every friction law here: max(F_brk, Fc)."""
        return jnp.maximum(self.F_brk, self.Fc)

    @property
    def theta3(self):
        """theta_3 = 4 beta_e / Vt [Pa/m^3]."""
        return 4.0 * self.beta_e / self.Vt


def theta_from_plant(p: PlantParams, d_n: ArrayLike = 0.0) -> Array:
    """The paper's parameter vector theta = (1/m, d_n, 4 beta_e / Vt), shape (..., 3)."""
    return jnp.stack(jnp.broadcast_arrays(1.0 / jnp.asarray(p.m), jnp.asarray(d_n), p.theta3), axis=-1)


def plant_with_theta(p: PlantParams, theta: ArrayLike) -> PlantParams:
    """The plant p with the mass and bulk modulus of theta (..., 3): m = 1/theta_1, beta_e = theta_3 Vt / 4.

    The inverse of :func:`theta_from_plant` in (m, beta_e); theta_2 (d_n)
    belongs to the disturbance.  Not re-validated (theta may be traced).
    """
    theta = jnp.asarray(theta)
    return with_fields(p, m=1.0 / theta[..., 0], beta_e=theta[..., 2] * p.Vt / 4.0)


@_pytree
class ARCGains:
    """Gains of the ARC law (10)-(47) and of its trajectory initialization filter.

    kp [1/s], kI [1/s^2]: z2 = e1' + kp e1 + kI int(e1)  (10);
    k2, k3, k4 [1/s]: feedback gains of steps 1-3; lambda_V = 2 min(k2, k3, k4);
    w2 [s^2/m^2 ...], w3, w4: Lyapunov weights of V4 = (w2 z2^2 + w3 z3^2 + w4 z4^2)/2;
      z2 is in m/s, z3 in Pa, z4 in m^3/s, so balanced weights span ~22 decades;
    eps2, eps3, eps4: robust-control accuracy levels of (14), (29), (43);
      each is split evenly over its terms (eps2a = eps2/3, eps3a = eps3/4, ...);
    gamma, shape (3,): adaptation rates, Gamma = diag(gamma)  (47);
    k2s, k3s, k4s [1/s]: constant robust gains of the *practical* robust form
      (alpha2s = -k2s z2/(theta1min A), alpha3s = -k3s z3/theta3min,
      u_s = -tau k4s z4/(K g3)); unused by the theory-conformant form;
    filter_pole [rad/s]: the initialization filter (52) is (s + filter_pole)^4.

    Defaults are the balanced gains of the design notes.
    """

    kp: ArrayLike = 20.0
    kI: ArrayLike = 0.0
    k2: ArrayLike = 50.0
    k3: ArrayLike = 50.0
    k4: ArrayLike = 50.0
    w2: ArrayLike = 1.0
    w3: ArrayLike = 1e-16
    w4: ArrayLike = 1e6
    eps2: ArrayLike = 10.0
    eps3: ArrayLike = 1e17
    eps4: ArrayLike = 1e-5
    gamma: ArrayLike = (1e-4, 1e2, 1e22)
    k2s: ArrayLike = 50.0
    k3s: ArrayLike = 50.0
    k4s: ArrayLike = 50.0
    filter_pole: ArrayLike = 40.0

    def __post_init__(self):
        if isinstance(self.gamma, (tuple, list)):
            object.__setattr__(self, "gamma", np.asarray(self.gamma, dtype=float))
        for name in ("kp", "k2", "k3", "k4", "w2", "w3", "w4", "eps2", "eps3", "eps4", "filter_pole"):
            v.positive(f"ARCGains.{name}", getattr(self, name))
        for name in ("kI", "k2s", "k3s", "k4s"):
            v.nonnegative(f"ARCGains.{name}", getattr(self, name))
        v.nonnegative("ARCGains.gamma", self.gamma)
        v.shape("ARCGains.gamma", self.gamma, (3,))

    @property
    def lambda_V(self):
        """Decay rate of Theorem 1: 2 min(k2, k3, k4) [1/s]."""
        return 2.0 * jnp.minimum(jnp.minimum(self.k2, self.k3), self.k4)

    @property
    def eps_V(self):
        """Ultimate level of Theorem 1: w2 eps2 + w3 eps3 + w4 eps4."""
        return self.w2 * self.eps2 + self.w3 * self.eps3 + self.w4 * self.eps4

    def theorem_bound(self, t: ArrayLike, V4_0: ArrayLike = 0.0) -> Array:
        """Theorem 1 A, eq. (48): V4(t) <= exp(-lambda_V t) V4(0) + eps_V/lambda_V (1 - exp(-lambda_V t)).

        V4_0 = V4(0); trajectory initialization makes it 0, which gives (54).
        """
        lam = self.lambda_V
        return jnp.exp(-lam * t) * V4_0 + self.eps_V / lam * -jnp.expm1(-lam * t)


@_pytree
class PIDGains:
    """Industrial PID position controller (the baseline), in A per metre of error.

    u = -(kp e + ki int(e) + kd e') + kff x_Ld', with e = x_L - x_Ld and
    e' computed from the measured velocity.  kff [A s/m] is velocity feedforward;
    its default inverts the nominal no-load valve/cylinder velocity gain
    K kq sqrt(Ps) / A.
    """

    kp: ArrayLike = 0.15
    ki: ArrayLike = 1.0
    kd: ArrayLike = 0.0
    kff: ArrayLike = 2e-4 / (0.0324 * 3.9e-4 * float(np.sqrt(7e6)))

    def __post_init__(self):
        for name in ("kp", "ki", "kd", "kff"):
            v.nonnegative(f"PIDGains.{name}", getattr(self, name))


def _default_theta_min():
    return np.array([1.0 / 80.0, -10.0, 2e12])


def _default_theta_max():
    return np.array([1.0 / 20.0, 10.0, 8e12])


@_pytree
class Bounds:
    """Known uncertainty bounds of Assumption 1, eq. (8).

    theta_min, theta_max, shape (3,): Omega_theta = {theta_min < theta < theta_max}
      for theta = (1/m [1/kg], d_n [m/s^2], 4 beta_e/Vt [Pa/m^3]);
    eps_theta, shape (3,): width of the smooth-projection margin (Property 1 b);
      eps_theta1 < theta1min and eps_theta3 < theta3min keep the projected
      1/m and 4 beta_e/Vt positive;
    delta_d [m/s^2]: |d~| <= delta_d for the lumped uncertain nonlinearity.
    Defaults: the design notes' uncertainty set, eps_theta = 5% of each range.
    """

    theta_min: ArrayLike = field(default_factory=_default_theta_min)
    theta_max: ArrayLike = field(default_factory=_default_theta_max)
    eps_theta: ArrayLike = field(default_factory=lambda: 0.05 * (_default_theta_max() - _default_theta_min()))
    delta_d: ArrayLike = 2.0

    def __post_init__(self):
        for name in ("theta_min", "theta_max", "eps_theta"):
            val = getattr(self, name)
            if isinstance(val, (tuple, list)):
                object.__setattr__(self, name, np.asarray(val, dtype=float))
            v.shape(f"Bounds.{name}", getattr(self, name), (3,))
        v.positive("Bounds.eps_theta", self.eps_theta)
        v.nonnegative("Bounds.delta_d", self.delta_d)
        lo, hi, eps = (v.concrete(getattr(self, n)) for n in ("theta_min", "theta_max", "eps_theta"))
        if lo is not None and hi is not None and not np.all(lo < hi):
            raise ValueError(f"Bounds: theta_min must be < theta_max elementwise, got {lo} and {hi}")
        if lo is not None:
            if not np.all(lo[..., [0, 2]] > 0):
                raise ValueError(f"Bounds: theta1min = 1/m_max and theta3min = 4 beta_min/Vt must be > 0, got {lo}")
            if eps is not None and not np.all(eps[..., [0, 2]] < lo[..., [0, 2]]):
                raise ValueError(
                    "Bounds: eps_theta1 < theta1min and eps_theta3 < theta3min are required so that the "
                    f"projected 1/m and 4 beta_e/Vt stay positive; got eps_theta={eps}, theta_min={lo}")

    @property
    def theta_M(self):
        """theta_iM = theta_imax - theta_imin + eps_theta_i, the bound on |theta~_pi|."""
        return jnp.asarray(self.theta_max) - jnp.asarray(self.theta_min) + jnp.asarray(self.eps_theta)

    def contains(self, theta: ArrayLike) -> Array:
        """Whether theta (..., 3) lies in the closed set [theta_min, theta_max]."""
        theta = jnp.asarray(theta)
        return jnp.all((theta >= self.theta_min) & (theta <= self.theta_max), axis=-1)


def default_bounds() -> Bounds:
    """The design notes' uncertainty set (same as ``Bounds()``)."""
    return Bounds()


def replace(obj, **changes):
    """``dataclasses.replace`` re-exported for the parameter pytrees."""
    return dataclasses.replace(obj, **changes)


def with_fields(obj, **changes):
    """A copy of a parameter pytree with some leaves replaced, without re-validation (traced values)."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(obj)
    new = [changes.get(path[0].name, leaf) for path, leaf in leaves]
    return jax.tree_util.tree_unflatten(treedef, new)
