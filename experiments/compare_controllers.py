"""Controller comparison on the default benchmark (the project's main job).

    python experiments/compare_controllers.py [--t-final 2.0] [--out results/compare]

Runs ARC, DRC, AC, nominal backstepping and PID on ``ej.default_setup()``,
prints a table, and writes ``OUT/compare.json`` and ``OUT/compare.png``.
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

LABELS = {"arc": "ARC", "drc": "DRC", "ac": "AC", "nominal": "nominal", "pid": "PID"}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--out", type=Path, default=Path("results/compare"))
    args = ap.parse_args(argv)
    bench = ej.default_setup()
    t0 = time.perf_counter()
    res = ej.compare_controllers(bench, t_final=args.t_final, progress=tqdm)
    wall = time.perf_counter() - t0
    t_settle = min(bench.t_settle, args.t_final / 2)
    rows = {k: {m: float(v) for m, v in met.items()} for k, (_, met) in res.items()}
    engine = {"solver": ej.DEFAULT_SOLVER, "rtol": ej.DEFAULT_RTOL, "atol": ej.DEFAULT_ATOL}
    print(f"\nDefault benchmark ({args.t_final:g} s, {engine['solver']} at rtol {engine['rtol']:g}; "
          f"rms_e and max_e for t >= {t_settle:g} s)")
    print(f"{'controller':<10} {'rms_e [um]':>11} {'max_e [um]':>11} {'max|e1| [um]':>13} {'max|u| [mA]':>12} {'status':>7}")
    for k, r in rows.items():
        print(f"{LABELS[k]:<10} {1e6 * r['rms_e']:11.2f} {1e6 * r['max_e']:11.2f} {1e6 * r['max_e1']:13.2f} "
              f"{1e3 * r['max_u']:12.2f} {int(r['status']):7d}")
    write_json_atomic(args.out / "compare.json", {
        "benchmark": "ehs_jax.default_setup()", "t_final": args.t_final, "engine": engine, "t_settle": t_settle,
        "units": {"rms_e": "m", "max_e": "m", "max_e1": "m", "max_u": "A"}, "controllers": rows,
        "wall_s": wall,
    })
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for k, (sol, _) in res.items():
        t = np.asarray(sol.t)
        axes[0].semilogy(t, np.abs(np.asarray(sol.e)) + 1e-12, label=LABELS[k], lw=1)
        axes[1].plot(t, 1e3 * np.asarray(sol.u), label=LABELS[k], lw=1)
    arc = res["arc"][0]
    axes[2].semilogy(np.asarray(arc.t)[1:], np.asarray(arc.V4)[1:], label="ARC  V4(t)")
    axes[2].semilogy(np.asarray(arc.t)[1:], np.asarray(arc.V4_bound)[1:], "k--", label="Theorem 1 A bound")
    axes[0].set_ylabel("|x_L - x_Ld| [m]")
    axes[1].set_ylabel("u [mA]")
    axes[2].set_ylabel("V4")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, ncol=5 if ax is not axes[2] else 1)
    axes[0].set_title("Default benchmark: m = 60 kg, beta_e = 3e8 Pa (model: 40 kg, 2e8), d = 5 + 1.4 sin 7t", fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, args.out / "compare.png", dpi=110)
    print(f"wrote {args.out / 'compare.json'} and {args.out / 'compare.png'} ({wall:.1f} s)")
    return rows


if __name__ == "__main__":
    main()
