"""The control laws the closed loop can run, behind one small protocol.

A :class:`Controller` is static configuration (a frozen dataclass, hashable,
part of the compiled program's key); the numbers it reads arrive traced:
its gains pytree, the controller's model of the plant, and for the ARC
family the :class:`~ehs_jax.ARCConfig` weights (the *variant*, traced so
that ARC and DRC share one compiled program).  The loop, its metrics, batch
runs, tuning and the worst-case search read only what the protocol says:

- ``control``: the law at one measured state;
- ``gains_type``, ``uses_bounds``, ``default_gains``: what it is given;
- ``filters_reference``: the reference passes the trajectory initialization
  filter (Lemma 4), whose initial planning error makes V4(0) = 0;
- ``has_lyapunov``: V4 and Theorem 1 A's bound (48) are defined for it;
- ``tunable``, ``default_tuned``: the gains :func:`~ehs_jax.tune` may tune,
  each with the scale it is tuned around and whether it is tuned in log
  (``tuned_by_default(variant)``: those a variant of the law reads).

:class:`ARCLaw` (the paper's law and its family) and :class:`PIDLaw` (the
industrial baseline) implement it; a new law subclasses :class:`Controller`
(``tests/test_controller.py`` runs a sliding-mode law written only against
this protocol through simulation, batches, gradients and tuning).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar, Mapping, NamedTuple

import jax.numpy as jnp
from jax import Array

__all__ = ["Controller", "LawOutput"]


class LawOutput(NamedTuple):
    """A law's output at one measured state; diagnostics a law does not define are NaN."""

    u: Array              # () valve current [A], before the loop's clip to u_max
    theta_hat_dot: Array  # (3,) parameter-estimate rates (0 for a law that does not adapt)
    V4: Array             # () the Lyapunov function V4 of (47)
    z: Array              # (3,) backstepping errors z2, z3, z4
    u_a: Array            # () model-compensation part of u [A]
    u_s: Array            # () feedback part of u [A]


def _nan_diagnostics(u: Array, theta_hat: Array) -> LawOutput:
    nan = jnp.full_like(u, jnp.nan)
    return LawOutput(u, jnp.zeros_like(theta_hat), nan, jnp.stack([nan, nan, nan]), nan, nan)


@dataclasses.dataclass(frozen=True)
class Controller(abc.ABC):
    """A control law of the closed loop: static and hashable; its numbers are traced arguments.

    Subclasses are frozen dataclasses that set the class attributes below and
    implement :meth:`control`.  Two equal instances compile to one program.
    """

    name: ClassVar[str]
    """Short name, used in messages and tables."""
    gains_type: ClassVar[type]
    """The gains pytree (a NamedTuple of arrays) the law reads: ``simulate``'s ``g``."""
    uses_bounds: ClassVar[bool] = False
    """The law reads :class:`~ehs_jax.Bounds` (``simulate``'s ``b``)."""
    filters_reference: ClassVar[bool] = False
    """The reference passes the trajectory initialization filter (its pole is ``gains.filter_pole``)."""
    has_lyapunov: ClassVar[bool] = False
    """V4 and Theorem 1 A's bound (48) are defined (``gains.theorem_bound``); else they are NaN."""
    tunable: ClassVar[Mapping[str, tuple]] = {}
    """{gain name: (scale, log)}: the gains :func:`~ehs_jax.tune` may tune, the magnitude each is
    tuned around, and whether it is tuned as log(g / scale) (else linearly, g = scale p with p >= 0)."""
    default_tuned: ClassVar[tuple] = ()
    """The names of ``tunable`` tuned when none are given."""

    def tuned_by_default(self, variant) -> tuple:
        """The gains :func:`~ehs_jax.gain_space` tunes when none are named, for this variant of the law.

        The default is ``default_tuned``; a family of laws leaves out the
        gains a variant never reads (they are structurally zero in it).
        """
        return self.default_tuned

    @abc.abstractmethod
    def control(self, x: Array, xi: Array, theta_hat: Array, r: Array, *, model, gains, bounds, variant,
                partials: str) -> LawOutput:
        """The law at one measured state.

        Args:
          x: (4,) measured x_L [m], v [m/s], P_L [Pa], x_v [m].
          xi: () integral of the tracking error x_L - x_1d [m s].
          theta_hat: (3,) parameter estimates (unprojected).
          r: (5,) the reference the law tracks and its first four derivatives [m, m/s, ...]
            (filtered when ``filters_reference``).
          model: the controller's nominal :class:`~ehs_jax.PlantParams`.
          gains: a ``gains_type`` pytree.
          bounds: :class:`~ehs_jax.Bounds`, or None unless ``uses_bounds``.
          variant: the traced variant of the law (the ARC family's :class:`~ehs_jax.ARCConfig`), or None.
          partials: "sparse" | "dense": how a law that differentiates the model builds its partial
            derivatives (the ARC family's); other laws ignore it.
        """

    def default_gains(self, setup):
        """The gains to use when none are given, from a :class:`~ehs_jax.Setup` setup."""
        raise ValueError(f"controller {self.name!r} has no default gains in a setup: pass gains")

    def theorem_bound(self, gains, t: Array, V4_0: Array) -> Array:
        """Theorem 1 A's bound (48) on V4 at times t (NaN where the law has no Lyapunov function)."""
        if not self.has_lyapunov:
            return jnp.full_like(t * V4_0, jnp.nan)
        return gains.theorem_bound(t, V4_0)
