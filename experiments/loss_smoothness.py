"""Is the tuning loss differentiable where it is tuned?  Per case: the gradient against finite differences.

    python experiments/loss_smoothness.py [--gains results/campaign/matched/arc_gains.json]
                                          [--scenarios matched realistic] [--out results/loss_smoothness]

For each scenario and each of --cases training cases (the campaign's first
training batch: ``ej.tuning_cases(fold_in(k_train, 0), n)``, k_train the
first half of ``split(key(--seed))``), the loss of that case alone (the
campaign's ``ej.TuneLoss(peak=100)`` over --t-final, the counted current
the scenario's clip or 30 mA) at the given gains: its forward-mode gradient
g, and one-sided finite differences of the loss along -g/|g|
at steps h = 1e-2 ... 1e-6 (in the tuning space, i.e. relative changes of
the gains).  Where the loss is smooth the slopes agree with -|g| and with
each other; where it is not, the gradient overflows and the slopes change
with h by orders of magnitude.  It also records each case's time at the
counted current (``sat_frac``).  Writes OUT/loss_smoothness.json and
OUT/loss_smoothness.png (``--report-only`` redraws the figure from the JSON).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import ehs_jax as ej

ej.enable_x64()
ej.use_compilation_cache()

import jax  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from ehs_jax.io import run_stamp, save_figure_atomic, write_json_atomic  # noqa: E402

SCENARIOS = {"matched": ej.MATCHED, "realistic": ej.REALISTIC}
STEPS = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)


def case_table(scenario: ej.Scenario, gains, cases: ej.Cases, *, t_final: float, controller: str) -> list[dict]:
    """One row per case: loss [um], |g|, finite-difference slopes along -g/|g| [um per unit step], sat_frac."""
    n = ej.case_count(cases)
    u_limit = None if scenario.u_max is not None else ej.VALVE_CURRENT_LIMIT
    forward = ej.loss_program(cases.take(slice(0, 1)), controller, "forward", gains=gains, scenario=scenario,
                              loss=ej.TuneLoss(peak=100.0), t_final=t_final, u_limit=u_limit,
                              devices=jax.devices()[:1])
    primal = forward._replace(mode="primal")
    p0 = forward.flat0
    sat = np.asarray(jax.device_get(primal.metrics(p0, cases)).sat_frac)
    rows = []
    for i in range(n):
        case = cases.take(slice(i, i + 1))
        value, grad, _ = jax.device_get(forward(p0, case))
        norm = float(np.linalg.norm(grad))
        direction = -np.asarray(grad) / norm if norm > 0 else np.zeros_like(np.asarray(grad))
        slopes = [(float(primal(p0 + h * direction, case)[0]) - float(value)) / h for h in STEPS]
        rows.append({"case": i, "loss_um": float(value), "grad_norm": norm, "slope_along_minus_g": slopes,
                     "sat_frac": float(sat[i])})
        print(f"{scenario.name:<9} case {i}: loss {value:9.4g} um  |g| {norm:9.3g}  slopes "
              f"{' '.join(f'{x:+9.3g}' for x in slopes)}  sat {sat[i]:.3f}", flush=True)
    return rows


def figure(report: dict, path: Path) -> None:
    """Per scenario: each case's |finite-difference slope| / |g| against the step h (1 where the gradient holds)."""
    scenarios = report["scenarios"]
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5.5 * len(scenarios), 4), squeeze=False, sharey=True)
    steps = report["config"]["steps"]
    for ax, (s, rows) in zip(axes[0], scenarios.items()):
        for r in rows:
            ratio = np.abs(np.asarray(r["slope_along_minus_g"])) / r["grad_norm"]
            ax.loglog(steps, ratio, "o-" if r["sat_frac"] > 0 else "s--",
                      label=f"case {r['case']}: rail {100 * r['sat_frac']:.2g} %, |g| {r['grad_norm']:.2g}")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xlabel("finite-difference step h (tuning space)")
        ax.set_title(f"{s}: {report['config']['t_final']:g} s, one case each", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("|slope along -g/|g|| / |g|")
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gains", type=Path, default=Path("results/campaign/matched/arc_gains.json"))
    ap.add_argument("--controller", default="arc")
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    ap.add_argument("--cases", type=int, default=8)
    ap.add_argument("--t-final", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/loss_smoothness"))
    ap.add_argument("--report-only", action="store_true", help="redraw the figure from OUT/loss_smoothness.json")
    args = ap.parse_args(argv)
    if args.report_only:
        report = json.loads((args.out / "loss_smoothness.json").read_text())
        figure(report, args.out / "loss_smoothness.png")
        return report
    t0 = time.perf_counter()
    gains = ej.load_gains(args.gains)
    k_train, _ = jax.random.split(jax.random.key(args.seed))  # the campaign's training stream
    cases = ej.tuning_cases(jax.random.fold_in(k_train, 0), args.cases)
    report = {"config": {**{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                         "steps": list(STEPS), **run_stamp()},
              "scenarios": {}}
    for s in args.scenarios:
        report["scenarios"][s] = case_table(SCENARIOS[s], gains, cases, t_final=args.t_final,
                                            controller=args.controller)
    report["wall_s"] = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "loss_smoothness.json", report)
    figure(report, args.out / "loss_smoothness.png")
    print(f"wrote {args.out / 'loss_smoothness.json'} in {report['wall_s']:.0f} s")
    return report


if __name__ == "__main__":
    main()
