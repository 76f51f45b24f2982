"""Batched robustness study: five controllers x two scenarios over N uncertainty cases.

    python experiments/robustness.py [--cases 4096] [--t-final 2] [--scenarios matched realistic]
                                     [--out results/robustness] [--num-processes N]

Across processes: ``--num-processes N`` starts N local workers on 127.0.0.1
(1 CPU device each; ``--devices-per-process``); on a cluster, run one process
per host with ``--coordinator HOST:PORT --num-processes N --process-id I``,
or ``--coordinator auto`` under SLURM / Open MPI.  Process 0 writes the results.

Scenarios (see ``ej.MATCHED`` and ``ej.REALISTIC``):
  matched    reduced valve, continuous control, bounded d~: the paper's assumptions;
  realistic  the two-chamber cylinder (chamber pressures, signed port flows,
             entrained air; each case draws its cylinder), full-order valve,
             Stribeck friction, |u| <= 30 mA, 2 kHz ZOH control, 1 um RMS
             position noise and 0.1 % of Ps RMS pressure noise.
A case whose |P_L| reaches the stall pressure is counted "force-limited"
(a saturated actuator), apart from the diverged ones.
The same N cases (``ej.sample_cases``: theta over Omega_theta, mixed constant /
sinusoid / band-limited d~, random x0 and theta_hat(0)) run under both.  For
each controller and scenario it also runs the worst-case search (projected
gradient ascent, ``ej.worst_case_search``; the ARC family in one joint search
from the same starts, PID alone) and random sampling at the same number of
simulations, and re-runs every failed case (DIVERGED or MAX_STEPS) under a
tight reference (Dopri8 at rtol = atol = 1e-10): a case counts as diverged
only if it diverges there too.  A case that used up its step budget at the
force limit is counted apart, not re-run.  Writes OUT/robustness.json and OUT/*.png.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import ehs_jax as ej

ej.use_host_devices()  # before JAX starts: shard the cases over every core (an XLA_FLAGS setting wins)
ej.enable_x64()
ej.use_compilation_cache()  # a re-run loads its compiled programs from disk

import jax  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from ehs_jax.io import params_to_dict, run_stamp, save_figure_atomic, write_json_atomic  # noqa: E402

CONTROLLERS = ("arc", "drc", "ac", "nominal", "pid")
"""The controllers studied at default gains (default --controllers)."""
TUNED_CONTROLLERS = ("arc", "drc", "ac", "arc-practical", "pid")
"""Those experiments/campaign.py tunes: the default --controllers with --gains tuned or both."""
LABELS = ej.CONTROLLER_LABELS
SCENARIOS = {"matched": ej.MATCHED, "realistic": ej.REALISTIC}
SUMMARY = ("rms_e", "max_e", "final_e", "max_u", "sat_frac", "max_V4_ratio", "max_pressure", "force_limit_frac")


REFERENCE = dict(solver="dopri8", rtol=1e-10, atol=1e-10, max_steps=1_000_000)
"""The tight reference that decides whether a failed case diverged.

Its budget is above the 645k steps the hardest clean matched case traced took
over 2 s (near the stall pressure, docs/trust.md); a case that uses it up
stays undecided (``max_steps_at_reference``)."""


def _save_dt(t_final: float, scenario: ej.Scenario, points: int = 200) -> float:
    """About `points` saved points, on the control grid when control is sampled."""
    if scenario.control_dt is None:
        return t_final / points
    n = int(round(t_final / scenario.control_dt))
    every = max(1, n // points)
    while n % every:
        every -= 1
    return every * scenario.control_dt


def _search_groups(controllers, *, shared_gains: bool = True) -> list[list[str]]:
    """The ARC family searched together in one compiled program (same starts), PID alone.

    The family shares one program only where it shares its gains (the defaults); at
    tuned gains each controller is searched alone, from the same starts.
    """
    if not shared_gains:
        return [[c] for c in controllers]
    family = [c for c in controllers if c != "pid"]
    return [g for g in (family, ["pid"] if "pid" in controllers else []) if g]


def tuned_gains(tuned_dir: Path, scenario: str, controllers) -> dict:
    """{controller: gains} tuned in ``scenario`` (``TUNED_DIR/<scenario>/<controller>_gains.json``)."""
    paths = {c: tuned_dir / scenario / f"{c}_gains.json" for c in controllers}
    missing = [str(path) for path in paths.values() if not path.exists()]
    if missing:
        raise SystemExit(f"--gains tuned needs the tuned gains of every controller: missing {missing} "
                         "(experiments/campaign.py writes them)")
    return {c: ej.load_gains(path) for c, path in paths.items()}


def _at_reference(cases, idx, controller, gains, setup, scenario, t_final, t_settle, block: int = 16):
    """The metrics of cases[idx] re-run under the tight reference, (len(idx),) leaves."""
    # padded to whole blocks (repeats of the cases): one compiled shape for any count
    padded = np.resize(idx, -(-idx.size // block) * block)
    again = ej.run_batch(cases.take(padded), controller, gains=gains, setup=setup, scenario=scenario, t_final=t_final,
                         t_settle=t_settle, chunk_size=block, **REFERENCE)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:idx.size], again.metrics)


def _has(status: np.ndarray, flag: ej.Status) -> np.ndarray:
    return (status & int(flag)) != 0


def _recheck_diverged(cases, res, controller, gains, setup, scenario, t_final, t_settle) -> dict:
    """Re-run a controller's failed cases under the tight reference: integrator artefact or instability.

    A case that used up its step budget at the force limit is not re-run: |P_L| at the stall
    pressure takes u ~ 1/g3 without bound, outside the model (7), where a tighter tolerance only
    needs more steps.  It is counted in ``force_limited_max_steps``, undecided.  Nor is a case
    stopped as RUNAWAY (a current beyond any valve: the loop, not the integrator, left the model;
    the reference stops it the same way), counted in ``runaway``.
    """
    status = np.asarray(res.metrics.status)
    failed = np.asarray(res.metrics.failed)
    stuck_at_limit = (_has(status, ej.Status.MAX_STEPS) & _has(status, ej.Status.FORCE_LIMITED)
                      & ~np.asarray(res.metrics.diverged))
    runaway = _has(status, ej.Status.RUNAWAY)
    idx = np.flatnonzero(failed & ~stuck_at_limit & ~runaway)
    out = {"n": int(failed.sum()), "rechecked": int(idx.size), "force_limited_max_steps": int(stuck_at_limit.sum()),
           "runaway": int(runaway.sum()),
           "reference": REFERENCE, "still_diverged": 0, "max_steps_at_reference": 0, "cases": idx.tolist()}
    if idx.size:
        again = _at_reference(cases, idx, controller, gains, setup, scenario, t_final, t_settle)
        out["still_diverged"] = int(np.sum(again.diverged))
        out["max_steps_at_reference"] = int(np.sum(_has(again.status, ej.Status.MAX_STEPS)))
    return out


def _theorem1a_check(cases, res, controller, gains, setup, scenario, t_final, t_settle) -> dict:
    """Theorem 1 A over a study: V4 <= bound (54) on every case where its assumptions hold.

    The matched scenario samples theta in Omega_theta, |d~| <= delta_d (friction gap included) and
    a constant theta; a case is outside the theorem when it is flagged FORCE_LIMITED (the model (7)
    ends there) or failed.  Every clean case with max V4/bound > 1 is re-run under the tight
    reference: a violation counts only if it survives there (fixed-step RK4 near |P_L| = P_s can
    overshoot the bound without any flag).
    """
    status = np.asarray(res.metrics.status)
    ratio = np.asarray(res.metrics.max_V4_ratio)
    clean = status == 0
    over = np.flatnonzero(clean & (ratio > 1.0))
    out = {"n_clean": int(clean.sum()), "worst_clean_ratio": float(ratio[clean].max()) if clean.any() else None,
           "excluded": {"force_limited": int(np.sum(_has(status, ej.Status.FORCE_LIMITED))),
                        "failed": int(np.sum(np.asarray(res.metrics.failed)))},
           "n_over": int(over.size), "over_cases": over.tolist(), "reference": REFERENCE, "still_violated": 0}
    if over.size:
        again = _at_reference(cases, over, controller, gains, setup, scenario, t_final, t_settle)
        out["ratio_at_reference"] = again.max_V4_ratio.tolist()
        out["still_violated"] = int(np.sum((again.status == 0) & (again.max_V4_ratio > 1.0)))
    return out


def paired_comparisons(per_case: dict, controllers, gain_sets) -> dict:
    """Paired comparisons of rms_e over the same cases (ej.paired_comparison; 95 % BCa intervals).

    per_case maps (gain set, controller) to (rms_e, finished) per case.  ARC
    against each other controller at each gain set, and, with both gain sets,
    each controller's tuned gains against its defaults; over the cases that
    neither run failed.  Shared with experiments/campaign.py.
    """
    out = {}
    for g in gain_sets:
        if "arc" not in controllers:
            break
        a, ok_a = per_case[(g, "arc")]
        out[f"arc_vs_{g}"] = {c: ej.paired_comparison(a, b, valid=ok_a & ok_b).as_dict()
                              for c in controllers if c != "arc" for b, ok_b in [per_case[(g, c)]]}
    if len(gain_sets) == 2:
        out["tuned_vs_default"] = {}
        for c in controllers:
            (t, ok_t), (d, ok_d) = per_case[("tuned", c)], per_case[("default", c)]
            out["tuned_vs_default"][c] = ej.paired_comparison(t, d, valid=ok_t & ok_d).as_dict()
    return out


def _table(name: str, rows: dict) -> None:
    print(f"\n{name}: percentiles over stable cases (rms_e and max_e after t_settle)")
    print(f"{'controller':<9} {'rms p50':>9} {'rms p95':>9} {'rms max':>9} {'max_e p95':>10} {'max|u| p95':>10} "
          f"{'failed':>9} {'re-run':>7} {'at ref':>7} {'force-lim':>9} {'worst rms':>10} {'x random':>9}   [um, mA]")
    for c, r in rows.items():
        rms, wc = r["rms_e"], r["worst_case"] or {"rms_e": None, "ratio_to_random": None}
        fmt = lambda v, s=1e6: f"{v * s:9.1f}" if v is not None else f"{'-':>9}"  # noqa: E731
        print(f"{LABELS[c]:<9} {fmt(rms['p50'])} {fmt(rms['p95'])} {fmt(rms['max'])} {fmt(r['max_e']['p95']):>10} "
              f"{fmt(r['max_u']['p95'], 1e3):>10} {r['diverged_recheck']['n']:9d} {r['diverged_recheck']['rechecked']:7d} "
              f"{r['diverged_recheck']['still_diverged']:7d} "
              f"{r['force_limited']:9d} {fmt(wc['rms_e']):>10} {fmt(wc['ratio_to_random'], 1):>9}")


def _figures(out: Path, scenario: str, results: dict, cases, tag: str = "") -> list[Path]:
    paths = []
    fig = ej.plot_envelopes({LABELS[c]: r for c, r in results.items()})
    fig.axes[0].set_title(f"{scenario}: |e| and u, p5-p95 over {cases.n} cases", fontsize=10)
    fig.tight_layout()
    paths.append(out / f"envelopes_{scenario}{tag}.png")
    save_figure_atomic(fig, paths[-1], dpi=100)
    fig = ej.plot_theta_envelopes(results["arc"], cases)
    fig.axes[0].set_title(f"{scenario}: ARC estimates against the true parameters", fontsize=10)
    fig.tight_layout()
    paths.append(out / f"theta_{scenario}{tag}.png")
    save_figure_atomic(fig, paths[-1], dpi=100)
    fig = ej.plot_V4_bound({LABELS[c]: results[c] for c in ("arc", "drc")})
    fig.axes[0].set_title(f"{scenario}: V4 against the Theorem 1 A bound", fontsize=10)
    fig.tight_layout()
    paths.append(out / f"V4_{scenario}{tag}.png")
    save_figure_atomic(fig, paths[-1], dpi=100)
    plt.close("all")
    return paths


def _budget_figure(out: Path, s_name: str, rows_by_set: dict, starts: int) -> Path:
    """The worst rms e the search found against its budget, per controller: default dashed, tuned solid."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for gain_set, rows in rows_by_set.items():
        for c, r in rows.items():
            wc = r["worst_case"]
            if wc is None:
                continue
            found = np.array([np.nan if v is None else v for v in wc["max_rms_e_by_iteration"]], float)
            ax.plot(starts * np.arange(1, found.size + 1), found * 1e6, "-" if gain_set == "tuned" else "--",
                    marker="o", ms=3, color=ej.CONTROLLER_COLORS[c], label=f"{LABELS[c]} {gain_set}")
    ax.set_yscale("log")
    ax.set_xlabel("simulations of the worst-case search")
    ax.set_ylabel("worst rms e found [um]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{s_name}: the worst case found against the search's budget", fontsize=10)
    fig.tight_layout()
    path = out / f"search_budget_{s_name}.png"
    save_figure_atomic(fig, path, dpi=100)
    plt.close(fig)
    return path


def _save_scenario(args, s_name, results, cases, t_settle, report, tag: str = "") -> list:
    """One scenario's figures, and the JSON so far (a long run interrupted later keeps what it finished)."""
    figures = _figures(args.out, s_name, results, cases, tag) if {"arc", "drc"} <= set(results) else []
    fig, ax = plt.subplots(figsize=(6, 4))
    ej.plot_metric_cdf({LABELS[c]: r for c, r in results.items()}, ax=ax,
                       title=f"{s_name}{' (tuned gains)' if tag else ''}: rms tracking error after {t_settle:g} s, "
                             f"{args.cases} cases")
    fig.tight_layout()
    figures.append(args.out / f"cdf_{s_name}{tag}.png")
    save_figure_atomic(fig, figures[-1], dpi=100)
    plt.close(fig)
    write_json_atomic(args.out / "robustness.json", report)
    return figures


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=4096)
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--t-settle", type=float, default=0.5, help="start of the error metrics [s]")
    ap.add_argument("--out", type=Path, default=Path("results/robustness"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=1024, help="cases per compiled call")
    ap.add_argument("--search-starts", type=int, default=None, help="default: 8, or 4 below 1024 cases")
    ap.add_argument("--search-iters", type=int, default=None, help="default: 5, or 2 below 1024 cases")
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS),
                    help="the scenarios to run (default both)")
    ap.add_argument("--search-scenarios", nargs="*", default=list(SCENARIOS), choices=list(SCENARIOS),
                    help="scenarios that get a worst-case search (worst_case is null in the others)")
    ap.add_argument("--controllers", nargs="+", default=None, choices=sorted(set(CONTROLLERS) | set(TUNED_CONTROLLERS)),
                    help="default: %s; with --gains tuned or both: %s" % (" ".join(CONTROLLERS),
                                                                          " ".join(TUNED_CONTROLLERS)))
    ap.add_argument("--gains", choices=("default", "tuned", "both"), default="default",
                    help="each controller at its default gains, at the gains tuned in the scenario studied, or both")
    ap.add_argument("--tuned-dir", type=Path, default=Path("results/campaign"),
                    help="the tuned gains: TUNED_DIR/<scenario>/<controller>_gains.json (experiments/campaign.py)")
    ej.distributed.add_arguments(ap)
    args = ap.parse_args(argv)
    if args.cases < 1:
        ap.error("--cases must be >= 1")
    if args.controllers is None:
        args.controllers = list(CONTROLLERS if args.gains == "default" else TUNED_CONTROLLERS)
    if not ej.distributed.from_arguments(args, [__file__, *(sys.argv[1:] if argv is None else argv)]):
        return {}  # the workers ran the study
    main_process = ej.distributed.is_main()
    big = args.cases >= 1024
    starts = args.search_starts or (8 if big else 4)
    iters = args.search_iters or (5 if big else 2)
    t_settle = min(args.t_settle, args.t_final / 2)
    setup = ej.default_setup()
    gain_sets = ("default", "tuned") if args.gains == "both" else (args.gains,)
    tuned = ({s: tuned_gains(args.tuned_dir, s, args.controllers) for s in args.scenarios}
             if "tuned" in gain_sets else {})
    key_cases, key_search = jax.random.split(jax.random.key(args.seed))
    cases = ej.sample_cases(key_cases, args.cases, model=setup.model, bounds=setup.bounds)

    t_start = time.perf_counter()
    report = {"config": {
        "cases": args.cases, "t_final": args.t_final, "t_settle": t_settle, "seed": args.seed,
        "engine": {"solver": ej.DEFAULT_SOLVER, "rtol": ej.DEFAULT_RTOL, "atol": ej.DEFAULT_ATOL},
        "sample_cases": "ej.sample_cases(key, n): theta uniform over Omega_theta, d~ mixed constant/sinusoid/"
                        "multisine in 2-20 rad/s with sum|a| < delta_d - max(F_brk, Fc) theta1max, x0 uniform +-(2 mm, "
                        "0.02 m/s, 0.2 MPa), theta_hat(0) uniform over Omega_theta",
        "gains": {"default": "ej.ARCGains() (design notes), ej.PIDGains()",
                  **({"tuned": {s: {c: ej.gains_to_dict(g) for c, g in gs.items()} for s, gs in tuned.items()},
                      "tuned_dir": str(args.tuned_dir)} if tuned else {})},
        "gain_sets": list(gain_sets),
        "scenarios": {k: SCENARIOS[k]._asdict() for k in args.scenarios},
        "cylinder": {"nominal": params_to_dict(ej.CylinderParams()),
                     "spreads": ej.CylinderSpreads()._asdict()},
        "worst_case_search": {"starts": starts, "iterations": iters, "scenarios": args.search_scenarios,
                              "optimizer": "optax.adam(0.05)",
                              # the family shares one search only at the shared default gains
                              "groups": {g: _search_groups(args.controllers, shared_gains=g == "default")
                                         for g in gain_sets},
                              "same_starts_for_all": True,
                              "gradient": "forward mode, 6 tangents",
                              "random_baseline": "same number of simulations, uniform over the same box"},
        **run_stamp(),
        "units": {"rms_e": "m", "max_e": "m", "final_e": "m", "max_u": "A", "sat_frac": "1", "max_V4_ratio": "1",
                  "max_pressure": "1 (|P_L| / stall pressure)", "force_limit_frac": "1 (of the time)"},
        "percentiles": "over the cases that did not diverge; the diverged counted separately",
        "diverged_recheck": "each controller's n failed cases (DIVERGED or MAX_STEPS): the rechecked ones re-run "
                            "under the reference, still_diverged of them diverge there too and max_steps_at_reference "
                            "stay undecided; force_limited_max_steps used up the budget at the force limit and "
                            "are not re-run",
    }, "scenarios": {}}
    figures, violated = [], []
    for s_name in args.scenarios:
        scenario = SCENARIOS[s_name]
        save_dt = _save_dt(args.t_final, scenario)
        report["scenarios"][s_name] = {"save_dt": save_dt}
        per_case = {}  # (gain set, controller): (rms_e, finished) per case, for the paired comparisons
        for gain_set in gain_sets:
            at = {c: tuned[s_name][c] for c in args.controllers} if gain_set == "tuned" else {}
            results, rows = {}, {}
            for c in args.controllers:
                res = ej.run_batch(cases, c, gains=at.get(c), setup=setup, scenario=scenario, t_final=args.t_final,
                                   t_settle=t_settle, chunk_size=args.chunk, save_dt=save_dt,
                                   fields=("e", "u", "theta_hat", "V4"), progress=True)
                summary = res.summary()
                rows[c] = {**{k: summary[k] for k in SUMMARY}, "diverged": summary["diverged"],
                           "force_limited": summary["force_limited"], "worst_case": None, "wall_s": res.wall_s,
                           "diverged_recheck": _recheck_diverged(cases, res, c, at.get(c), setup, scenario,
                                                                 args.t_final, t_settle)}
                if s_name == "matched" and c in ("arc", "drc"):
                    check = _theorem1a_check(cases, res, c, at.get(c), setup, scenario, args.t_final, t_settle)
                    rows[c]["theorem1a"] = check
                    print(f"{c} ({gain_set} gains): Theorem 1 A on {check['n_clean']} clean cases, worst V4/bound "
                          f"{check['worst_clean_ratio']}, {check['n_over']} over 1, {check['still_violated']} still "
                          f"over at the reference")
                    violated.append((c, gain_set, check["still_violated"]))
                results[c] = res
                per_case[(gain_set, c)] = (np.asarray(res.metrics.rms_e), ~np.asarray(res.metrics.failed))
            if s_name in args.search_scenarios:
                for group in _search_groups(args.controllers, shared_gains=gain_set == "default"):
                    found = ej.worst_case_search(key_search, group, gains=at.get(group[0]), setup=setup, scenario=scenario,
                                                 t_final=args.t_final, t_settle=t_settle, n_starts=starts,
                                                 n_iters=iters, progress=True)
                    for c, wc in found.items():
                        rows[c]["worst_case"] = wc.as_dict()
            key = "controllers" if gain_set == "default" else "tuned_controllers"
            report["scenarios"][s_name][key] = rows
            _table(f"{s_name} ({gain_set} gains)", rows)
            report["wall_s"] = time.perf_counter() - t_start
            report["complete"] = s_name == args.scenarios[-1] and gain_set == gain_sets[-1]
            if main_process:  # one writer across processes: every process holds the same results
                figures += _save_scenario(args, s_name, results, cases, t_settle, report,
                                          tag="" if gain_set == "default" else "_tuned")
            del results
        report["scenarios"][s_name]["paired"] = paired_comparisons(per_case, args.controllers, gain_sets)
        if main_process:
            if s_name in args.search_scenarios:
                by_set = {g: report["scenarios"][s_name]["controllers" if g == "default" else "tuned_controllers"]
                          for g in gain_sets}
                figures.append(_budget_figure(args.out, s_name, by_set, starts))
            write_json_atomic(args.out / "robustness.json", report)
    if not main_process:
        return report
    print(f"\nwrote {args.out / 'robustness.json'} and {len(figures)} figures in {report['wall_s']:.0f} s")
    broken = [(c, g, n) for c, g, n in violated if n]
    if broken:
        raise SystemExit(f"Theorem 1 A violated on clean matched cases (controller, gains, count): {broken}")
    return report


if __name__ == "__main__":
    main()
