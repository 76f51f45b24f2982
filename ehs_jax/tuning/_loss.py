"""The tuning loss over a batch of cases, and the peak screen of a fresh pool."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ..controllers._laws import resolve_controller
from ..simulation import CaseMetrics, Status

__all__ = ["TuneLoss", "PeakScreen"]


def _check_pressure_limit(owner: str, limit) -> None:
    if limit is not None and not 0 < limit < 1:
        raise ValueError(f"{owner}.pressure_limit must be in (0, 1) (a fraction of the stall pressure), got {limit!r}")


def _pressure_excess(m: CaseMetrics, limit: float) -> Array:
    """(n,) max(max_pressure - limit, 0) / (1 - limit): 1 where |P_L| reached P_s; 0 for DIVERGED cases."""
    return jnp.where(m.failed, 0.0, jnp.maximum(m.max_pressure - limit, 0.0) / (1.0 - limit))


class TuneLoss(NamedTuple):
    """The tuning loss over a batch of cases, in micrometres of tracking error.

    loss = R(rms_e) / e_scale + e_scale-free penalties, with
      reduction R: "mean", "cvar" (mean of the worst 1 - alpha fraction of
        cases) or "max" over the batch of rms_e after t_settle;
      effort * mean(rms_u / u_limit);
      saturation * mean(x / (1 + x)), x = u_excess / u_limit, u_excess the
        RMS of max(|u_cmd| - u_limit, 0), u_cmd the law's current before any
        clip (zero while the demand stays in range; under a clip it is what
        steers a trial off the rail), and x = 0 for a failed or
        force-limited case; x / (1 + x) ~ x near the limit and at most 1 per
        case: approaching the stall pressure the law's demand grows as 1 / g3
        without bound, on cases short of the force limit too, and would
        otherwise be the whole loss;
      bound * log(eps_V / lambda_V relative to the initial gains): Theorem 1's
        ultimate bound on V4, tightened along with the measured error (ARC only);
      peak * max over the batch of max(max|u| - u_limit, 0) / u_limit: the
        worst case's peak current, which the RMS-type saturation term lets
        through (it is brief);
      pressure * mean(max(max_pressure - pressure_limit, 0) / (1 - pressure_limit)),
        max_pressure the run's max |P_L| / stall pressure (P_s for the paper's plant): keeps the actuator's force
        headroom (near P_s the loop stiffens and diverges at the benchmark's dt).
    A failed case (DIVERGED, or stopped by the integrator: MAX_STEPS,
    STEP_FAILED) enters R with rms_e = ``diverged_rms`` [m], a constant (no
    gradient: its truncated run says nothing about the gains); whether a step
    with such cases is accepted at all is :func:`tune`'s ``max_diverged``.
    A force-limited case (:attr:`~ehs_jax.Status.FORCE_LIMITED`) enters R
    with its rms_e but without its gradient: at the stall force the valve's
    flow gain vanishes, and the derivative measures that corner, not the
    gains (it is orders of magnitude larger than the other cases' and would
    set the step alone); the pressure term keeps the force headroom.  Neither
    kind of case enters the saturation term: a failed run's demand is that of
    its blow-up, and a force-limited one's that of the stall.
    The optimizer descends log(loss), so its gradients are scale-free.
    """

    reduction: str = "mean"
    alpha: float = 0.9
    effort: float = 0.0
    saturation: float = 1e3
    bound: float = 0.0
    e_scale: float = 1e-6
    peak: float = 0.0
    diverged_rms: float = 1e-2
    pressure: float = 0.0
    pressure_limit: float = 0.9

    def validate(self, controller="arc") -> None:
        """Raise ValueError for a bad option, or a term the controller (name or object) does not define."""
        if self.reduction not in ("mean", "cvar", "max"):
            raise ValueError(f"TuneLoss.reduction must be 'mean', 'cvar' or 'max', got {self.reduction!r}")
        if not 0 <= self.alpha < 1:
            raise ValueError(f"TuneLoss.alpha must be in [0, 1), got {self.alpha!r}")
        for name in ("effort", "saturation", "bound", "peak", "pressure"):
            if getattr(self, name) < 0:
                raise ValueError(f"TuneLoss.{name} must be >= 0, got {getattr(self, name)!r}")
        _check_pressure_limit("TuneLoss", self.pressure_limit)
        for name in ("e_scale", "diverged_rms"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TuneLoss.{name} must be > 0, got {getattr(self, name)!r}")
        law, _ = resolve_controller(controller)
        if self.bound and not law.has_lyapunov:
            raise ValueError(f"TuneLoss.bound applies to the ARC family only (laws with Theorem 1's bound); "
                             f"{law.name!r} has none")

    def reduce(self, rms_e: ArrayLike) -> Array:
        """R(rms_e) over the case axis."""
        if self.reduction == "mean":
            return jnp.mean(rms_e)
        if self.reduction == "max":
            return jnp.max(rms_e)
        k = max(1, int(np.ceil((1 - self.alpha) * rms_e.shape[0])))
        return jnp.mean(jax.lax.top_k(rms_e, k)[0])

    def terms(self, m: CaseMetrics, gains, gains0, u_limit: float) -> dict:
        """{name: scalar} of the loss's parts; "total" is their sum."""
        diverged = m.failed
        limited = (m.status & int(Status.FORCE_LIMITED)) != 0
        informative = ~(diverged | limited)
        rms_e = jnp.where(limited, jax.lax.stop_gradient(m.rms_e), m.rms_e)
        rms_e = jnp.where(diverged, jnp.asarray(self.diverged_rms, m.rms_e.dtype), rms_e)
        out = {"error": self.reduce(rms_e) / self.e_scale}
        if self.effort:
            out["effort"] = self.effort * jnp.mean(m.rms_u) / u_limit
        if self.saturation:
            x = jnp.where(informative, m.u_excess, 0.0) / u_limit
            out["saturation"] = self.saturation * jnp.mean(x / (1.0 + x))
        if self.peak:
            out["peak"] = self.peak * jnp.max(jnp.maximum(m.max_u - u_limit, 0.0)) / u_limit
        if self.pressure:
            out["pressure"] = self.pressure * jnp.mean(_pressure_excess(m, self.pressure_limit))
        if self.bound:
            ratio = (gains.eps_V / gains.lambda_V) / (gains0.eps_V / gains0.lambda_V)
            out["bound"] = self.bound * jnp.log(ratio)
        out["total"] = sum(out.values())
        return out


class PeakScreen(NamedTuple):
    """The worst start-up peaks of many cases, as a term of :func:`tune`'s loss.

    The held-out requirement max |u| <= u_max is a maximum over ~1000 plants,
    and in the tuning benchmark the peaks occur in the first ~0.1 s (the
    plant starts at rest, unloaded, against d_n and the model mismatch;
    docs/history.md, "Gain tuning").  The largest peak of a training batch
    of n cases sits near the n/(n + 1) quantile of the peaks, far below the
    held-out maximum for a small batch.  So each step also runs
    ``cases`` fresh cases over ``t_final`` (primal only, cheap at this
    horizon), and the ``top_k`` cases of largest score
    max|u| / u_limit + pressure excess enter the loss, with gradient, as

      weight * mean over the top_k of [max(max|u| - u_limit, 0) / u_limit
                                       + max(max_pressure - pressure_limit, 0) / (1 - pressure_limit)].

    The pressure part (``pressure_limit`` None: none) watches the same
    start-up from the actuator's side: at the heavy-load, large-|d_n| corner
    of Omega_theta the planned catch-up of trajectory initialization can ask
    for more force than A P_s; there |P_L| -> P_s, the law's inversion of
    the valve's vanishing flow gain stiffens the loop, and the run diverges
    at the benchmark's dt.

    Screened cases that diverge reject the trial (as the batch's do), beyond
    a tolerance: as many as the starting gains have on the same pool (a pool
    of ~1000 plants reaches that corner, where the design notes' gains
    themselves diverge on a few), or ``max_diverged``'s fraction of the
    batch, if more.
    """

    cases: int = 1024
    t_final: float = 0.1
    top_k: int = 8
    weight: float = 100.0
    pressure_limit: float | None = 0.9

    def validate(self, controller="arc") -> None:
        """Raise ValueError for a bad option (``controller``: any; the screen's terms fit every law)."""
        for name in ("cases", "top_k"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"PeakScreen.{name} must be a positive int, got {value!r}")
        if self.top_k > self.cases:
            raise ValueError(f"PeakScreen.top_k = {self.top_k} exceeds its {self.cases} screened cases")
        if not self.t_final > 0:
            raise ValueError(f"PeakScreen.t_final must be > 0 [s], got {self.t_final!r}")
        if self.weight < 0:
            raise ValueError(f"PeakScreen.weight must be >= 0, got {self.weight!r}")
        _check_pressure_limit("PeakScreen", self.pressure_limit)

    def _pressure(self, m: CaseMetrics):
        return 0.0 if self.pressure_limit is None else _pressure_excess(m, self.pressure_limit)

    def score(self, m: CaseMetrics, u_limit: float) -> Array:
        """(n,) what ranks the pool: max|u| / u_limit + pressure excess; -inf for DIVERGED cases."""
        return jnp.where(m.failed, -jnp.inf, m.max_u / u_limit + self._pressure(m))

    def terms(self, m: CaseMetrics, gains, gains0, u_limit: float) -> dict:
        """{"screen_peak", "total"} on the top_k cases' metrics (a diverged run's peaks count 0)."""
        current = jnp.where(m.failed, 0.0, jnp.maximum(m.max_u - u_limit, 0.0)) / u_limit
        value = self.weight * jnp.mean(current + self._pressure(m))
        return {"screen_peak": value, "total": value}
