"""float32 against float64: the error of float32 on the same cases, and both throughputs against the batch size.

    python experiments/precision.py [--cases 1024 4096] [--steps 1000] [--error-cases 1024] [--out results/precision]

ehs_jax simulates in float64 (``ej.enable_x64``); this measures what float32
would cost in accuracy and gain in speed, for the issue's GPU check (batch
1e4 to 1e6: ``--cases 10000 100000 1000000``) as well as on the CPU.  JAX's
precision is a per-process setting, so each precision runs in a worker
process of its own, in turn (never at once: they would share the cores):

  * error: both workers run the same ``--error-cases`` ARC cases (drawn once
    in float64 and rounded to float32 for the float32 worker) over
    ``--error-t-final`` seconds and return their per-case metrics; reported
    are the DIVERGED counts and the relative error of float32's rms_e and
    max_u over the cases stable in both;
  * speed: each worker runs ``ej.run_batch`` (ARC, reduced valve, metrics
    only, one chunk) at every ``--cases`` size over ``--steps`` steps, and
    reports the median wall time of ``--repeats`` runs after a compile run,
    in case-steps/s.

Writes OUT/precision.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import timed  # noqa: E402

PRECISIONS = ("float64", "float32")
DT = 2e-5


def _flat_cases(cases):
    """Cases as a list of NumPy leaves (PRNG keys as their raw data), and which leaves are keys."""
    import jax

    leaves = jax.tree_util.tree_leaves(cases)
    is_key = [jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key) for leaf in leaves]
    return [np.asarray(jax.random.key_data(leaf) if k else leaf) for leaf, k in zip(leaves, is_key)], is_key


def _worker(precision: str, cases_file: str, sizes, steps: int, repeats: int, error_t_final: float,
            out_file: str) -> None:
    import ehs_jax as ej

    ej.use_host_devices()
    ej.enable_x64(precision == "float64")
    import jax
    import jax.numpy as jnp

    template = ej.sample_cases(jax.random.key(0), 2)
    data = np.load(cases_file)
    is_key = list(data["is_key"])
    leaves = [jax.random.wrap_key_data(jnp.asarray(data[f"leaf{i}"])) if k else jnp.asarray(data[f"leaf{i}"])
              for i, k in enumerate(is_key)]
    error_cases = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)
    n_err = error_cases.n
    m = ej.run_batch(error_cases, "arc", solver="rk4", t_final=error_t_final, t_settle=error_t_final / 2,
                     chunk_size=n_err).metrics
    result = {"precision": precision, "dtype": str(np.asarray(m.rms_e).dtype), "device": jax.devices()[0].device_kind,
              "devices": len(jax.devices()), "metrics": {f: np.asarray(getattr(m, f)).tolist()
                                                         for f in ("rms_e", "max_u", "status")}, "speed": []}
    for n in sizes:
        cases = ej.sample_cases(jax.random.key(1), n)
        t = timed(lambda: ej.run_batch(cases, "arc", solver="rk4", t_final=steps * DT, chunk_size=n).metrics.rms_e, repeats)
        rate = n * steps / t["median_s"]
        result["speed"].append({"cases": n, "steps": steps, **t, "case_steps_per_s": rate})
        print(f"  {precision} {n} cases x {steps} steps: {rate:.3g} case-steps/s", flush=True)
    with open(out_file, "w") as f:
        json.dump(result, f)


def _error(ref: dict, test: dict) -> dict:
    """float32's per-case metric errors against float64's, over the cases stable in both."""
    diverged = {k: (np.asarray(r["metrics"]["status"]) & 1) != 0 for k, r in (("float64", ref), ("float32", test))}
    both = ~diverged["float64"] & ~diverged["float32"]
    out = {"cases": int(both.size), "diverged": {k: int(v.sum()) for k, v in diverged.items()},
           "diverged_in_float32_only": int(np.sum(diverged["float32"] & ~diverged["float64"]))}
    for field in ("rms_e", "max_u"):
        a, b = np.asarray(ref["metrics"][field])[both], np.asarray(test["metrics"][field])[both]
        rel = np.abs(b - a) / np.abs(a)
        out[field] = {"median_rel": float(np.median(rel)), "p95_rel": float(np.percentile(rel, 95)),
                      "max_rel": float(np.max(rel))}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, nargs="+", default=[1024, 4096], help="batch sizes of the speed runs")
    ap.add_argument("--steps", type=int, default=1000, help="steps of the speed runs (dt = 2e-5 s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--error-cases", type=int, default=1024)
    ap.add_argument("--error-t-final", type=float, default=0.5, help="horizon of the error runs [s]")
    ap.add_argument("--out", default="results/precision")
    ap.add_argument("--worker", choices=PRECISIONS, help=argparse.SUPPRESS)
    ap.add_argument("--cases-file", help=argparse.SUPPRESS)
    ap.add_argument("--result-file", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        _worker(args.worker, args.cases_file, args.cases, args.steps, args.repeats, args.error_t_final,
                args.result_file)
        return {}

    import ehs_jax as ej

    ej.enable_x64()
    import jax

    from ehs_jax.io import write_json_atomic

    leaves, is_key = _flat_cases(ej.sample_cases(jax.random.key(0), args.error_cases))
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        cases_file = os.path.join(tmp, "cases.npz")
        np.savez(cases_file, is_key=np.asarray(is_key), **{f"leaf{i}": leaf for i, leaf in enumerate(leaves)})
        for precision in PRECISIONS:
            result_file = os.path.join(tmp, f"{precision}.json")
            cmd = [sys.executable, __file__, "--worker", precision, "--cases-file", cases_file,
                   "--result-file", result_file, "--cases", *map(str, args.cases), "--steps", str(args.steps),
                   "--repeats", str(args.repeats), "--error-t-final", str(args.error_t_final)]
            subprocess.run(cmd, check=True)
            with open(result_file) as f:
                results[precision] = json.load(f)
    report = {"device": results["float64"]["device"], "devices": results["float64"]["devices"],
              "dt": DT, "error_t_final": args.error_t_final,
              "dtypes": {p: r["dtype"] for p, r in results.items()},
              "float32_error": _error(results["float64"], results["float32"]),
              "speed": {p: r["speed"] for p, r in results.items()}}
    report["speed_ratio_float32_over_float64"] = [
        b["case_steps_per_s"] / a["case_steps_per_s"] for a, b in zip(report["speed"]["float64"],
                                                                      report["speed"]["float32"])]
    out = Path(args.out)
    write_json_atomic(out / "precision.json", report)
    err = report["float32_error"]
    print(f"{report['device']} x {report['devices']}; float32 against float64 on {err['cases']} cases over "
          f"{args.error_t_final} s: diverged {err['diverged']['float64']} / {err['diverged']['float32']}, "
          f"rms_e relative error median {err['rms_e']['median_rel']:.2g}, p95 {err['rms_e']['p95_rel']:.2g}, "
          f"max_u median {err['max_u']['median_rel']:.2g}")
    for a, b, ratio in zip(report["speed"]["float64"], report["speed"]["float32"],
                           report["speed_ratio_float32_over_float64"]):
        print(f"  {a['cases']:8d} cases x {a['steps']} steps: float64 {a['case_steps_per_s']:.3g}, "
              f"float32 {b['case_steps_per_s']:.3g} case-steps/s ({ratio:.2f}x)")
    print(f"wrote {out / 'precision.json'}")
    return report


if __name__ == "__main__":
    main()
