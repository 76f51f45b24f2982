"""Controller comparison on the default benchmark, at default and at tuned gains (the project's main job).

    python experiments/compare_controllers.py [--t-final 2.0] [--tuned-dir results/campaign/matched] [--out results/compare]

Runs ARC, DRC, AC, nominal backstepping and PID on ``ej.default_setup()``,
each at its default gains and at the gains tuned for it in the matched loop
(``TUNED_DIR/<controller>_gains.json``, written by ``experiments/campaign.py``:
every controller tuned by the same machinery).  A controller without tuned
gains there shows "-" in the tuned column.  Prints the table side by side and
writes ``OUT/compare.json`` and ``OUT/compare.png`` (one colour per
controller; solid at default gains, dashed at tuned gains).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import ehs_jax as ej  # noqa: E402

ej.enable_x64()

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from ehs_jax.io import save_figure_atomic, write_json_atomic  # noqa: E402

try:
    from tqdm import tqdm
except ImportError:  # progress bar is optional
    tqdm = None

LABELS, COLORS = ej.CONTROLLER_LABELS, ej.CONTROLLER_COLORS


def tuned_gains(tuned_dir: Path, controllers) -> dict:
    """{controller: gains} for the controllers tuned in ``tuned_dir`` (the others are left out)."""
    return {c: ej.load_gains(tuned_dir / f"{c}_gains.json") for c in controllers
            if (tuned_dir / f"{c}_gains.json").exists()}


def _rows(res: dict) -> dict:
    return {k: {m: float(v) for m, v in met.items()} for k, (_, met) in res.items()}


def _figure(runs: dict, path: Path) -> None:
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for gain_set, style in (("default", "-"), ("tuned", "--")):
        for k, (sol, _) in runs.get(gain_set, {}).items():
            t = np.asarray(sol.t)
            label = f"{LABELS[k]} ({gain_set})"
            axes[0].semilogy(t, np.abs(np.asarray(sol.e)) + 1e-12, style, color=COLORS[k], label=label, lw=1)
            axes[1].plot(t, 1e3 * np.asarray(sol.u), style, color=COLORS[k], label=label, lw=1)
    for gain_set, style in (("default", "-"), ("tuned", "--")):
        if "arc" in runs.get(gain_set, {}):
            arc = runs[gain_set]["arc"][0]
            axes[2].semilogy(np.asarray(arc.t)[1:], np.asarray(arc.V4)[1:], style, color=COLORS["arc"],
                             label=f"ARC V4(t) ({gain_set})")
            axes[2].semilogy(np.asarray(arc.t)[1:], np.asarray(arc.V4_bound)[1:], style, color="k", lw=0.8,
                             label=f"Theorem 1 A bound ({gain_set})")
    axes[0].set_ylabel("|x_L - x_Ld| [m]")
    axes[1].set_ylabel("u [mA]")
    axes[2].set_ylabel("V4")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=5 if ax is not axes[2] else 2)
    axes[0].set_title("Default benchmark: m = 60 kg, beta_e = 3e8 Pa (model: 40 kg, 2e8), d = 5 + 1.4 sin 7t; "
                      "solid: default gains, dashed: tuned", fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--tuned-dir", type=Path, default=Path("results/campaign/matched"),
                    help="the tuned gains, TUNED_DIR/<controller>_gains.json")
    ap.add_argument("--out", type=Path, default=Path("results/compare"))
    args = ap.parse_args(argv)
    setup = ej.default_setup()
    controllers = ej.COMPARED_CONTROLLERS
    tuned = tuned_gains(args.tuned_dir, controllers)
    t0 = time.perf_counter()
    runs = {"default": ej.compare_controllers(setup, t_final=args.t_final, progress=tqdm)}
    if tuned:
        runs["tuned"] = ej.compare_controllers(setup, tuple(tuned), gains=tuned, t_final=args.t_final, progress=tqdm)
    wall = time.perf_counter() - t0
    t_settle = min(setup.t_settle, args.t_final / 2)
    rows = {g: _rows(r) for g, r in runs.items()}
    engine = {"solver": ej.DEFAULT_SOLVER, "rtol": ej.DEFAULT_RTOL, "atol": ej.DEFAULT_ATOL}
    print(f"\nDefault benchmark ({args.t_final:g} s, {engine['solver']} at rtol {engine['rtol']:g}; "
          f"rms_e and max_e for t >= {t_settle:g} s); default gains | tuned gains ({args.tuned_dir})")
    fmt = lambda r, m, s: f"{s * r[m]:9.2f}" if r is not None else f"{'-':>9}"  # noqa: E731
    print(f"{'controller':<10} {'rms_e [um]':>19} {'max_e [um]':>19} {'max|u| [mA]':>19} {'status':>9}")
    for k in controllers:
        d, t = rows["default"][k], rows.get("tuned", {}).get(k)
        print(f"{LABELS[k]:<10} {fmt(d, 'rms_e', 1e6)} {fmt(t, 'rms_e', 1e6)} {fmt(d, 'max_e', 1e6)} "
              f"{fmt(t, 'max_e', 1e6)} {fmt(d, 'max_u', 1e3)} {fmt(t, 'max_u', 1e3)} "
              f"{int(d['status']):4d} {'-' if t is None else int(t['status']):>4}")
    write_json_atomic(args.out / "compare.json", {
        "benchmark": "ehs_jax.default_setup()", "t_final": args.t_final, "engine": engine, "t_settle": t_settle,
        "units": {"rms_e": "m", "max_e": "m", "max_e1": "m", "max_u": "A"},
        "controllers": rows["default"], "tuned_controllers": rows.get("tuned", {}),
        "tuned_gains": {c: ej.gains_to_dict(g) for c, g in tuned.items()}, "tuned_dir": str(args.tuned_dir),
        "wall_s": wall,
    })
    _figure(runs, args.out / "compare.png")
    print(f"wrote {args.out / 'compare.json'} and {args.out / 'compare.png'} ({wall:.1f} s)")
    return rows


if __name__ == "__main__":
    main()
