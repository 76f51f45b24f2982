"""Mutation checks: each deliberate error in the code must make at least one of its tests fail.

    python tests/mutations.py            # every mutation, in parallel worker processes
    python tests/mutations.py --list     # what each mutation changes, and the tests that must catch it
    python tests/mutations.py --only xi_term_dropped

Each mutation is a one-line source edit of one function (or method) of a
module of ``ehs_jax``, with the tests that must catch it.  A worker process
imports the package, re-executes that function's edited source in its module
and rebinds every name in the package that held the original (so callers that
imported it by name see the mutant too), then runs the mutation's tests with
pytest.  The script first runs every listed test unmutated (they must pass),
then every mutation (one of its tests must fail), and prints a table of which
tests caught each one.  Exit status 0 when the baseline passes and every
mutation is caught.  CI runs it (.ci/run).
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

HERE = Path(__file__).resolve().parent
# the law's own tests: the symbolic oracle (u, theta_hat', V4 at 4 x 1024 states per variant) and
# Lemma 3 B's identity
LAW_TESTS = ("test_symbolic_oracle.py::test_symbolic_law_matches_autodiff_law",
             "test_arc_law.py::test_lemma3b_identity_for_adaptive_backstepping")


class Mutation(NamedTuple):
    module: str
    function: str  # a function of the module, or "Class.method"
    old: str       # must occur exactly once in the function's source
    new: str
    what: str
    tests: tuple = LAW_TESTS  # pytest paths under tests/ (file or file::test), one of which must fail


MUTATIONS = {
    "theta_contraction_sign": Mutation(
        "ehs_jax.controllers._arc", "_step2", "- alpha3e - adapt2) / thp[2]", "- alpha3e + adapt2) / thp[2]",
        "(28): the sign of the d alpha2/d theta_hat . Gamma tau3 contraction flipped"),
    "xi_term_dropped": Mutation(
        "ehs_jax.controllers._arc", "_calculable_flow_nonzero", "_XI: P.x[0] - P.r[0]}", "}",
        "(23), (38): the d alpha/d xi . e1 term dropped from the calculable flow"),
    "x4_factor_dropped": Mutation(
        "ehs_jax.controllers._arc", "_step3", "jax.grad(load_flow)(x3, x4, p, min_drop)",
        "jax.grad(load_flow_gain)(x3, x4, p, min_drop)",
        "(36), (41): dg3/dx3 in place of dQ_L/dx3 = x4 dg3/dx3"),
    "phi4c_takes_x_v": Mutation(
        "ehs_jax.controllers._arc", "_step3", "(dQL_dx3 - D3.d_x3) * (f3 + QL)", "(dQL_dx3 - D3.d_x3) * (f3 + x4)",
        "(41): phi4c with x_v in place of Q_L"),
    "theta1M_is_theta1min": Mutation(
        "ehs_jax.controllers._arc", "_step1", "h2 = (thM[0] ** 2 *", "h2 = (bounds.theta_min[0] ** 2 *",
        "(15): theta1min in place of theta1M in h2"),
    "projection_is_clip": Mutation(
        "ehs_jax.controllers._arc", "_project",
        "smooth_projection(th, bounds.theta_min[i], bounds.theta_max[i], bounds.eps_theta[i])",
        "jnp.clip(th, bounds.theta_min[i], bounds.theta_max[i])",
        "Property 1: the smooth projection replaced by a clip to Omega_theta"),
}

_STEP = ("test_fused.py::test_fused_step_is_diffrax_step",)
_FUSED = ("test_fused.py::test_fused_engine_matches_diffeqsolve_engine",)
_QUADRATURE = ("test_engine.py::test_quadrature_metrics_equal_an_independent_reduction_of_the_dense_solution",
               "test_engine.py::test_saturation_time_fraction_is_the_measure_of_the_time_over_the_limit")
_STATUS = "test_status.py::test_each_flag_where_its_event_happens"
_ORACLE = "test_oracle_loop.py::test_simulate_matches_the_independent_oracle"


def _m(module, function, old, new, what, *tests):
    return Mutation("ehs_jax." + module, function, old, new, what, tuple(tests))


MUTATIONS.update({
    # the fused engine's step: the tableau, the error estimate, the step-size update (both stage layouts)
    "erk_error_unscaled": _m("numerics._erk", "erk_step", "y_error = h * _combine(tab.b_error, ks)",
                             "y_error = _combine(tab.b_error, ks)", "the unrolled step's error estimate without its h",
                             *_STEP),
    "erk_scan_row_reversed": _m("numerics._erk", "_erk_scan", "rows[i, :len(row)] = row", "rows[i, :len(row)] = row[::-1]",
                                "the scanned step's stage weights in reverse order", *_STEP),
    "erk_scan_node_shifted": _m("numerics._erk", "_erk_scan", "ki, aux = f(t0 + ci * h, yi)", "ki, aux = f(t0 + h, yi)",
                                "the scanned step evaluates every stage at the step's end", *_STEP),
    "tableau_error_is_solution": _m("numerics._erk", "tableau_of", "f(tab.b_sol), f(tab.b_error)",
                                    "f(tab.b_sol), f(tab.b_sol)", "the error weights are the solution's", *_STEP),
    "pi_exponent": _m("numerics._erk", "pi_update", "coeff1 = (icoeff + pcoeff) / error_order",
                      "coeff1 = (icoeff + pcoeff) / (error_order + 1)", "the PI exponent of the wrong order", *_STEP),
    "pi_rejection_clip": _m("numerics._erk", "pi_update", "lo = jnp.where(accept, 1.0, FACTOR_MIN)",
                            "lo = jnp.where(accept, FACTOR_MIN, FACTOR_MIN)",
                            "an accepted step may shrink the next (diffrax's factor floor of 1 dropped)", *_STEP),
    # the fused engine's metrics and flags
    "fused_late_always": _m("simulation._fused", "advance", "_stages(pr, late, t, y[:n]",
                            "_stages(pr, jnp.asarray(True), t, y[:n]", "the e^2 channel counts before t_settle too",
                            *_FUSED),
    "fused_first_stage_channels_dropped": _m("simulation._fused", "advance", "jnp.concatenate([g0[None], g])",
                                             "jnp.concatenate([0.0 * g0[None], g])",
                                             "the channels' quadrature leaves out the step's first stage", *_FUSED),
    "fused_max_e_window": _m("simulation._fused", "_monitor", "_Maxima(t >= loop.traced.t_settle, on, on, on)",
                             "_Maxima(on, on, on, on)", "max |e| over the whole run, not the late window", *_FUSED),
    "fused_max_u_unrefined": _m("simulation._fused", "refine",
                                "jnp.where(lane.peak, jnp.maximum(best.max_u, jnp.abs(rec.u)), best.max_u)",
                                "best.max_u", "the peak refinement of max |u| dropped",
                                "test_fused.py::test_fused_run_budget_divergence_and_saved_points", *_FUSED),
    "fused_no_divergence_flag": _m("simulation._fused", "advance", "jnp.where(diverged, int(Status.DIVERGED), 0)",
                                   "jnp.where(diverged, 0, 0)", "the fused engine stops a diverged run unflagged",
                                   f"{_STATUS}[fused]"),
    "fused_threshold_ignored": _m("simulation._fused", "advance", "diverged = (jnp.abs(e1) > traced.e_max) | escaped",
                                  "diverged = escaped", "the divergence threshold ignored", f"{_STATUS}[fused]"),
    "fused_budget_unflagged": _m("simulation._fused", "advance", "jnp.where(out_of_budget, int(Status.MAX_STEPS), 0)",
                                 "jnp.where(out_of_budget, 0, 0)", "a spent step budget stops the run unflagged",
                                 f"{_STATUS}[fused]"),
    "fused_pressure_unflagged": _m("simulation._fused", "lane_metrics",
                                   "lane.best.max_pressure >= PRESSURE_LIMIT_FRACTION",
                                   "lane.best.max_pressure > 1e30", "the force limit unflagged", f"{_STATUS}[fused]"),
    "fused_no_runaway": _m("simulation._fused", "advance", "(jnp.abs(u1) > RUNAWAY_CURRENT)",
                           "(jnp.abs(u1) > 1e30)", "a run whose current runs away is not stopped",
                           "test_fused.py::test_runaway_case_stops_flagged"),
    # the lanes' queue: each ended case's metrics to its slot, the next case into the lane
    "refill_wrong_slot": _m("simulation._refill", "run_queue", "where = jnp.where(ended, idx_, n_cases)",
                            "where = jnp.where(ended, n_cases - 1 - idx_, n_cases)",
                            "an ended case's metrics scattered to another case's slot",
                            "test_fused.py::test_refilled_lanes_give_each_case_its_own_metrics"),
    "refill_skips_a_case": _m("simulation._refill", "run_queue", "pos = next_i + jnp.cumsum(ended.astype(jnp.int32)) - 1",
                              "pos = next_i + jnp.cumsum(ended.astype(jnp.int32))",
                              "the queue skips a case at every refill",
                              "test_fused.py::test_refilled_lanes_give_each_case_its_own_metrics"),
    "batch_results_unordered": _m("studies._batch", "_concatenate", "out[ids] = rows", "out[np.sort(ids)] = rows",
                                  "the chunks' results put back in chunk order, not case order",
                                  "test_engine.py::test_vmap_simulate_equals_run_batch_grouped_by_a_pilot"),
    # the other engines' flags
    "sampled_adaptive_pressure_unflagged": _m(
        "simulation._adaptive", "run_sampled", "c.maxima.max_pressure >= PRESSURE_LIMIT_FRACTION",
        "c.maxima.max_pressure > 1e30", "the sampled adaptive engine drops PRESSURE_LIMIT (issue #43's survivor)",
        f"{_STATUS}[adaptive-sampled]"),
    "adaptive_budget_unflagged": _m("simulation._adaptive", "_status",
                                    "jnp.where(res == dfx.RESULTS.max_steps_reached, int(Status.MAX_STEPS), 0)",
                                    "jnp.where(res == dfx.RESULTS.max_steps_reached, 0, 0)",
                                    "diffeqsolve's spent budget unflagged", f"{_STATUS}[adaptive]"),
    "adaptive_pressure_unflagged": _m("simulation._adaptive", "_status", "maxima.max_pressure >= PRESSURE_LIMIT_FRACTION",
                                      "maxima.max_pressure > 1e30", "diffeqsolve's engine drops PRESSURE_LIMIT",
                                      f"{_STATUS}[adaptive]"),
    "rk4_pressure_unflagged": _m("simulation._rk4", "run_fixed_step",
                                 "hit_pressure = loop.force_ratio(s_next.x) >= PRESSURE_LIMIT_FRACTION",
                                 "hit_pressure = loop.force_ratio(s_next.x) > 1e30", "RK4 drops PRESSURE_LIMIT",
                                 f"{_STATUS}[rk4]", f"{_STATUS}[rk4-sampled]"),
    "rk4_threshold_ignored": _m("simulation._rk4", "run_fixed_step", "| (jnp.abs(rec.e) > traced.e_max)", "",
                                "RK4 ignores the divergence threshold", f"{_STATUS}[rk4]"),
    "rk4_weights": _m("numerics._integrators", "rk4_step", "coeffs = (jnp.asarray(_C, dtype), jnp.asarray(_B, dtype))",
                      "coeffs = (jnp.asarray(_C, dtype), jnp.asarray((0.25, 0.25, 0.25, 0.25), dtype))",
                      "RK4 with equal stage weights (second order)",
                      "test_plant.py::test_rk4_is_fourth_order_on_the_reduced_plant_against_radau"),
    # the metrics
    "rms_e_over_the_run": _m("simulation._metrics", "case_metrics", "rms_e=safe_sqrt(e2 / late)", "rms_e=safe_sqrt(e2 / span)",
                             "rms e averaged over the whole run, not the late window", *_QUADRATURE),
    "rk4_max_e_window": _m("simulation._metrics", "accumulate", "jnp.maximum(acc.max_e, jnp.where(late, abs_e, 0.0))",
                           "jnp.maximum(acc.max_e, abs_e)", "RK4: max |e| over the whole run, not the late window",
                           "test_batch.py::test_metrics_match_an_independent_reduction_of_the_full_trajectory"),
    "rms_u_not_root": _m("simulation._metrics", "case_metrics", "rms_u=safe_sqrt(u2 / span)", "rms_u=u2 / span",
                         "rms u without its root", *_QUADRATURE),
    "excess_of_the_applied_current": _m("simulation._metrics", "current_channels",
                                        "over = jnp.maximum(jnp.abs(u_cmd) - u_limit, 0.0)",
                                        "over = jnp.maximum(jnp.abs(u) - 2.0 * u_limit, 0.0)",
                                        "the excess current measured from twice the limit", *_QUADRATURE),
    # the plant
    "reduced_valve_gain": _m("plant", "valve_rhs", "((-xv[0] + p.K * u) / p.tau)", "((-xv[0] + p.K * u) / (2 * p.tau))",
                             "the reduced valve (5) with twice its time constant",
                             "test_plant.py::test_plant_rhs_closed_form_terms"),
    "full_valve_damping_sign": _m("plant", "valve_rhs", "- p.valve_a2 * x_v2", "+ p.valve_a2 * x_v2",
                                  "the full valve (4) with the sign of a2 flipped",
                                  "test_plant.py::test_full_valve_matches_the_papers_transfer_function"),
    "flow_gain_ignores_spool_sign": _m("plant", "load_flow_gain", "p.Ps - jnp.sign(x_v) * P_L", "p.Ps - P_L",
                                       "g3 = kq sqrt(Ps - P_L) for both spool directions",
                                       "test_plant.py::test_plant_rhs_closed_form_terms"),
    "leakage_sign": _m("plant", "_mechanics", "- p.Ctm * P_L", "+ p.Ctm * P_L", "the leakage (6) with its sign flipped",
                       "test_plant.py::test_plant_rhs_closed_form_terms"),
    "stribeck_coulomb_velocity": _m("plant", "friction", "jnp.tanh(v / (0.1 * p.v_brk))", "jnp.tanh(v / p.v_brk)",
                                    "the Coulomb velocity v_brk, not v_brk / 10",
                                    "test_plant.py::test_stribeck_friction_is_simscapes_translational_friction"),
    "port_flow_wrong_return": _m("cylinder", "port_flows", "Q2 = flow(neg, p.Ps - P2) - flow(pos, P2 - cyl.P_r)",
                                 "Q2 = flow(neg, p.Ps - P2) - flow(neg, P2 - cyl.P_r)",
                                 "chamber 2 returns through the wrong land",
                                 "test_cylinder.py::test_port_flow_signs_of_the_critical_centre_valve"),
    "bulk_modulus_air_ratio": _m("cylinder", "bulk_modulus", "a * cyl.p_atm / (1.0 - a)", "a * cyl.p_atm / (1.0 + a)",
                                 "the air's volume ratio a / (1 + a) in place of a / (1 - a)",
                                 "test_cylinder.py::test_bulk_modulus_is_the_mixtures_thermodynamic_modulus"),
    # the controllers' other pieces
    "projection_band_halved": _m("controllers._projection", "smooth_projection", "width = 2.0 * eps_theta",
                                 "width = eps_theta", "the projection's band half as wide",
                                 "test_projection.py::test_identity_inside_and_range"),
    "planning_friction_slope_dropped": _m("controllers._trajectory", "initial_planning_error",
                                          "(p.b + dF) * x2_dot", "p.b * x2_dot",
                                          "(53): the third derivative of x1d(0) without the friction model's slope",
                                          "test_trajectory.py::test_initialization_zeroes_z_for_random_states_and_estimates"),
    # the tuning loss
    "effort_unnormalized": _m("tuning._loss", "TuneLoss.terms", "self.effort * jnp.mean(m.rms_u) / u_limit",
                              "self.effort * jnp.mean(m.rms_u)", "the effort term not normalized by the limit",
                              "test_tuning.py::test_loss_reductions_and_terms"),
    "saturation_unbounded": _m("tuning._loss", "TuneLoss.terms", "jnp.mean(x / (1.0 + x))", "jnp.mean(x)",
                               "the saturation penalty unbounded per case",
                               "test_tuning.py::test_the_saturation_term_leaves_out_failed_and_force_limited_cases_and_is_bounded_per_case"),
    "force_limited_keeps_gradient": _m("tuning._loss", "TuneLoss.terms",
                                       "jnp.where(limited, jax.lax.stop_gradient(m.rms_e), m.rms_e)",
                                       "m.rms_e", "a force-limited case's error keeps its gradient",
                                       "test_tuning.py::test_a_diverged_case_counts_as_diverged_rms_without_gradient"),
    "screen_counts_diverged_peaks": _m("tuning._loss", "PeakScreen.terms",
                                       "jnp.where(m.failed, 0.0, jnp.maximum(m.max_u - u_limit, 0.0))",
                                       "jnp.maximum(m.max_u - u_limit, 0.0)", "the peak screen counts a diverged run's peak",
                                       "test_tuning.py::test_peak_screen_term_and_options"),
    # against the independent NumPy/SciPy loop (tests/oracle_loop.py)
    "pid_integral_sign": _m("controllers._pid", "pid_control", "g.ki * xi", "-g.ki * xi", "PID's integral term with its sign flipped",
                            f"{_ORACLE}[pid]"),
    "leak_to_vacuum": _m("cylinder", "_chambers", "cyl.C_ext * (P1 - ambient)", "cyl.C_ext * P1",
                         "chamber 1 leaks to vacuum, not to ambient", f"{_ORACLE}[arc_two_chamber]"),
    "sampled_clip_dropped": _m("simulation._loop", "Loop.control", "jnp.clip(out.u, -d.u_max, d.u_max) if self.static.saturate",
                               "out.u if self.static.saturate", "the clip of the current dropped",
                               f"{_ORACLE}[arc_sampled_clip]"),
    "max_u_misses_t0": _m("simulation._monitored", "Monitored.init", "f0 = self.solver.func(terms, t0, y0, args)",
                          "f0 = self._vf_at(terms, t0, y0, args, inner)",
                          "diffeqsolve's maxima read f(0) from the FSAL state (zeros): |u(0)| left out",
                          "test_oracle_loop.py::test_max_u_counts_the_current_at_t0"),
})


def _target(m: Mutation):
    module = importlib.import_module(m.module)
    owner, _, name = m.function.rpartition(".")
    return module, (getattr(module, owner) if owner else module), name


def _edited(name: str):
    """(module, owner, attribute, edited source); ValueError if the edit does not apply exactly once."""
    m = MUTATIONS[name]
    module, owner, attr = _target(m)
    source = textwrap.dedent(inspect.getsource(inspect.unwrap(getattr(owner, attr))))
    if source.count(m.old) != 1:
        raise ValueError(f"mutation {name}: {m.old!r} occurs {source.count(m.old)} times in "
                         f"{m.module}.{m.function}; the mutation no longer matches the code")
    return module, owner, attr, source.replace(m.old, m.new)


def apply(name: str) -> None:
    """Re-execute one function's edited source in its module; rebind every package name that held the original."""
    module, owner, attr, source = _edited(name)
    original = owner.__dict__[attr] if isinstance(owner, type) else getattr(owner, attr)
    scope = dict(module.__dict__) if isinstance(owner, type) else module.__dict__
    exec(compile(source, f"<mutation {name}>", "exec"), scope)
    mutant = scope[attr]
    if isinstance(owner, type):
        setattr(owner, attr, mutant)
        return
    for other in list(sys.modules.values()):
        if getattr(other, "__name__", "").startswith("ehs_jax") and other is not module:
            for key, value in list(vars(other).items()):
                if value is original:
                    setattr(other, key, mutant)


def _tests(names) -> list[str]:
    """Every test path the given mutations list, once, in order."""
    out = []
    for n in names:
        out += [t for t in MUTATIONS[n].tests if t not in out]
    return out


def _run(name: str | None, tests: list[str], report: Path) -> dict:
    """One worker: pytest over tests with mutation ``name`` applied (None: the baseline)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name or "", "--junit", str(report), "--", *tests]
    start = time.perf_counter()
    # EQX_ON_ERROR=nan as in tests/conftest.py, set here because a mutation imports ehs_jax (and equinox)
    # before pytest loads the conftest: the programs the mutation leaves alone load from the cache
    proc = subprocess.run(cmd, cwd=HERE.parent, capture_output=True, text=True,
                          env={"EQX_ON_ERROR": "nan", **os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
    failed, total = [], 0
    if report.exists():
        for case in ET.parse(report).getroot().iter("testcase"):
            total += 1
            if case.find("failure") is not None or case.find("error") is not None:
                failed.append(f"{case.get('classname', '').rsplit('.', 1)[-1]}::{case.get('name')}")
    return {"returncode": proc.returncode, "failed": failed, "total": total,
            "seconds": round(time.perf_counter() - start, 1),
            "tail": "" if proc.returncode in (0, 1) else proc.stdout[-2000:] + proc.stderr[-2000:]}


def _worker(name: str, junit: str, tests: list[str]) -> int:
    import pytest

    if name:
        apply(name)
    args = [str(HERE / t) for t in tests] + ["-q", "-n0", "-p", "no:cacheprovider", f"--junitxml={junit}",
                                            "-o", "addopts="]
    return pytest.main(args)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--list", action="store_true", help="print the mutations and exit")
    ap.add_argument("--only", nargs="*", choices=sorted(MUTATIONS), help="run these mutations only")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes at once (default 2)")
    ap.add_argument("--out", type=Path, help="also write the report as JSON here")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--junit", help=argparse.SUPPRESS)
    ap.add_argument("tests", nargs="*", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        return _worker(args.worker, args.junit, args.tests)
    if args.list:
        for name, m in MUTATIONS.items():
            print(f"{name:30s} {m.module}.{m.function}: {m.what}\n{'':30s}   {m.old!r} -> {m.new!r}\n"
                  f"{'':30s}   caught by {', '.join(m.tests)}")
        return 0
    names = args.only or list(MUTATIONS)
    try:  # fail fast if the code moved under a mutation
        for name in names:
            _edited(name)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(args.jobs) as pool:
        jobs = {"baseline": pool.submit(_run, None, _tests(names), Path(tmp) / "baseline.xml")}
        # the slowest first, so the pool's tail is short
        for name in sorted(names, key=lambda n: -len(_tests([n]))):
            jobs[name] = pool.submit(_run, name, list(MUTATIONS[name].tests), Path(tmp) / f"{name}.xml")
        results = {name: job.result() for name, job in jobs.items()}
    base = results.pop("baseline")
    ok = base["returncode"] == 0 and base["total"] > 0
    print(f"baseline: {base['total']} tests, {len(base['failed'])} failed, {base['seconds']} s"
          + ("" if ok else "  <-- must pass"))
    if base["tail"]:
        print(base["tail"])
    print(f"{'mutation':30s} {'module':38s} {'result':8s} {'failed':>9s} {'s':>6s}")
    for name in names:
        r, m = results[name], MUTATIONS[name]
        caught = bool(r["failed"])
        ok &= caught
        print(f"{name:30s} {m.module.removeprefix('ehs_jax.'):38s} {'caught' if caught else 'SURVIVED':8s} "
              f"{len(r['failed']):>4d}/{r['total']:<4d} {r['seconds']:6.0f}"
              + "".join(f"\n{'':32s}{t}" for t in r["failed"][:4])
              + (f"\n{'':32s}... and {len(r['failed']) - 4} more" if len(r["failed"]) > 4 else ""))
        if r["tail"]:
            print(r["tail"])
    if args.out:
        report = {"baseline": base, "all_caught": ok,
                  "mutations": {n: {**results[n], "what": MUTATIONS[n].what, "module": MUTATIONS[n].module,
                                    "tests": list(MUTATIONS[n].tests)} for n in names}}
        args.out.write_text(json.dumps(report, indent=1))
    print(f"{len(names)} mutations: " + ("every mutation caught" if ok else "NOT every mutation caught, or the baseline failed"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
