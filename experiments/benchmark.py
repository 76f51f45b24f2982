"""Throughput of batched simulation and of the tuning gradient, on this machine.

    python experiments/benchmark.py [--quick] [--out results/benchmark]

Measures, in one process and float64:
  * the machine's peak: a large float64 matmul (NumPy), in GFLOP/s;
  * forward simulation: ARC (reduced valve, continuous control) through
    ``ej.run_batch`` over all local devices, in case-steps/s, and its compile time;
  * the gradient of the tuning loss with respect to all tuning parameters, by
    forward mode (one jvp per parameter, batched) and by checkpointed reverse
    mode, against the primal loss on the same cases, in case-steps/s.
Medians of --repeats runs after one warm-up (compile) run.  Writes
OUT/benchmark.json.  Timing lives here, never in the tests.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import ehs_jax as ej

N_DEVICES = ej.use_host_devices()
ej.enable_x64()

import jax  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from ehs_jax import tuning  # noqa: E402
from ehs_jax.io import write_json_atomic  # noqa: E402


def _timed(fn, repeats: int) -> dict:
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - start)
    return {"first_s": first, "median_s": statistics.median(runs), "runs_s": runs}


def peak_gflops(n: int = 2048, repeats: int = 3) -> float:
    a = np.random.default_rng(0).standard_normal((n, n))
    t = _timed(lambda: a @ a, repeats)["median_s"]
    return 2 * n ** 3 / t / 1e9


def forward(n_cases: int, t_final: float, repeats: int) -> dict:
    cases = ej.sample_cases(jax.random.key(0), n_cases)
    setup = ej.default_benchmark()
    steps = round(t_final / setup.dt)
    t = _timed(lambda: ej.run_batch(cases, "arc", t_final=t_final, chunk_size=n_cases).metrics, repeats)
    return {"cases": n_cases, "steps": steps, **t, "case_steps_per_s": n_cases * steps / t["median_s"],
            "compile_s": t["first_s"] - t["median_s"]}


def gradients(n_cases: int, t_final: float, repeats: int) -> dict:
    setup = ej.default_benchmark()
    cases = ej.tuning_cases(jax.random.key(1), n_cases)
    mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:max(d for d in range(1, N_DEVICES + 1)
                                                                if n_cases % d == 0)]), ("cases",))
    cases = jax.device_put(cases, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("cases")))
    space, loss = ej.gain_space("arc"), ej.TuneLoss()
    flat, _ = ravel_pytree(space.encode(setup.gains))
    steps = round(t_final / setup.dt)
    out = {"cases": n_cases, "steps": steps, "parameters": int(flat.shape[0])}
    for mode in ("primal", "forward", "reverse"):
        st, init, dyn = ej.prepare_batch(cases, "arc", setup=setup, scenario=ej.TUNING, t_final=t_final,
                                         u_limit=0.03, check_dt=False, checkpoint=mode == "reverse",
                                         partials="dense" if mode == "reverse" else "sparse")
        if mode == "primal":
            fn = jax.jit(lambda x, c, st=st, init=init, dyn=dyn:
                         tuning._loss_fn(st, init, space, loss, dyn, setup.gains, x, c)[0])
        else:
            fn = lambda x, c, st=st, init=init, dyn=dyn, mode=mode: tuning._value_and_grad(  # noqa: E731
                st, init, space, loss, mode, dyn, setup.gains, x, c)
        t = _timed(lambda: fn(flat, cases), repeats)
        out[mode] = {**t, "case_steps_per_s": n_cases * steps / t["median_s"], "compile_s": t["first_s"] - t["median_s"]}
    for mode in ("forward", "reverse"):
        out[mode]["cost_vs_primal"] = out[mode]["median_s"] / out["primal"]["median_s"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("results/benchmark"))
    args = ap.parse_args()
    fwd = (256, 0.02) if args.quick else (4096, 0.1)
    grad = (4, 0.01) if args.quick else (16, 0.1)
    report = {"machine": {"processor": platform.processor() or platform.machine(), "devices": N_DEVICES,
                          "jax": jax.__version__, "numpy": np.__version__},
              "quick": args.quick, "repeats": args.repeats, "peak_gflops_float64_matmul": peak_gflops()}
    print(f"peak (float64 matmul): {report['peak_gflops_float64_matmul']:.1f} GFLOP/s")
    report["forward"] = forward(*fwd, args.repeats)
    f = report["forward"]
    print(f"forward ARC, {f['cases']} cases x {f['steps']} steps: {f['case_steps_per_s']:.3g} case-steps/s "
          f"(compile {f['compile_s']:.1f} s)")
    report["gradients"] = g = gradients(*grad, args.repeats)
    for mode in ("primal", "forward", "reverse"):
        extra = f", {g[mode]['cost_vs_primal']:.1f}x primal" if mode != "primal" else ""
        print(f"tuning loss {mode:8s} ({g['parameters']} parameters): {g[mode]['case_steps_per_s']:.3g} case-steps/s"
              f"{extra} (compile {g[mode]['compile_s']:.1f} s)")
    write_json_atomic(args.out / "benchmark.json", report)
    print(f"wrote {args.out / 'benchmark.json'}")


if __name__ == "__main__":
    main()
