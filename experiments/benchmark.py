"""Throughput of batched simulation and of the tuning gradient, against peers and the machine's peak.

    python experiments/benchmark.py [--quick] [--out results/benchmark]

Measures, in one process and float64, on every local device (the CPU cores
as XLA host devices):
  * the machine's peak: a large float64 matmul (NumPy and JAX), in GFLOP/s,
    and the elementwise ceiling: eight independent float64 multiply-add
    chains in one fused loop, sharded over the devices like the batch;
  * the flops per case of one closed-loop evaluation (XLA cost_analysis of
    the batched right-hand side: plant + ARC law + filter), of one RK4
    case-step and of the ARC law alone;
  * forward simulation: ARC (reduced valve, continuous control) through
    ``ej.run_batch``, in case-steps/s, its compile time, and the fraction of
    the peak flop rate it reaches, with the RK4 stages as a loop ("scan") and
    unrolled ("unrolled"; what ``stages="auto"`` picks for long runs); and
    the same loop with the PID law, which leaves the ARC law's share of a step;
  * scaling: wall time against cases and against steps, and the compiled
    program's temporary memory against steps (metrics only: constant);
  * the gradient of the tuning loss with respect to all tuning parameters, by
    forward mode (one jvp per parameter, batched) and by checkpointed reverse
    mode, against the primal loss, in case-steps/s at 16 and 256 cases
    (reverse mode also at 1024), the flops of the tuning step, its jvp and its
    vjp (what each mode must compute), and the compiled memory of both
    at 1024 cases x 50,000 steps;
  * peers on the same cases, step and horizon (experiments/peers.py): diffrax
    (``diffeqsolve``, classical RK4, fixed step, vmap over cases, sharded the
    same way) and SciPy ``solve_ivp`` (LSODA, RK45) per case on the same
    jitted right-hand side.  Their final errors are checked against ehs_jax's.
Medians of --repeats runs after one warm-up (compile) run.  Writes
OUT/benchmark.json and prints a table.  Timing lives here, never in the tests.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import ehs_jax as ej

N_DEVICES = ej.use_host_devices()
ej.enable_x64()
# a fresh cache: the first compile is cold, a second one after clearing JAX's in-memory caches is the disk hit
import tempfile  # noqa: E402

CACHE_DIR = ej.use_compilation_cache(tempfile.mkdtemp(prefix="ehs_jax_bench_cache_"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ehs_jax.internal as eji  # noqa: E402
from ehs_jax.io import write_json_atomic  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import peers  # noqa: E402
from timing import timed  # noqa: E402

# (full, quick) sizes: (cases, t_final [s]); dt = 2e-5 s throughout
SIZES = {
    "forward": ((4096, 0.1), (256, 0.02)),
    "cases_scaling": (((256, 1024, 4096), 0.05), ((64, 256), 0.01)),
    "steps_scaling": ((1024, (0.025, 0.05, 0.1)), (64, (0.01, 0.02))),
    "memory_steps": ((1000, 10_000, 50_000), (100, 1000)),
    "gradients": (((16, 256), 0.04), ((4,), 0.01)),
    "gradients_reverse": ((1024, 0.04), None),  # reverse mode's gain with the batch (forward mode's would take minutes)
    "gradient_memory": ((1024, 50_000), None),
    "diffrax": ((1024, 0.05), (64, 0.01)),
    "scipy": ((3, 0.05), (1, 0.005)),
    # the engine comparison: (matched cases, tuning cases, t_final [s])
    "engine": ((1024, 64, 2.0), (16, 4, 0.01)),
}


def _sharded(tree, n: int):
    return jax.device_put(tree, ej.case_sharding(n))


def peak(repeats: int, n: int) -> dict:
    a = np.random.default_rng(0).standard_normal((n, n))
    numpy_s = timed(lambda: a @ a, repeats)["median_s"]
    b = jnp.asarray(a)
    mm = jax.jit(lambda x: x @ x)
    jax_s = timed(lambda: mm(b), repeats)["median_s"]
    return {"n": n, "numpy_gflops": 2 * n ** 3 / numpy_s / 1e9, "jax_gflops": 2 * n ** 3 / jax_s / 1e9}


def elementwise_peak(repeats: int, n: int, steps: int = 2000, depth: int = 8, chains: int = 8) -> dict:
    """GFLOP/s of the closed loop's kind of arithmetic at its best: ``chains``
    independent float64 multiply-add chains of ``depth`` links (independent,
    so that the chain's latency does not hide the throughput), one fused
    loop per step, over n cases sharded like ``run_batch`` (a scan of
    ``steps`` steps).

    The matmul peak needs FMA and register blocking that elementwise code
    cannot use; this is the ceiling of vectorized elementwise float64 code
    with no memory traffic between fusions.
    """
    coeffs = np.linspace(0.5, 0.9, depth * chains).reshape(depth, chains)
    gains = np.ones(chains)
    for row in coeffs:  # each chain maps y to gains * y exactly: rescale so that y stays where it starts
        gains = gains * row + 1.0

    def body(y, _):
        zs = [y] * chains
        for row in coeffs:
            zs = [z * c + y for z, c in zip(zs, row)]
        out = zs[0] * (1.0 / (chains * gains[0]))
        for z, g in zip(zs[1:], gains[1:]):
            out = out + z * (1.0 / (chains * g))
        return out, None

    run = jax.jit(lambda y: jax.lax.scan(body, y, None, length=steps)[0])
    y0 = _sharded(jnp.asarray(np.random.default_rng(0).uniform(1.0, 2.0, n)), n)
    t = timed(lambda: run(y0), repeats)
    flops = n * steps * (2 * depth * chains + 2 * chains - 1)
    return {"n": n, "steps": steps, "depth": depth, "chains": chains, "median_s": t["median_s"],
            "gflops": flops / t["median_s"] / 1e9}


def _cost(fn, *args) -> dict:
    c = jax.jit(fn).lower(*args).compile().cost_analysis()
    c = c[0] if isinstance(c, list) else c
    return {"flops": float(c.get("flops", np.nan)), "transcendentals": float(c.get("transcendentals", np.nan))}


def _case_loop(static, init_trajectory: bool, traced, case):
    """(closed loop, initial state) of one case, as the batch binds it: what the flop counts differentiate."""
    return eji.bind_case(static, init_trajectory, traced, case)


def flop_count(n: int = 64) -> dict:
    """Flops per case of one right-hand side and of one RK4 step (XLA's cost_analysis).

    Counted on a vmapped batch of n cases and divided by n, so that the
    arithmetic on shared numbers (gains, bounds, the model: scalars under
    vmap) is not charged to every case.  cost_analysis counts a loop body
    once, and RK4's four stages are a scan over one traced stage, so a
    case-step costs 4 x rhs + the step's own rest.  The loop state is an
    input: built inside the program, its zeros (xi = 0 at the start) would
    let XLA fold some of the law away.
    """
    cases = ej.sample_cases(jax.random.key(0), n)
    static, init_trajectory, traced = ej.prepare_batch(cases, "arc", solver="rk4", t_final=0.01)
    bound = lambda case: _case_loop(static, init_trajectory, traced, case)  # noqa: E731
    s0 = jax.vmap(lambda case: bound(case)[1])(cases)

    def per_case(fn):
        c = _cost(jax.vmap(lambda case, s: fn(bound(case)[0], s)), cases, s0)
        return {k: v / n for k, v in c.items()}

    rhs = per_case(lambda loop, s: loop.rhs(0.01, s)[0])
    step = per_case(lambda loop, s: loop.step(s, 3)[0])
    per_step = 4 * rhs["flops"] + (step["flops"] - rhs["flops"])
    # the law alone at the cases' starting points, both partial strategies (the same law)
    setup = ej.default_setup()
    point = (cases.x0, jnp.zeros(n), cases.theta_hat0, jax.vmap(setup.ref)(jnp.full(n, 0.01)))
    law = {partials: _cost(jax.vmap(lambda x, xi, th, r, partials=partials: ej.arc_control(
        x, xi, th, r, setup.model, setup.gains, setup.bounds, partials=partials)[0]), *point)["flops"] / n
        for partials in ("sparse", "dense")}
    return {"cases": n, "rhs": rhs, "step_body": step, "flops_per_case_step": per_step, "law": law}


def gradient_flop_count(n: int = 64) -> dict:
    """Flops per case of one RK4 step of the tuning loop, of its jvp and of its vjp (XLA's cost_analysis).

    The step maps (tuning parameters, loop state) to the next state, as in
    ``ej.loss_program``; the jvp carries one tangent of both, the vjp gives
    the cotangents of both.  The stages are unrolled so that cost_analysis,
    which counts a loop body once, sees all of them (the same arithmetic as
    the stage loop).  From them, the flops per case-step of each gradient
    against the primal's: forward mode evaluates the tangent part once per
    parameter; checkpointed reverse mode the step twice (the forward pass and
    the segment's recomputation) and then its vjp.  Time ratios differ from
    flop ratios by each program's flop rate (forward mode's 14 batched
    tangents vectorize better than the primal; reverse mode's residual
    traffic, worse).
    """
    cases = ej.tuning_cases(jax.random.key(1), n)
    program = ej.loss_program(cases, "arc", "primal", solver="rk4", t_final=0.01, stages="unrolled")
    static, init_trajectory, space, traced, base = program.static, program.init_trajectory, program.space, program.traced, program.base
    # the tuned gains per case, differentiated as such: the program decodes them once per run, not per step
    decoded = space.decode(program.unravel(program.flat0), base)
    flats = {name: jnp.broadcast_to(jnp.asarray(getattr(decoded, name)), (n,) + jnp.shape(getattr(decoded, name)))
             for name in space.names}

    def bound(tuned, case):
        return _case_loop(static, init_trajectory, traced._replace(gains=eji.with_fields(base, **tuned)), case)

    s0 = jax.vmap(lambda f, c: bound(f, c)[1])(flats, cases)
    step = jax.vmap(lambda f, s, c: bound(f, c)[0].step(s, 3)[0])
    ones = lambda tree: jax.tree_util.tree_map(jnp.ones_like, tree)  # noqa: E731
    primal = _cost(lambda f, s: step(f, s, cases), flats, s0)["flops"] / n
    tangent = _cost(lambda f, s: jax.jvp(lambda a, b: step(a, b, cases), (f, s), (ones(f), ones(s))), flats, s0)

    def vjp(f, s):
        out, pullback = jax.vjp(lambda a, b: step(a, b, cases), f, s)
        return pullback(ones(out))
    cotangent = _cost(vjp, flats, s0)["flops"] / n
    p = int(program.flat0.shape[0])  # the tuning parameters (gamma counts 3)
    jvp = tangent["flops"] / n
    return {"cases": n, "parameters": p, "step": primal, "jvp": jvp, "vjp": cotangent,
            "jvp_vs_step": jvp / primal, "vjp_vs_step": cotangent / primal,
            "forward_mode_flops_vs_primal": (primal + p * (jvp - primal)) / primal,
            "reverse_mode_flops_vs_primal": (2 * primal + cotangent) / primal}


def _batch_run(controller: str, n_cases: int, t_final: float, stages: str = "auto"):
    """(run, steps): run() -> the metrics of ej.run_batch on n_cases benchmark cases, one chunk."""
    cases = ej.sample_cases(jax.random.key(0), n_cases)
    return (lambda: ej.run_batch(cases, controller, solver="rk4", t_final=t_final, chunk_size=n_cases, stages=stages).metrics,
            round(t_final / 2e-5))


def forward(n_cases: int, t_final: float, repeats: int, flops_per_step: float, peak_gflops: float,
            elementwise_gflops: float, stages: str) -> dict:
    run, steps = _batch_run("arc", n_cases, t_final, stages)
    t = timed(run, repeats)
    rate = n_cases * steps / t["median_s"]
    jax.clear_caches()  # the next first call compiles again, now from the persistent cache
    start = time.perf_counter()
    jax.block_until_ready(run())
    t["compile_cached_s"] = max(time.perf_counter() - start - t["median_s"], 0.0)
    return {"cases": n_cases, "steps": steps, "stages": stages, **t, "case_steps_per_s": rate,
            "gflops": rate * flops_per_step / 1e9, "fraction_of_peak": rate * flops_per_step / 1e9 / peak_gflops,
            "fraction_of_elementwise_peak": rate * flops_per_step / 1e9 / elementwise_gflops}


def law_share(n_cases: int, t_final: float, repeats: int, stages: str, arc_rate: float) -> dict:
    """The same run_batch with the PID baseline (the same plant, RK4, reference, disturbance, metrics
    and guards around a ~10-flop law): what is left of an ARC step is the ARC law and its projection."""
    run, steps = _batch_run("pid", n_cases, t_final, stages)
    t = timed(run, repeats)
    rate = n_cases * steps / t["median_s"]
    return {"cases": n_cases, "steps": steps, "stages": stages, "pid": {**t, "case_steps_per_s": rate},
            "arc_case_steps_per_s": arc_rate, "arc_law_share_of_step": 1.0 - arc_rate / rate}


def scaling(sizes, repeats: int) -> list:
    """Median wall time of run_batch at each (cases, t_final) in sizes."""
    out = []
    for n, t_final in sizes:
        run, steps = _batch_run("arc", n, t_final)
        out.append({"cases": n, "steps": steps, **timed(run, repeats)})
    return out


def _memory(compiled) -> dict:
    m = compiled.memory_analysis()
    if m is None:
        return {}
    return {k: int(getattr(m, k)) for k in ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes")
            if hasattr(m, k)}


def memory_vs_steps(step_counts, n_cases: int = 1024) -> list:
    """Compiled temporary memory of the metric-only batch program for n_cases (no run)."""
    cases = _sharded(ej.sample_cases(jax.random.key(0), n_cases), n_cases)
    out = []
    for steps in step_counts:
        static, init_trajectory, traced = ej.prepare_batch(cases, "arc", solver="rk4", t_final=steps * 2e-5)
        compiled = eji.batch_program.lower(static, init_trajectory, ej.case_sharding(n_cases).mesh, traced, cases).compile()
        out.append({"cases": n_cases, "steps": steps, **_memory(compiled)})
    return out


def gradients(n_cases: int, t_final: float, repeats: int, modes=ej.GRADIENT_MODES) -> dict:
    """The tuning loss (primal) and its gradients as ej.tune runs them, in case-steps/s."""
    cases = _sharded(ej.tuning_cases(jax.random.key(1), n_cases), n_cases)
    programs = {mode: ej.loss_program(cases, "arc", mode, solver="rk4", t_final=t_final) for mode in modes}
    flat = programs["primal"].flat0
    steps = round(t_final / 2e-5)
    out = {"cases": n_cases, "steps": steps, "parameters": int(flat.shape[0])}
    for mode, program in programs.items():
        t = timed(lambda: program(flat, cases), repeats)
        out[mode] = {**t, "case_steps_per_s": n_cases * steps / t["median_s"]}
    for mode in set(modes) - {"primal"}:
        out[mode]["cost_vs_primal"] = out[mode]["median_s"] / out["primal"]["median_s"]
    return out


def gradient_memory(n_cases: int, steps: int) -> dict:
    """Compiled memory of forward- and reverse-mode tuning gradients at n_cases x steps (compiled, not run)."""
    cases = _sharded(ej.tuning_cases(jax.random.key(1), n_cases), n_cases)
    out = {"cases": n_cases, "steps": steps}
    for mode in ("forward", "reverse"):
        program = ej.loss_program(cases, "arc", mode, solver="rk4", t_final=steps * 2e-5)
        out[mode] = _memory(program.lower(program.flat0, cases).compile())
    return out


def peer_diffrax(n_cases: int, t_final: float, repeats: int) -> dict:
    setup = ej.default_setup()
    cases = ej.sample_cases(jax.random.key(2), n_cases)
    steps = round(t_final / setup.dt)
    ours = {}
    for stages in ej.STAGES:
        run_ours = lambda stages=stages: ej.run_batch(cases, "arc", solver="rk4", t_final=t_final, chunk_size=n_cases,  # noqa: E731
                                                      stages=stages).metrics
        t = timed(run_ours, repeats)
        ours[stages] = {**t, "case_steps_per_s": n_cases * steps / t["median_s"]}
    final_e = np.asarray(run_ours().final_e)
    run = peers.diffrax_batch(_sharded(cases, n_cases), setup, t_final)
    theirs = timed(run, repeats)
    err = np.asarray(run())
    best = min(ours, key=lambda k: ours[k]["median_s"])
    return {"cases": n_cases, "steps": steps, "ehs_jax": ours[best], "ehs_jax_stages": best,
            "ehs_jax_by_stages": ours,
            "diffrax": {**theirs, "case_steps_per_s": n_cases * steps / theirs["median_s"]},
            "max_rel_diff_final_e": float(np.nanmax(np.abs(err - final_e) / np.maximum(np.abs(final_e), 1e-300))),
            "ratio_ehs_jax_over_diffrax": theirs["median_s"] / ours[best]["median_s"]}


def peer_scipy(n_cases: int, t_final: float) -> dict:
    setup = ej.default_setup()
    cases = ej.sample_cases(jax.random.key(2), n_cases)
    final_e = np.asarray(ej.run_batch(cases, "arc", solver="rk4", t_final=t_final).metrics.final_e)
    steps = round(t_final / setup.dt)
    out = {"cases": n_cases, "steps_equivalent": steps, "rtol": 1e-8, "atol": 1e-12}
    for method in ("LSODA", "RK45"):
        times, err, nfev = peers.scipy_cases(cases, setup, t_final, method)
        per_case = float(np.median(times))
        out[method] = {"median_s_per_case": per_case, "cases_per_s": 1.0 / per_case,
                       "case_steps_per_s_equivalent": steps / per_case, "rhs_calls_median": float(np.median(nfev)),
                       "max_rel_diff_final_e": float(np.nanmax(np.abs(err - final_e) / np.abs(final_e)))}
    return out


def _batch_row(res, rk4_wall: float | None = None) -> dict:
    """Wall time, steps and the split of a batch's time: lane efficiency, cost per lane right-hand side."""
    m = res.metrics
    total = np.asarray(m.n_steps, np.int64) + np.asarray(m.n_rejected, np.int64)
    row = {"wall_s": res.wall_s, "steps_mean": float(total.mean()), "steps_max": int(total.max()),
           "n_failed": int(np.sum(m.failed)), "lane_efficiency": res.lane_efficiency,
           "summary_counts": {k: res.summary()[k] for k in ("diverged", "max_steps", "runaway", "force_limited")}}
    if rk4_wall is not None:
        row["speedup_vs_rk4"] = rk4_wall / res.wall_s
    return row


# right-hand sides per step: RK4's 4; Tsit5's 6 after FSAL, and one more where a step refines a peak of |u|
_RHS_RK4, _RHS_TSIT5 = 4, 6


def engine(n_matched: int, n_tuning: int, t_final: float, lanes: int = 128, partial=None) -> dict:
    """The default engine (fused steps on refilled lanes) against solver="rk4", dt=2e-5, on the same cases.

    Two batches of n_matched cases x t_final: the matched robustness batch at
    the default gains, and the tuning batch at the campaign's tuned ARC gains,
    each on RK4, the default engine (its stages unrolled at this size) and
    the same with scanned stages;
    and one forward-mode tuning step (the loss and its gradient over n_tuning
    tuning cases, tuned gains).  Per batch: wall times, steps, lane
    efficiency, the cost per lane right-hand side, and the ceiling the step
    counts allow (RK4's right-hand sides over the engine's, at equal cost per
    right-hand side and perfect lanes).  Each timed call follows a call that
    compiled it on the same shapes.  ``partial(out)``, if given, receives the
    report so far after each batch (a long run that is stopped keeps its rows).
    """
    fixed = dict(solver="rk4", dt=2e-5, stages="unrolled")
    tuned = ej.load_gains(Path(__file__).resolve().parents[1] / "results" / "campaign" / "matched" / "arc_gains.json")
    batches = {"matched": (ej.sample_cases(jax.random.key(0), n_matched), None),
               "tuning": (ej.tuning_cases(jax.random.key(11), n_matched), tuned)}
    out = {"t_final": t_final, "cases": n_matched, "lanes_per_device": lanes, "devices": N_DEVICES}
    for name, (cases, gains) in batches.items():
        row = {}
        for engine_name, kw in (("rk4", fixed), ("default", dict(group=ej.Pilot(lanes=lanes))),
                                ("scan", dict(group=ej.Pilot(lanes=lanes), stages="scan"))):
            run = lambda kw=kw: ej.run_batch(cases, "arc", gains=gains, t_final=t_final, chunk_size=n_matched, **kw)  # noqa: E731
            t0 = time.perf_counter()
            run()
            compile_and_run = time.perf_counter() - t0
            res = run()
            row[engine_name] = _batch_row(res, row["rk4"]["wall_s"] if "rk4" in row else None)
            row[engine_name]["first_call_s"] = compile_and_run
        rk4, fused = row["rk4"], row["default"]
        rhs_rk4 = _RHS_RK4 * rk4["steps_mean"]
        rhs_fused = _RHS_TSIT5 * fused["steps_mean"]
        row["ceiling_vs_rk4"] = rhs_rk4 / rhs_fused  # with a lane right-hand side as cheap as RK4's
        lane_iterations = fused["steps_mean"] * n_matched / max(fused["lane_efficiency"] or 1.0, 1e-12)
        row["us_per_lane_rhs"] = {
            "rk4": 1e6 * rk4["wall_s"] * N_DEVICES / (rhs_rk4 * n_matched),
            "default": 1e6 * fused["wall_s"] * N_DEVICES / (_RHS_TSIT5 * lane_iterations)}
        out[name] = row
        if partial is not None:
            partial(out)
        scan = row["scan"]
        print(f"engine, {name}: scanned stages {scan['wall_s']:.1f} s (first call {scan['first_call_s']:.1f} s) "
              f"against the default's {fused['wall_s']:.1f} s (first call {fused['first_call_s']:.1f} s)", flush=True)
        print(f"engine, {name} {n_matched} x {t_final:g} s: rk4 {rk4['wall_s']:.1f} s, default {fused['wall_s']:.1f} s "
              f"({fused['speedup_vs_rk4']:.2f}x; ceiling {row['ceiling_vs_rk4']:.1f}x), steps {fused['steps_mean']:.0f} "
              f"mean, lanes {fused['lane_efficiency']:.2f}, us per lane-RHS {row['us_per_lane_rhs']['default']:.2f} "
              f"(rk4 {row['us_per_lane_rhs']['rk4']:.2f})", flush=True)
    tcases = _sharded(ej.tuning_cases(jax.random.key(11), n_tuning), n_tuning)
    out["tuning_step"] = {"cases": n_tuning, "t_final": t_final}
    row = {}
    for name, kw in (("rk4", dict(fixed, stages="scan")), ("default", {})):
        program = ej.loss_program(tcases, "arc", "forward", gains=tuned, t_final=t_final, **kw)
        t = timed(lambda: program(program.flat0, tcases), 1)
        row[name] = {"median_s": t["median_s"], "compile_s": t["compile_s"]}
    row["speedup_default_vs_rk4"] = row["rk4"]["median_s"] / row["default"]["median_s"]
    out["tuning_step"]["forward"] = row
    print(f"engine, tuning step forward ({n_tuning} cases): rk4 {row['rk4']['median_s']:.1f} s, default "
          f"{row['default']['median_s']:.1f} s ({row['speedup_default_vs_rk4']:.2f}x)", flush=True)
    return out


def all_finite(tree):
    """The report with NaN/inf as null (strict JSON), e.g. a cost XLA does not report."""
    if isinstance(tree, dict):
        return {k: all_finite(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [all_finite(v) for v in tree]
    if isinstance(tree, float) and not np.isfinite(tree):
        return None
    return tree


def _print_table(r: dict) -> None:
    f = r["forward"]
    rows = [(f"ehs_jax run_batch (ARC, {f['stages']})", f"{f['cases']} x {f['steps']}", f["case_steps_per_s"], 1.0)]
    d = r["peers"]["diffrax"]
    rows.append((f"ehs_jax run_batch, peer sizes ({d['ehs_jax_stages']})", f"{d['cases']} x {d['steps']}",
                 d["ehs_jax"]["case_steps_per_s"], 1.0))
    rows.append(("diffrax diffeqsolve RK4 + vmap", f"{d['cases']} x {d['steps']}", d["diffrax"]["case_steps_per_s"],
                 d["diffrax"]["case_steps_per_s"] / d["ehs_jax"]["case_steps_per_s"]))
    s = r["peers"]["scipy"]
    for method in ("LSODA", "RK45"):
        rows.append((f"SciPy solve_ivp {method} (per case)", f"{s['cases']} x {s['steps_equivalent']}",
                     s[method]["case_steps_per_s_equivalent"],
                     s[method]["case_steps_per_s_equivalent"] / d["ehs_jax"]["case_steps_per_s"]))
    print(f"\n{'':40s} {'cases x steps':>14s} {'case-steps/s':>13s} {'vs ehs_jax':>10s}")
    for name, size, rate, ratio in rows:
        print(f"{name:40s} {size:>14s} {rate:13.3g} {ratio:10.3g}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("results/benchmark"))
    ap.add_argument("--engine-only", action="store_true",
                    help="only the default engine against rk4 (written to OUT/engine.json)")
    ap.add_argument("--engine-cases", type=int, default=None, help="matched cases of the engine comparison")
    args = ap.parse_args()
    q = int(args.quick)
    size = {k: v[q] for k, v in SIZES.items()}
    if args.engine_cases is not None:
        size["engine"] = (args.engine_cases,) + size["engine"][1:]
    if args.engine_only:
        report = {"machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                              "devices": N_DEVICES, "jax": jax.__version__}, "quick": args.quick}

        def write(rows, complete=False):
            write_json_atomic(args.out / "engine.json", all_finite({**report, "engine": rows, "complete": complete}))

        write(engine(*size["engine"], partial=write), complete=True)
        print(f"wrote {args.out / 'engine.json'}")
        return
    report = {"machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                          "devices": N_DEVICES, "jax": jax.__version__, "numpy": np.__version__},
              "quick": args.quick, "repeats": args.repeats, "dtype": "float64", "dt": 2e-5}
    report["peak"] = pk = peak(args.repeats, 512 if q else 2048)
    peak_gflops = max(pk["numpy_gflops"], pk["jax_gflops"])
    print(f"peak float64 matmul: NumPy {pk['numpy_gflops']:.1f}, JAX {pk['jax_gflops']:.1f} GFLOP/s")
    pk["elementwise"] = ew = elementwise_peak(args.repeats, 4096, 200 if q else 2000)
    print(f"elementwise float64 multiply-add chains ({ew['n']} cases, sharded): {ew['gflops']:.1f} GFLOP/s")
    report["flops"] = fl = flop_count()
    print(f"flops: rhs {fl['rhs']['flops']:.0f}, case-step {fl['flops_per_case_step']:.0f}, "
          f"the law {fl['law']['sparse']:.0f} ({fl['law']['dense']:.0f} with dense partials)")
    report["forward_by_stages"] = {}
    for stages in ej.STAGES:
        report["forward_by_stages"][stages] = f = forward(*size["forward"], args.repeats, fl["flops_per_case_step"],
                                                          peak_gflops, ew["gflops"], stages)
        print(f"forward ARC {f['cases']} cases x {f['steps']} steps, {stages} RK4 stages: "
              f"{f['case_steps_per_s']:.3g} case-steps/s, {f['gflops']:.1f} GFLOP/s = "
              f"{100 * f['fraction_of_peak']:.1f} % of the matmul peak, "
              f"{100 * f['fraction_of_elementwise_peak']:.0f} % of the elementwise one (compile {f['compile_s']:.1f} s, "
              f"{f['compile_cached_s']:.1f} s from the disk cache)")
    # the headline: the faster layout (what run_batch's "auto" picks for long runs)
    report["forward"] = max(report["forward_by_stages"].values(), key=lambda r: r["case_steps_per_s"])
    report["law_share"] = ls = law_share(*size["forward"], args.repeats, report["forward"]["stages"],
                                         report["forward"]["case_steps_per_s"])
    print(f"the same loop with the PID law: {ls['pid']['case_steps_per_s']:.3g} case-steps/s, so the ARC law and "
          f"its projection are {100 * ls['arc_law_share_of_step']:.0f} % of an ARC step")
    ns, t_cases = size["cases_scaling"]
    n_steps, horizons = size["steps_scaling"]
    report["scaling"] = {"cases": scaling([(n, t_cases) for n in ns], args.repeats),
                         "steps": scaling([(n_steps, t) for t in horizons], args.repeats),
                         "memory_vs_steps": memory_vs_steps(size["memory_steps"])}
    for row in report["scaling"]["cases"] + report["scaling"]["steps"]:
        print(f"  {row['cases']:5d} cases x {row['steps']:6d} steps: {row['median_s']:.3f} s")
    for row in report["scaling"]["memory_vs_steps"]:
        print(f"  memory {row['cases']} cases x {row['steps']} steps: temp {row.get('temp_size_in_bytes', 0) / 2**20:.1f} MiB")
    grad_sizes, grad_horizon = size["gradients"]
    report["gradient_flops"] = gf = gradient_flop_count()
    print(f"flops per case of the tuning step: {gf['step']:.0f}, its jvp {gf['jvp']:.0f} ({gf['jvp_vs_step']:.1f}x), "
          f"its vjp {gf['vjp']:.0f} ({gf['vjp_vs_step']:.1f}x); so per case-step forward mode does "
          f"{gf['forward_mode_flops_vs_primal']:.0f}x, reverse mode {gf['reverse_mode_flops_vs_primal']:.1f}x "
          f"the primal's flops")
    report["gradients"] = [gradients(n, grad_horizon, args.repeats) for n in grad_sizes]
    if size["gradients_reverse"]:
        report["gradients"].append(gradients(*size["gradients_reverse"], args.repeats, ("primal", "reverse")))
    for g in report["gradients"]:
        for mode in (m for m in ej.GRADIENT_MODES if m in g):
            extra = f", {g[mode]['cost_vs_primal']:.1f}x primal" if mode != "primal" else ""
            print(f"tuning loss {mode:8s} {g['cases']} cases ({g['parameters']} parameters): "
                  f"{g[mode]['case_steps_per_s']:.3g} case-steps/s{extra} (compile {g[mode]['compile_s']:.1f} s)")
    if size["gradient_memory"]:
        report["gradient_memory"] = gm = gradient_memory(*size["gradient_memory"])
        for mode in ("forward", "reverse"):
            print(f"gradient memory {gm['cases']} x {gm['steps']} {mode}: "
                  f"temp {gm[mode].get('temp_size_in_bytes', 0) / 2**30:.2f} GiB")
    report["engine"] = engine(*size["engine"])
    report["peers"] = {"diffrax": peer_diffrax(*size["diffrax"], args.repeats), "scipy": peer_scipy(*size["scipy"]),
                       "numpy_rk4": "left out: the law's partials come from JAX autodiff; a NumPy peer would need "
                                    "them derived by hand (a second implementation of the law)"}
    _print_table(report)
    write_json_atomic(args.out / "benchmark.json", all_finite(report))
    print(f"wrote {args.out / 'benchmark.json'}")


if __name__ == "__main__":
    main()
