"""Accuracy against cost: every engine against a tight reference, on two benchmarks.

    python experiments/convergence.py [--cases 64] [--t-final 2] [--out results/convergence]

Benchmarks (the same cases for every engine):
  matched  ej.sample_cases over the uncertainty set, the default (untuned)
           ARC gains, ej.MATCHED: the robustness study's batch;
  tuning   ej.tuning_cases, the committed tuned ARC gains
           (results/tune/arc_gains.json), ej.TUNING: the tuning step's batch.

The reference for rms_e is Dopri8 at rtol = atol = --ref-rtol.  max_u is a
maximum of a spiky signal over time: Dopri8's long steps (0.4 ms on the
tuning batch) sample it worse than a fine fixed step does, so its reference
is the finest RK4 run, which evaluates u every 5 us (RK4 at 1e-5 and 5e-6 s
agree to the figure in the JSON).  For every engine the script reports the
wall time of one run_batch of all cases (median of --repeats after a
compiling call), steps per case, the lockstep efficiency (mean / max steps:
the cases run as one chunk) and the relative error of rms_e and max_u per case
against the references (median and max), and the per-case values.  Writes
OUT/convergence.json and OUT/convergence.png (error against wall time).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import ehs_jax as ej

ej.use_host_devices()  # before JAX starts: one device per core
ej.enable_x64()

import jax  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from ehs_jax.io import run_stamp, save_figure_atomic, write_json_atomic  # noqa: E402

ENGINES = {
    **{f"rk4 dt={dt:g}": dict(solver="rk4", dt=dt, stages="unrolled") for dt in (2e-5, 1e-5, 5e-6)},
    **{f"tsit5 rtol={r:g}": dict(solver="tsit5", rtol=r, atol=r) for r in (1e-4, 1e-5, 1e-6, 3e-7, 1e-7)},
    **{f"dopri5 rtol={r:g}": dict(solver="dopri5", rtol=r, atol=r) for r in (1e-5, 1e-6)},
}
METRICS = ("rms_e", "max_u")


def _benchmark(name: str, n: int, gains_path: Path):
    if name == "matched":
        return ej.sample_cases(jax.random.key(0), n), None, ej.MATCHED
    return ej.tuning_cases(jax.random.key(11), n), ej.load_gains(gains_path), ej.TUNING


def _run(cases, gains, scenario, t_final, numerics, repeats):
    run = lambda: ej.run_batch(cases, "arc", gains=gains, scenario=scenario, t_final=t_final,  # noqa: E731
                               t_settle=t_final / 2, u_limit=ej.VALVE_CURRENT_LIMIT, chunk_size=cases.n, **numerics)
    start = time.perf_counter()
    res = run()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        res = run()
        times.append(time.perf_counter() - start)
    return res.metrics, {"first_call_s": first, "median_s": float(np.median(times)), "times_s": times}


MAX_U_REFERENCE = "rk4 dt=5e-06"


def _errors(m, refs: dict) -> dict:
    out = {"n_failed": int(np.sum(m.failed))}
    for k in METRICS:
        ref = refs[k]
        ok = ~np.asarray(m.failed) & ~np.asarray(ref.failed)
        rel = np.abs(np.asarray(getattr(m, k))[ok] / np.asarray(getattr(ref, k))[ok] - 1)
        out[k] = {"median": float(np.median(rel)), "max": float(np.max(rel)), "n_compared": int(ok.sum())}
    return out


def _steps(m) -> dict:
    total = np.asarray(m.n_steps, np.int64) + np.asarray(m.n_rejected, np.int64)
    return {"mean": float(total.mean()), "max": int(total.max()), "rejected_mean": float(np.mean(m.n_rejected))}


def _figure(report: dict, path: Path) -> None:
    fig, axes = plt.subplots(len(report["benchmarks"]), 2, figsize=(10, 3.6 * len(report["benchmarks"])),
                             squeeze=False)
    for row, (bench, data) in zip(axes, report["benchmarks"].items()):
        for ax, k in zip(row, METRICS):
            for family, marker in (("rk4", "s"), ("tsit5", "o"), ("dopri5", "^")):
                pts = [(e["median_s"], e["errors"][k]["max"], name) for name, e in data["engines"].items()
                       if name.startswith(family)]
                if pts:
                    ax.loglog([p[0] for p in pts], [max(p[1], 1e-12) for p in pts], marker + "-", label=family)
                    for x, y, name in pts:
                        ax.annotate(name.split("=")[1], (x, max(y, 1e-12)), fontsize=7, xytext=(3, 3),
                                    textcoords="offset points")
            ax.axhline(1e-3, color="k", ls=":", lw=1)
            ax.set_xlabel("wall time of the batch [s]")
            ax.set_ylabel(f"max relative error of {k}")
            ax.set_title(f"{bench}: {data['n']} cases x {report['config']['t_final']:g} s", fontsize=10)
            ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=100)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=64)
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--ref-rtol", type=float, default=1e-10)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--benchmarks", nargs="+", default=["matched", "tuning"], choices=["matched", "tuning"])
    ap.add_argument("--engines", nargs="+", default=list(ENGINES), choices=list(ENGINES))
    ap.add_argument("--gains", type=Path, default=Path("results/tune/arc_gains.json"))
    ap.add_argument("--out", type=Path, default=Path("results/convergence"))
    args = ap.parse_args(argv)
    reference = dict(solver="dopri8", rtol=args.ref_rtol, atol=args.ref_rtol, max_steps=2_000_000)
    report = {"config": {"cases": args.cases, "t_final": args.t_final, "reference": reference,
                         "repeats": args.repeats, **run_stamp(),
                         "default_engine": {"solver": ej.DEFAULT_SOLVER, "rtol": ej.DEFAULT_RTOL,
                                            "atol": ej.DEFAULT_ATOL}},
              "benchmarks": {}}
    for bench in args.benchmarks:
        cases, gains, scenario = _benchmark(bench, args.cases, args.gains)
        ref, ref_time = _run(cases, gains, scenario, args.t_final, reference, 0)
        data = {"n": cases.n, "reference": {"first_call_s": ref_time["first_call_s"], "steps": _steps(ref),
                                            "n_failed": int(np.sum(ref.failed)),
                                            "max_u_reference": MAX_U_REFERENCE}, "engines": {}}
        print(f"{bench}: reference {ref_time['first_call_s']:.1f} s, steps {data['reference']['steps']}")
        runs = {}
        # the max_u reference first, so that every engine compares against it
        names = sorted(args.engines, key=lambda name: name != MAX_U_REFERENCE)
        for name in names:
            m, t = _run(cases, gains, scenario, args.t_final, ENGINES[name], args.repeats)
            runs[name] = m
            refs = {"rms_e": ref, "max_u": runs.get(MAX_U_REFERENCE, ref)}
            steps = _steps(m)
            data["engines"][name] = {**t, "numerics": ENGINES[name], "steps": steps, "errors": _errors(m, refs),
                                     "lockstep_efficiency": steps["mean"] / steps["max"],
                                     "per_case": {k: np.asarray(getattr(m, k)).tolist() for k in METRICS}}
            e = data["engines"][name]["errors"]
            print(f"  {name:<18} {t['median_s']:7.2f} s  steps mean {steps['mean']:8.0f} max {steps['max']:7d}  "
                  f"rms_e max {e['rms_e']['max']:.1e}  max_u max {e['max_u']['max']:.1e}  failed {e['n_failed']}",
                  flush=True)
            data["reference"]["per_case"] = {k: np.asarray(getattr(ref, k)).tolist() for k in METRICS}
            report["benchmarks"][bench] = data
            write_json_atomic(args.out / "convergence.json", report)
    _figure(report, args.out / "convergence.png")
    print(f"wrote {args.out / 'convergence.json'} and convergence.png")
    return report


if __name__ == "__main__":
    main()
