"""Across processes on one machine: 1 process x 2 devices against 2 processes x 1 device.

    python experiments/scaling.py [--cases 128] [--t-final 0.1] [--repeats 3] [--out results/scaling]

The same ``ej.run_batch`` (ARC, matched scenario, default engine, the same
cases) runs in one process with two CPU devices, then across two local
processes (``ej.distributed.launch_local``) with one device each, so that
both use the same cores.  Each reports the median wall time of --repeats runs
after a compiling one, in cases per second, and the cost of gathering a
batch's metrics across the processes (``ej.fetch`` of the per-case metrics,
timed alone).  Writes OUT/scaling.json.  Timing lives here, never in the tests.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import ehs_jax as ej
from ehs_jax.io import write_json_atomic


def _measure(args) -> dict:
    """In a worker: the batch's timings on this process layout."""
    ej.enable_x64()
    import jax
    import numpy as np

    setup = ej.default_setup()
    cases = ej.sample_cases(jax.random.key(args.seed), args.cases, model=setup.model, bounds=setup.bounds)
    run = lambda: ej.run_batch(cases, "arc", setup=setup, t_final=args.t_final, t_settle=args.t_final / 2)  # noqa: E731
    start = time.perf_counter()
    run()
    first_s = time.perf_counter() - start
    walls = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        res = run()
        walls.append(time.perf_counter() - start)
    # the gather alone: a batch's metrics as a global array split over every device, fetched whole
    spread = ej.place(res.metrics, ej.case_sharding(args.cases))
    gathers = []
    for _ in range(max(args.repeats, 5)):
        start = time.perf_counter()
        ej.fetch(spread)
        gathers.append(time.perf_counter() - start)
    wall = float(np.median(walls))
    return {"processes": jax.process_count(), "devices": jax.device_count(), "first_run_s": first_s,
            "wall_s": walls, "median_wall_s": wall, "cases_per_s": args.cases / wall,
            "gather_s": float(np.median(gathers)), "gather_fraction": float(np.median(gathers)) / wall,
            "mean_steps": float(np.mean(res.metrics.n_steps)), "rms_e_sum": float(np.sum(res.metrics.rms_e))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=128)
    ap.add_argument("--t-final", type=float, default=0.1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/scaling"))
    ap.add_argument("--part", type=Path, default=None, help="(internal) a worker writes its timings here")
    ej.distributed.add_arguments(ap)
    args = ap.parse_args()
    if args.part is not None:  # a worker of one layout
        if not ej.distributed.from_arguments(args, [__file__, *sys.argv[1:]]):
            return
        row = _measure(args)
        if ej.distributed.is_main():
            args.part.write_text(json.dumps(row))
        return
    if args.cases < 2 or args.cases % 2:
        ap.error("--cases must be an even number >= 2")
    common = [__file__, "--cases", str(args.cases), "--t-final", str(args.t_final), "--repeats", str(args.repeats),
              "--seed", str(args.seed)]
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        one, two = Path(tmp) / "one.json", Path(tmp) / "two.json"
        env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
        subprocess.run([sys.executable, *common, "--part", str(one)], env=env, check=True)
        rows["1 process x 2 devices"] = json.loads(one.read_text())
        ej.distributed.launch_local([*common, "--part", str(two)], num_processes=2, devices_per_process=1)
        rows["2 processes x 1 device"] = json.loads(two.read_text())
    a, b = rows["1 process x 2 devices"], rows["2 processes x 1 device"]
    report = {"config": {"cases": args.cases, "t_final": args.t_final, "repeats": args.repeats, "seed": args.seed,
                         "controller": "arc", "scenario": "matched",
                         "engine": {"solver": ej.DEFAULT_SOLVER, "rtol": ej.DEFAULT_RTOL, "atol": ej.DEFAULT_ATOL},
                         "machine": platform.machine(), "cpus": os.cpu_count(),
                         "collectives": "gloo over TCP on 127.0.0.1"},
              "rows": rows,
              "two_processes_vs_one": a["median_wall_s"] / b["median_wall_s"],
              "same_results": abs(a["rms_e_sum"] / b["rms_e_sum"] - 1)}
    for name, r in rows.items():
        print(f"{name:<24} {r['median_wall_s']:8.2f} s  {r['cases_per_s']:8.1f} cases/s  "
              f"gather {r['gather_s'] * 1e3:7.2f} ms ({100 * r['gather_fraction']:.2f} %)")
    print(f"2 processes against 1: {report['two_processes_vs_one']:.2f}x the speed; summed rms_e agree to "
          f"{report['same_results']:.1e}")
    write_json_atomic(args.out / "scaling.json", report)
    print(f"wrote {args.out / 'scaling.json'}")


if __name__ == "__main__":
    main()
