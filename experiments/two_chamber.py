"""The two-chamber cylinder against the paper's load-pressure model: where and how much they depart.

    python experiments/two_chamber.py [--out results/two_chamber] [--cases 128]

Writes OUT/two_chamber.json and OUT/two_chamber.png:

1. the hydraulic natural frequency along the stroke, omega_h(x_L) of the two
   chambers against the paper's constant sqrt(4 beta_e A^2 / (m Vt))
   (double rod and a single rod, alpha = 0.5, with and without air);
2. the closed loop under ARC (default engine, tight tolerances) on both plants
   at the reduction's assumptions, a 5 mm sinusoid about offsets along the
   stroke: the departure of P_L and x_L from the paper's plant;
3. the force limit: the committed tuned ARC and PID gains (results/tune/),
   and the default ARC and PID gains, in the realistic loop (ej.REALISTIC) on
   `--cases` fresh tuning cases with the paper's clipped plant and with the
   two-chamber cylinder: max |P_L| / P_stall over the completed cases, the
   force-limited cases and the time they spend at the limit, the chambers'
   pressure range (saved every 1 ms).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

import ehs_jax as ej

ej.use_host_devices()  # before JAX starts: one device per core
ej.enable_x64()
ej.use_compilation_cache()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from ehs_jax.io import params_to_dict, run_stamp, save_figure_atomic, write_json_atomic  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _frequencies(p: ej.PlantParams) -> dict:
    x_L = np.linspace(-0.095, 0.095, 39)
    paper = float(np.sqrt(4 * p.beta_e * p.A ** 2 / (p.m * p.Vt)))
    out = {"x_L": x_L.tolist(), "paper_rad_s": paper, "two_chamber_rad_s": {}}
    for label, cyl in (("double rod", ej.CylinderParams(air_fraction=0.0)),
                       ("double rod, air 0.005", ej.CylinderParams()),
                       ("single rod alpha 0.5", ej.CylinderParams(alpha=0.5, air_fraction=0.0,
                                                                  V2_0=0.5 * 2e-4 * 0.5 + 0.5e-4))):
        omega = []
        for x in x_L:
            P1, P2 = ej.chamber_pressures(0.0, p, cyl)
            omega.append(float(ej.natural_frequency(jnp.array([x, 0.0, P1, P2, 0.0]), p, cyl)))
        out["two_chamber_rad_s"][label] = omega
    return out


def _closed_loop(setup: ej.Setup) -> dict:
    cyl = ej.CylinderParams(air_fraction=0.0, C_ext=0.0, C_in=setup.plant.Ctm, dp_laminar=1e-3)
    paper = dataclasses.replace(setup.plant, Ps=setup.plant.Ps - cyl.P_r)
    rows = []
    for offset in (0.0, 0.02, 0.04, 0.06, 0.08):
        ref = ej.sinusoid(amplitude=5e-3, offset=offset)
        common = dict(t_final=0.5, theta_hat0=setup.theta_hat0, disturbance=setup.disturbance, save_dt=1e-3,
                      rtol=1e-9, atol=1e-9, x0=jnp.array([offset, 0.0, 0.0, 0.0]))
        a = ej.simulate(paper, setup.model, setup.gains, setup.bounds, ref, **common)
        b = ej.simulate(setup.plant, setup.model, setup.gains, setup.bounds, ref, cylinder=cyl, **common)
        P_L = np.asarray(ej.load_pressure(b.x[:, 2], b.x[:, 3], cyl))
        V1, V2 = ej.chamber_volumes(offset, setup.plant, cyl)
        rows.append({"offset_m": offset, "V1_over_V2": float(V1 / V2),
                     "P_L_departure_rel": float(np.max(np.abs(P_L - a.x[:, 2])) / np.max(np.abs(a.x[:, 2]))),
                     "x_L_departure_m": float(np.max(np.abs(b.x[:, 0] - a.x[:, 0]))),
                     "rms_e_paper_m": float(a.metrics.rms_e), "rms_e_two_chamber_m": float(b.metrics.rms_e)})
        print(f"offset {offset:5.2f} m: P_L departs {rows[-1]['P_L_departure_rel']:.2e} of its peak, x_L "
              f"{rows[-1]['x_L_departure_m']:.2e} m")
    return {"reference": "x_Ld = offset + 5 mm sin(2 pi t), 0.5 s, ARC default gains, tsit5 rtol = atol = 1e-9",
            "cylinder": "air 0, C_ext 0, C_in = Ctm, p_cr 1e-3 Pa (the reduction's assumptions)", "rows": rows}


def _force_limit(setup: ej.Setup, n: int, key) -> dict:
    cases = ej.tuning_cases(key, n)
    tuned = {c: ej.load_gains(ROOT / "results" / "tune" / f"{c}_gains.json") for c in ("arc", "pid")}
    runs = {}
    for label, controller, gains in (("ARC tuned", "arc", tuned["arc"]), ("PID tuned", "pid", tuned["pid"]),
                                     ("ARC default", "arc", None), ("PID default", "pid", None)):
        for plant in ("paper", "two-chamber"):
            scenario = ej.REALISTIC._replace(plant=plant)
            saved = dict(save_dt=1e-3, fields=("x",)) if plant == "two-chamber" else {}
            res = ej.run_batch(cases, controller, gains=gains, setup=setup, scenario=scenario, progress=True, **saved)
            m = res.metrics
            done = ~np.asarray(m.failed)
            limited = done & ((np.asarray(m.status) & int(ej.Status.FORCE_LIMITED)) != 0)
            runs[f"{label} / {plant}"] = {
                "max_pressure_p50": float(np.median(m.max_pressure[done])),
                "max_pressure_max": float(np.max(m.max_pressure[done])),
                "force_limited": int(limited.sum()), "diverged": int(np.sum(np.asarray(m.diverged))),
                "force_limit_frac_mean_of_limited": float(np.mean(np.asarray(m.force_limit_frac)[limited]))
                if limited.any() else 0.0,
                "rms_e_p50_m": float(np.median(np.asarray(m.rms_e)[done])), "wall_s": res.wall_s}
            r = runs[f"{label} / {plant}"]
            if saved:  # the chambers' absolute pressures over the completed cases, every 1 ms
                P = np.asarray(res.trajectories.x)[done][..., 2:4]
                r.update(chamber_pressure_min_Pa=float(P.min()), chamber_pressure_max_over_Ps=float(P.max() / setup.plant.Ps))
            print(f"{label:12s} {plant:12s} max|P_L|/P_stall p50 {r['max_pressure_p50']:.3f} max "
                  f"{r['max_pressure_max']:.3f}; force-limited {r['force_limited']}/{n}, diverged {r['diverged']}")
    return {"cases": n, "scenario": "ej.REALISTIC (full valve, Stribeck, 30 mA, 2 kHz ZOH, noise), plant paper or "
                                    "two-chamber (each case's drawn cylinder)", "runs": runs}


def _figure(freq: dict, loop: dict, path: Path) -> None:
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    x = np.asarray(freq["x_L"]) * 1e3
    for label, omega in freq["two_chamber_rad_s"].items():
        ax1.plot(x, np.asarray(omega) / (2 * np.pi), label=f"two chambers, {label}")
    ax1.axhline(freq["paper_rad_s"] / (2 * np.pi), color="k", ls="--", lw=1, label="paper (6)")
    ax1.set_xlabel("piston position x_L [mm]")
    ax1.set_ylabel("hydraulic natural frequency [Hz]")
    ax1.legend(fontsize=7)
    rows = loop["rows"]
    ax2.semilogy([r["offset_m"] * 1e3 for r in rows], [r["P_L_departure_rel"] for r in rows], "o-")
    ax2.set_xlabel("offset of the 5 mm sinusoid [mm]")
    ax2.set_ylabel("max |P_L two-chamber - P_L (6)| / max |P_L|")
    ax2.set_title("closed loop (ARC) at the reduction's assumptions", fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=100)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/two_chamber"))
    ap.add_argument("--cases", type=int, default=128, help="fresh tuning cases of the force-limit check")
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args(argv)
    if args.cases < 1:
        ap.error("--cases must be >= 1")
    setup = ej.default_setup()
    start = time.perf_counter()
    freq = _frequencies(ej.PlantParams())
    loop = _closed_loop(setup)
    force = _force_limit(setup, args.cases, jax.random.key(args.seed))
    report = {**run_stamp(ROOT),
              "natural_frequency": freq, "closed_loop_departure": loop, "force_limit": force,
              "cylinder_defaults": params_to_dict(ej.CylinderParams()),
              "wall_s": time.perf_counter() - start}
    args.out.mkdir(parents=True, exist_ok=True)
    _figure(freq, loop, args.out / "two_chamber.png")
    write_json_atomic(args.out / "two_chamber.json", report)
    print(f"wrote {args.out / 'two_chamber.json'} and two_chamber.png in {report['wall_s']:.0f} s")
    return report


if __name__ == "__main__":
    main()
