"""ehs_jax.simulate against an independent NumPy/SciPy closed loop (tests/oracle_loop.py).

What is independent.  The oracle imports nothing of ehs_jax: this file hands
it the parameter *values* (plain dicts of floats read off the ehs_jax
objects), and every equation there -- plant (6) with (3), the reduced (5) and
full (4) valves, Stribeck friction, the two-chamber cylinder with the oil-air
bulk modulus, leakages and signed port flows, the trajectory-initialization
filter (52)-(53) (in closed form), the integral state, the adaptation law,
ZOH sampling with forward-Euler updates and the clip, PID, and the metrics
rms_e, max |u| and the final theta_hat -- is written again from the paper,
the design notes and the docstrings.  The ARC family's law is the SymPy
derivation of tests/symbolic_law.py (every partial by sympy.diff), not the
autodiff law.  The numerics differ too: SciPy DOP853 on the physical state
(x_v, not ehs_jax's Q_L coordinate), segmented at every valve reversal with
sgn(x_v) held per segment, the metrics from the dense output (Gauss-Legendre
for int e^2, Brent refinement of the current's peaks), against diffrax Tsit5
with quadrature states and monitored maxima.

Agreement required per case (never loosened to get green):
  rms_e within 1e-6 relative, max |u| within 1e-3 relative (ehs_jax samples
  the current at step ends and refines peaks to O(h^4)), final theta_hat
  within 1e-6 relative -- and, stricter, the estimates' movement
  theta_hat(T) - theta_hat(0) within 1e-6 of its size where it moved -- and
  the final state within 1e-7 of each component's typical magnitude.

What each case would catch:
* arc_rest: a wrong Lemma 4 initial planning error or filter (rms_e is
  dominated by e_d = x1d - x_Ld here), a wrong sign/branch of g3 at x_v = 0
  (the run starts at x_v = 0), the matched loop's plant, friction (Stribeck,
  from rest through v = 0) and disturbance.
* arc_on_ref, drc_on_ref, ac_on_ref: the loop starts where the filter's
  planning error is 0, so e = e1 and rms_e is the tracking error itself: a
  wrong law, adaptation rate or variant weight (DRC's frozen estimates, AC's
  missing robust terms), a wrong late window or normalisation of rms_e.
* arc_tuned_kI: the committed tuned gains (kI = 96, other k, w, eps, Gamma):
  the integral state xi in z2 and in the calculable derivatives, from an
  initial error off the reference without trajectory initialization
  (V4(0) > 0, a real transient).
* pid: PID on the raw reference, its integral of x_L - x_Ld, the
  feedforward, and that no filter is applied.
* practical_full_valve: the third-order valve (4) as unmodeled dynamics
  (x_v', x_v'' states, b0 and a_i), under the practical robust gains.
* arc_sampled_clip: ZOH at 5 kHz with u clipped at a limit the law exceeds:
  the held input, forward-Euler xi and theta_hat, the filter's exact
  transition, max |u| over the control instants, the clip.
* arc_two_chamber: the two-chamber cylinder (chamber volumes, air, leakage
  to ambient, laminar orifice transition, P_L over A1, the valve-null initial
  pressures) in the loop.
* pid_realistic: the realistic scenario less its noise -- two chambers, the
  full valve, 2 kHz ZOH, the 30 mA clip (inactive for PID) -- with the
  7-component plant state.
* test_max_u_counts_the_current_at_t0: started off the reference (V4(0) > 0)
  the largest current is u(0), an exact sample that max_u must contain, on
  both engines (the fused one, adjoint="forward", and diffeqsolve's, the
  default: found here, its maxima once left t = 0 out, reading the vector
  field from an FSAL solver's initial state, which holds zeros).  In the matrix above the continuous ARC-family
  peaks come later (0.5-40 ms), and PID's u(0) = kff x_Ld'(0) peak is flat
  (the first step end misses it by 2e-10), so the matrix measures the loop,
  not that bug.

Measured (this file's run, float64, 2-core CPU): the largest relative
differences are rms_e 6e-10, max |u| 1e-7, theta_hat 2e-10 (its movement
6e-8), state 3e-9 of its scale -- three or more decades inside the
tolerances.  Wall time ~2 min in one process, most of it JAX compilation
(one program per valve/plant/sampling configuration; ARC, DRC and AC share
one).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

import oracle_loop as ol  # tests/oracle_loop.py: pytest puts tests/ on sys.path

import ehs_jax as ej

SETUP = ej.default_setup()
RTOL = dict(rms_e=1e-6, max_u=1e-3, theta_hat=1e-6)
STATE_TOL = 1e-7
T_FINAL = 0.1
SIM = dict(rtol=1e-10, atol=1e-10, max_steps=2_000_000)


def _values(obj) -> dict:
    """A parameter pytree's fields as floats / float arrays (values only: no equation leaves ehs_jax)."""
    out = {}
    for f in dataclasses.fields(obj):
        a = np.asarray(getattr(obj, f.name), float)
        out[f.name] = float(a) if a.ndim == 0 else a
    return out


def _on_reference_x0(model: ej.PlantParams, theta_hat0, ref) -> np.ndarray:
    """(x_L, v, P_L, x_v) at which Lemma 4's initial planning error is 0: x1d^(k)(0) = x_Ld^(k)(0), k = 0..3.

    x_L, v from the reference; P_L so that the calculable acceleration (9) is x_Ld''(0); x_v so that
    (53)'s x1d'''(0) is x_Ld'''(0).  theta_hat0 must lie in Omega_theta (there pi is the identity).
    """
    assert bool(SETUP.bounds.contains(theta_hat0))
    th1, th2, th3 = (float(v) for v in theta_hat0)
    m = _values(model)
    r = np.asarray(ref(0.0), float)
    v = r[1]
    F = m["Fc"] * math.tanh(v / m["v_s"])
    dF = m["Fc"] / m["v_s"] / math.cosh(v / m["v_s"]) ** 2
    P_L = (m["b"] * v + F + (r[2] - th2) / th1) / m["A"]
    x3_dot = (r[3] / th1 + (m["b"] + dF) * r[2]) / m["A"]
    Q_L = x3_dot / th3 + m["A"] * v + m["Ctm"] * P_L
    x_v = Q_L / (m["kq"] * math.sqrt(m["Ps"] - math.copysign(1.0, Q_L) * P_L))
    return np.array([r[0], v, P_L, x_v])


X0_ON_REF = _on_reference_x0(SETUP.model, SETUP.theta_hat0, SETUP.ref)


def _case(controller="arc", gains=None, **options):
    return dict(controller=controller, gains=SETUP.gains if gains is None else gains, options=options)


CASES = {
    "arc_rest": _case("arc"),
    "arc_on_ref": _case("arc", x0=X0_ON_REF),
    "drc_on_ref": _case("drc", x0=X0_ON_REF),
    "ac_on_ref": _case("ac", x0=X0_ON_REF),
    "arc_tuned_kI": _case("arc", gains="tuned", x0=X0_ON_REF + np.array([0.0, 0.0, 2e5, 0.0]), init_trajectory=False),
    "pid": _case("pid", gains=SETUP.pid_gains, x0=X0_ON_REF),
    "practical_full_valve": _case("arc-practical", valve="full"),
    "arc_sampled_clip": _case("arc", control_dt=2e-4, u_max=0.008),
    "arc_two_chamber": _case("arc", cylinder=ej.CylinderParams(), x0=X0_ON_REF),
    # the realistic scenario less its noise: two chambers, the full valve, 2 kHz ZOH, the 30 mA clip
    "pid_realistic": _case("pid", gains=SETUP.pid_gains, x0=X0_ON_REF, valve="full", cylinder=ej.CylinderParams(),
                           control_dt=5e-4, u_max=ej.VALVE_CURRENT_LIMIT),
}
CLIPPED = ("arc_sampled_clip",)  # cases whose law must exceed u_max at least once
# a case whose largest current is at t = 0 (it starts off the reference, V4(0) > 0)
PEAK_AT_START = _case("arc-practical", valve="full", x0=X0_ON_REF)


@pytest.fixture(scope="module")
def law():
    t0 = time.perf_counter()
    built = ol.branch_law()
    print(f"\noracle law: derived and lambdified in {time.perf_counter() - t0:.1f} s")
    return built


def _gains(spec, tuned_gains):
    return tuned_gains if isinstance(spec, str) and spec == "tuned" else spec


def _run_simulate(case, gains, **extra):
    opts = dict(case["options"], **extra)
    controller = case["controller"]
    bounds = None if controller == "pid" else SETUP.bounds
    # the end point only (continuous control), every control interval's end (sampled: save_every = N)
    save = dict(save_every=int(round(T_FINAL / opts["control_dt"]))) if "control_dt" in opts else dict(ts=[T_FINAL])
    return ej.simulate(SETUP.plant, SETUP.model, gains, bounds, SETUP.ref, t_final=T_FINAL,
                       theta_hat0=SETUP.theta_hat0, disturbance=SETUP.disturbance, controller=controller,
                       **{**save, **SIM, **opts})


def _run_oracle(case, gains):
    opts = dict(case["options"])
    controller = case["controller"]
    cyl = opts.pop("cylinder", None)
    return ol.run_oracle(plant=_values(SETUP.plant), model=_values(SETUP.model), controller=controller,
                         gains=_values(gains), bounds=None if controller == "pid" else _values(SETUP.bounds),
                         ref=ol.Sinusoid(*(float(v) for v in SETUP.ref)),
                         disturbance=ol.SinusoidalDisturbance(*(float(v) for v in SETUP.disturbance)),
                         t_final=T_FINAL, theta_hat0=np.asarray(SETUP.theta_hat0, float),
                         cylinder=None if cyl is None else _values(cyl), **opts)


def _x_scale(options) -> np.ndarray:
    """Typical magnitudes of the physical plant state: x_L, v, P_L | P1, P2, x_v[, x_v', x_v'']."""
    pressures = [1e6, 1e6] if options.get("cylinder") is not None else [1e6]
    valve = [1e-5, 1e-2, 1e1] if options.get("valve") == "full" else [1e-5]
    return np.array([1e-2, 1e-1, *pressures, *valve])


def _rel(a, b):
    return abs(float(a) - float(b)) / abs(float(b))


def _rel_vec(a, b):
    """|a - b| / |b| elementwise; 0 where a == b (an estimate held at 0 by DRC or PID)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    err = np.abs(a - b)
    return np.where(err == 0, 0.0, err / np.where(b != 0, np.abs(b), np.finfo(float).tiny))


@pytest.mark.parametrize("name", list(CASES))
def test_simulate_matches_the_independent_oracle(name, law, tuned_gains):
    case = CASES[name]
    gains = _gains(case["gains"], tuned_gains)
    t0 = time.perf_counter()
    sol = _run_simulate(case, gains)
    m = sol.metrics
    t1 = time.perf_counter()
    ref = _run_oracle(case, gains)
    t2 = time.perf_counter()
    assert int(sol.status) == 0, ej.Status(int(sol.status))

    th_sim, th0 = np.asarray(sol.theta_hat[-1], float), np.asarray(SETUP.theta_hat0, float)
    x_sim = np.asarray(sol.x[-1], float)
    scale = _x_scale(case["options"])
    diff = {"rms_e": _rel(m.rms_e, ref.rms_e), "max_u": _rel(m.max_u, ref.max_u),
            "theta_hat": float(np.max(_rel_vec(th_sim, ref.theta_hat)))}
    moved = np.abs(ref.theta_hat - th0) > 1e-9 * np.abs(th0)
    d_theta = float(np.max(np.abs((th_sim - th0) - (ref.theta_hat - th0))[moved]
                           / np.abs(ref.theta_hat - th0)[moved])) if moved.any() else 0.0
    d_state = float(np.max(np.abs(x_sim - ref.x) / scale))
    print(f"\n{name}: simulate {t1 - t0:.1f} s ({int(m.n_steps)} steps), oracle {t2 - t1:.1f} s "
          f"({ref.n_rhs} rhs, {ref.n_segments} segments); rms_e {float(m.rms_e):.6e} max_u {float(m.max_u):.6e} "
          f"(oracle applied-only {ref.max_u_applied:.6e}); rel. diff: "
          + ", ".join(f"{k} {v:.1e}" for k, v in diff.items())
          + f", d theta_hat moved {d_theta:.1e}, state/scale {d_state:.1e}")
    for k, tol in RTOL.items():
        assert diff[k] <= tol, (k, diff[k])
    assert d_theta <= RTOL["theta_hat"], d_theta
    assert d_state <= STATE_TOL, d_state
    if name in CLIPPED:  # the clip was active: the law asked for more than u_max, both sides
        u_max = case["options"]["u_max"]
        assert ref.max_u_cmd > 1.05 * u_max and float(m.u_excess) > 0.0
        assert float(m.max_u) == ref.max_u == u_max


@pytest.mark.parametrize("adjoint", ["forward", "reverse"])
def test_max_u_counts_the_current_at_t0(adjoint, law):
    """Started off the reference, the largest |u| is u(0): max_u must count it (it is an exact sample).

    Checked against ehs_jax's own saved u(0) and against the oracle, both to 1e-9 relative (no
    sampling error at the initial point: only the law's round-off).
    """
    sol = _run_simulate(PEAK_AT_START, SETUP.gains, adjoint=adjoint, ts=[0.0, T_FINAL])
    ref = _run_oracle(PEAK_AT_START, SETUP.gains)
    assert int(sol.status) == 0 and ref.info["t_max_u"] == 0.0
    u0 = abs(float(sol.u[0]))
    print(f"\n{adjoint}: max_u {float(sol.metrics.max_u):.10e}, |u(0)| saved {u0:.10e}, oracle {ref.max_u:.10e}")
    assert _rel(u0, ref.max_u) <= 1e-9
    assert _rel(sol.metrics.max_u, ref.max_u) <= 1e-9
