"""What a simulation returns: per-case status bits, scalar metrics and saved trajectories."""

from __future__ import annotations

import enum
from typing import NamedTuple

from jax import Array
from jax.typing import ArrayLike
__all__ = ["Status", "CaseMetrics", "Solution", "diverged", "failed"]


class Status(enum.IntFlag):
    """Per-case outcome bits of a simulation (``Solution.status``, ``CaseMetrics.status``)."""

    OK = 0
    DIVERGED = 1
    """|x_L - x_Ld| exceeded ``divergence_threshold`` (or, with the fixed-step
    engine, a state became non-finite): the closed loop left the reference.
    The run stops there and its metrics describe it up to then."""
    PRESSURE_LIMIT = 2
    """|P_L| came within a millionth of the stall pressure P_stall at some
    accepted step (P_s; the two-chamber cylinder: P_s - P_r).  For the paper's
    plant the valve flow model (3) ends there; for the two-chamber cylinder,
    whose pressures stay physical, it is a physical event: the actuator
    reached its force limit.  Either way the law's flow gain g3, whose
    pressure drop is floored at 1e-6 P_s, departs from the plant's (so the
    model (7) behind Theorem 1 no longer holds).  Also named FORCE_LIMITED;
    ``CaseMetrics.force_limit_frac`` is the time spent there."""
    FORCE_LIMITED = 2
    MAX_STEPS = 4
    """The adaptive solver used up its step budget (``max_steps``) before
    t_final: the run is cut short by the integrator, not by the closed loop.
    Its metrics describe it up to where it got (``CaseMetrics.t_end``)."""
    STEP_FAILED = 8
    """The adaptive solver stopped for another reason (an implicit solver's
    Newton iteration did not converge): also the integrator's, not the loop's."""
    CHAMBER_EMPTY = 16
    """A chamber of the two-chamber cylinder emptied at a step: its volume
    fell to 1 % of its volume at the centre (``ehs_jax.simulation.EMPTY_FRACTION``),
    the piston having run through the end of its stroke into the dead volume,
    where beta/V_i, hence the loop's stiffness, grows without bound.  The run
    stops as a diverged one (DIVERGED is set too)."""
    RUNAWAY = 32
    """The loop left the valve model's validity: the applied current passed
    ``ehs_jax.simulation.RUNAWAY_CURRENT`` (1 A, beyond any servovalve).
    This is where the actuator runs into its force limit: the law divides by
    a flow gain that vanishes there.  The run stops, its metrics describe it
    up to then, and it counts as failed (not diverged: the loop may have
    stayed near the reference).  Set by the fused engine (adaptive
    continuous control, not in reverse mode); the other engines run such a
    case on."""


_FAILED = int(Status.DIVERGED | Status.MAX_STEPS | Status.STEP_FAILED | Status.RUNAWAY)


def diverged(status: ArrayLike) -> Array:
    """Bool per case of int32 :class:`Status` bits (NumPy or JAX): the closed loop diverged."""
    return (status & int(Status.DIVERGED)) != 0


def failed(status: ArrayLike) -> Array:
    """Bool per case: the run did not reach t_final (DIVERGED, MAX_STEPS, STEP_FAILED or RUNAWAY)."""
    return (status & _FAILED) != 0


class CaseMetrics(NamedTuple):
    """Scalar summaries of one run.

    What they sample depends on the engine.  The adaptive solvers integrate
    the RMS-type metrics and sat_frac as quadrature states of the ODE, with
    t_settle a step boundary: exact to the solver's tolerance, except that
    sat_frac, the integral of a discontinuous indicator, is off by up to a
    step length at each crossing of u_limit.  They take the maxima at the
    accepted steps' end points, which sample a peak to O(h^2); max |u| is
    also evaluated at each local peak's parabolic vertex on the solution's
    Hermite interpolant (O(h^4)), since the valve's limit is checked against
    it.  With sampled-data control the current and V4 are those of the
    control instants (u is held between them).  The fixed-step RK4 engine
    takes both over its step points (a Riemann sum of the samples at every
    step and at t_final), as in its first version.

    rms_e, max_e: RMS and max of |e| = |x_L - x_Ld| over t >= t_settle [m].
    final_e: |e| at the end of the run [m].  max_u: max |u| applied [A].
    rms_u: RMS of u over the run [A] (control effort).
    sat_frac: fraction of the run (adaptive: of the time; RK4: of the control
      updates) with |u| >= u_limit.
    u_excess: RMS over the run of max(|u_cmd| - u_limit, 0) [A], u_cmd the
      law's current before any clip (u without one): a differentiable measure
      of how far the demand leaves the valve's range (tuning penalizes it;
      under a clip the applied current has no derivative past the rail).
    max_V4_ratio: max over the run of V4 / (Theorem 1 A bound (48), from V4_0);
      <= 1 when the theorem's bound holds (0 where the bound is 0, i.e. at
      t = 0 with V4(0) = 0; NaN for PID).
    max_pressure: max over the run of |P_L| / P_stall of the true plant, the
      fraction of the actuator's stall force used: P_stall = P_s for the
      paper's plant, P_s - P_r for the two-chamber cylinder (where the valve
      passes no flow into the loaded chamber).  Near 1 the valve's flow gain
      sqrt(P_s - |P_L|) vanishes, the law's inversion of it asks for ever more
      current and the loop stiffens.
    force_limit_frac: fraction of the run (adaptive: of the time; RK4: of the
      steps) with |P_L| >= (1 - 1e-6) P_stall: the time spent at the force
      limit (:attr:`Status.FORCE_LIMITED`).
    V4_0: V4 at t = 0 of the true initial state, where the bound (48) starts:
      exactly 0 with trajectory initialization (53) (Lemma 4; (48) is then
      (54)); NaN for PID.
    n_steps, n_rejected: accepted and rejected integrator steps (int32; RK4:
      its fixed steps and 0).
    t_end: the time the run reached [s] (t_final unless it failed).
    status: int32 :class:`Status` bits.  Metrics of a failed run (DIVERGED,
      MAX_STEPS, STEP_FAILED) describe it up to t_end only.
    """

    rms_e: Array
    max_e: Array
    final_e: Array
    max_u: Array
    rms_u: Array
    sat_frac: Array
    u_excess: Array
    max_V4_ratio: Array
    max_pressure: Array
    force_limit_frac: Array
    V4_0: Array
    n_steps: Array
    n_rejected: Array
    t_end: Array
    status: Array

    @property
    def diverged(self) -> Array:
        """Bool per case: the closed loop diverged (:attr:`Status.DIVERGED`)."""
        return diverged(self.status)

    @property
    def failed(self) -> Array:
        """Bool per case: the run did not reach t_final (diverged, or stopped by the integrator)."""
        return failed(self.status)


class Solution(NamedTuple):
    """Result of :func:`~ehs_jax.simulate`; arrays over the n saved times (leading axis).

    t (n,) [s]; x (n, nx) true plant state; u (n,) applied current [A];
    e (n,) = x_L - x_Ld [m]; e1 (n,) = x_L - x1d [m] (x1d: filter output);
    x_ref (n,) = x_Ld [m]; V4 (n,) Lyapunov function (39) at the measured
    state; V4_bound (n,) Theorem 1 A bound (48) from metrics.V4_0; theta_hat (n, 3); z (n, 3) =
    (z2, z3, z4); u_a, u_s (n,) adaptive and robust parts of u; u_cmd (n,) the
    law's current before any clip (u_max) [A]; status ()
    int32 :class:`Status` bits; metrics :class:`CaseMetrics` (over the
    whole run, not only the saved points).  V4, V4_bound, z, u_a, u_s are
    NaN for PID.  Control-side values (u, V4, z) at time t are those
    computed from the state at t (sampled-data control: at the last instant).
    Times after a failed run's t_end hold its last state.
    """

    t: Array
    x: Array
    u: Array
    e: Array
    e1: Array
    x_ref: Array
    V4: Array
    V4_bound: Array
    theta_hat: Array
    z: Array
    u_a: Array
    u_s: Array
    u_cmd: Array
    status: Array
    metrics: CaseMetrics

    @property
    def ok(self) -> Array:
        """True where the run neither failed nor hit the pressure limit."""
        return self.status == Status.OK
