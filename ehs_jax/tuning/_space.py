"""The tuning benchmark's cases and the gain space: which gains are tuned, and how they are parameterized."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ..studies._batch import Scenario
from ..cylinder import CylinderParams
from ..studies._cases import Cases, CylinderSpreads, Spreads, sample_cases
from ..controllers._laws import Controller, resolve_controller
from ..params import Bounds, PlantParams, with_fields

__all__ = ["TUNING", "tuning_cases", "GainSpace", "gain_space"]


TUNING = Scenario("tuning")
"""The tuning benchmark's loop: :data:`~ehs_jax.MATCHED`'s settings under the
name "tuning" (reduced valve, Stribeck friction in the true plant, continuous
control, no clipping, so that |u| <= u_max is a property of the gains,
penalized in the loss and checked on held-out cases, not of a clip)."""


def tuning_cases(key: ArrayLike, n: int, *, amplitude: float = 1.4, band=(2.0, 20.0),
                 model: PlantParams | None = None, bounds: Bounds | None = None, spreads: Spreads = Spreads(),
                 cylinder: CylinderParams | None = None,
                 cylinder_spreads: CylinderSpreads = CylinderSpreads()) -> Cases:
    """The tuning benchmark's cases: theta uniform over Omega_theta, d = d_n + a sin(w t + phi).

    a uniform in [0, amplitude) [m/s^2], w uniform in ``band`` [rad/s], phi
    uniform; the plant starts at rest with theta_hat(0) the model's.  model,
    bounds, spreads, cylinder and cylinder_spreads as in :func:`~ehs_jax.sample_cases`.
    """
    return sample_cases(key, n, disturbance="sinusoid", n_tones=1, amplitude=amplitude, band=band,
                        x0_spread=(0.0, 0.0, 0.0, 0.0), theta_hat0="nominal", model=model, bounds=bounds,
                        spreads=spreads, cylinder=cylinder, cylinder_spreads=cylinder_spreads)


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
        return with_fields(base, **changes)

    def project(self, p: dict) -> dict:
        """Linear parameters clipped to p >= 0 (the gains they encode are nonnegative)."""
        return {name: (p[name] if log else jnp.maximum(p[name], 0.0)) for name, _, log in self.specs}


def gain_space(controller="arc", *, params=None, freeze=(), scales: dict | None = None) -> GainSpace:
    """The tuning space of a controller (name, :class:`~ehs_jax.ARCConfig` or :class:`~ehs_jax.Controller`),
    from its ``tunable`` table.

    Args:
      params: the gains to tune (default the controller's
        ``tuned_by_default(variant)``: ARC's kp, kI, k2-k4, w2-w4, eps2-eps4
        and gamma, less what a variant of the ARC family never reads (DRC:
        gamma; AC: eps2-eps4; ARC-practical: eps2-eps4, plus k2s-k4s); PID's
        kp, ki, kd, kff); ``filter_pole`` may be added for the ARC family.
      freeze: names removed from ``params``.
      scales: {name: scale} overriding the default scale (the magnitude around
        which a gain is tuned).
    """
    law, variant = resolve_controller(controller)
    table, default = law.tunable, law.tuned_by_default(variant)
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
