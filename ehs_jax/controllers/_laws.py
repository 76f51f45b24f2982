"""The controllers of the paper's comparison as implementations of :class:`~ehs_jax.Controller`,
and the name table that :func:`resolve_controller` reads."""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Mapping

import jax.numpy as jnp

from ._arc import AC, ARC, ARC_PRACTICAL, DRC, NOMINAL, ARCConfig, arc_control
from ..params import ARCGains, PIDGains
from ._base import Controller, LawOutput, _nan_diagnostics
from ._pid import pid_control

__all__ = ["ARCLaw", "PIDLaw", "CONTROLLERS", "resolve_controller",
           "ARC_TUNABLE", "ARC_DEFAULT", "PID_TUNABLE", "PID_DEFAULT"]


# (scale, log-parameterized?) per field; the scales are the design notes' balanced gains.
ARC_TUNABLE = {
    "kp": (20.0, True), "kI": (100.0, False), "k2": (50.0, True), "k3": (50.0, True), "k4": (50.0, True),
    "w2": (1.0, True), "w3": (1e-16, True), "w4": (1e6, True),
    "eps2": (10.0, True), "eps3": (1e17, True), "eps4": (1e-5, True), "gamma": ((1e-4, 1e2, 1e22), True),
    # optional: not tuned unless named in gain_space(params=...)
    "filter_pole": (40.0, True), "k2s": (50.0, True), "k3s": (50.0, True), "k4s": (50.0, True),
}
ARC_DEFAULT = ("kp", "kI", "k2", "k3", "k4", "w2", "w3", "w4", "eps2", "eps3", "eps4", "gamma")
PID_TUNABLE = {"kp": (0.15, True), "ki": (1.0, True), "kd": (1e-3, False), "kff": (PIDGains().kff, True)}
PID_DEFAULT = ("kp", "ki", "kd", "kff")


@dataclasses.dataclass(frozen=True)
class ARCLaw(Controller):
    """The ARC law of the paper and its family (DRC, AC, nominal, practical), chosen by the variant
    (:class:`~ehs_jax.ARCConfig`): :func:`~ehs_jax.arc_control`."""

    name: ClassVar[str] = "arc"
    gains_type: ClassVar[type] = ARCGains
    uses_bounds: ClassVar[bool] = True
    filters_reference: ClassVar[bool] = True
    has_lyapunov: ClassVar[bool] = True
    tunable: ClassVar[Mapping[str, tuple]] = ARC_TUNABLE
    default_tuned: ClassVar[tuple] = ARC_DEFAULT

    def control(self, x, xi, theta_hat, r, *, model, gains, bounds, variant, partials):
        u, thd, diag = arc_control(x, xi, theta_hat, r, model, gains, bounds, ARC if variant is None else variant,
                                   partials)
        return LawOutput(u, thd, diag["V4"], jnp.stack([diag["z2"], diag["z3"], diag["z4"]]), diag["u_a"],
                         diag["u_s"])

    def default_gains(self, setup):
        return setup.gains

    def tuned_by_default(self, variant) -> tuple:
        """ARC's default gains, less those the variant never reads, plus k2s-k4s where it reads them.

        Without adaptation (DRC, nominal) theta_hat stays put, so gamma is not
        read; without the theoretical robust feedback (AC, nominal,
        ARC-practical) eps2-eps4 are not; the practical robust feedback
        (ARC-practical) reads k2s-k4s instead.
        """
        v = ARC if variant is None else variant
        drop = set()
        if float(v.adaptation) == 0.0:
            drop.add("gamma")
        if float(v.theory_robust) == 0.0:
            drop |= {"eps2", "eps3", "eps4"}
        names = tuple(n for n in self.default_tuned if n not in drop)
        return names + (("k2s", "k3s", "k4s") if float(v.practical_robust) != 0.0 else ())


@dataclasses.dataclass(frozen=True)
class PIDLaw(Controller):
    """The industrial baseline: PID with velocity feedforward (:func:`~ehs_jax.pid_control`), on the raw reference."""

    name: ClassVar[str] = "pid"
    gains_type: ClassVar[type] = PIDGains
    tunable: ClassVar[Mapping[str, tuple]] = PID_TUNABLE
    default_tuned: ClassVar[tuple] = PID_DEFAULT

    def control(self, x, xi, theta_hat, r, *, model, gains, bounds, variant, partials):
        return _nan_diagnostics(pid_control(x, xi, r, gains), theta_hat)

    def default_gains(self, setup):
        return setup.pid_gains


CONTROLLERS: dict[str, tuple[Controller, ARCConfig | None]] = {
    "arc": (ARCLaw(), ARC), "drc": (ARCLaw(), DRC), "ac": (ARCLaw(), AC), "nominal": (ARCLaw(), NOMINAL),
    "arc-practical": (ARCLaw(), ARC_PRACTICAL), "pid": (PIDLaw(), None),
}
"""Named controllers: {name: (law, variant)}; the ARC family is one law under five variants."""


def resolve_controller(controller) -> tuple[Controller, ARCConfig | None]:
    """(law, variant) of a controller name, an :class:`~ehs_jax.ARCConfig` (a variant of the ARC law)
    or a :class:`Controller`."""
    if isinstance(controller, Controller):
        return controller, None
    if isinstance(controller, ARCConfig):
        return ARCLaw(), controller
    if isinstance(controller, str) and controller.lower() in CONTROLLERS:
        return CONTROLLERS[controller.lower()]
    raise ValueError(f"controller must be a Controller, an ARCConfig or one of {sorted(CONTROLLERS)}, "
                     f"got {controller!r}")
