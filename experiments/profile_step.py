"""Where a batched closed-loop step spends its time, by source function.

    python experiments/profile_step.py [--cases 2048] [--steps 200] [--stages unrolled]
                                       [--program forward|gradient-forward|gradient-reverse] [--out results/profile]

Compiles ``run_batch``'s program for ARC on ``--cases`` sampled cases (or,
with ``--program gradient-*``, the tuning loss's gradient over its 14
parameters by forward or checkpointed reverse mode, as ``ej.tune`` runs it),
runs it once under ``jax.profiler`` and reads back the device time of every
XLA fusion (``jax.profiler.ProfileData``).  A fusion's time is split over the
ehs_jax source functions of the operations inside it, in proportion to
their count (the HLO keeps each operation's Python stack), so the table
answers "how much of a step is the law, the plant, the disturbance, the
RK4 combination, the metrics".  Writes OUT/profile.json
(OUT/profile_<program>.json for the gradients) and prints the table.

Shares, not absolute times: the profiler adds a fixed cost per fusion
launch, which inflates the small fusions (the traced run's time is in the
JSON next to the untraced one; where tracing multiplies the run time, as
for the reverse-mode gradient at a few hundred cases, the program is
launch-bound and the shares say more about fusion counts than arithmetic).
Operations traced inside a custom-JVP function keep only their innermost
stack frame, so a helper called there (``fastmath._polyval``, the Horner
evaluator of the projection's profile) is charged itself, not its caller.
A development tool: timing lives in experiments, never in the tests.
"""

from __future__ import annotations

import argparse
import collections
import glob
import re
import tempfile
import time
from pathlib import Path

import ehs_jax as ej

ej.use_host_devices()
ej.enable_x64()

import jax  # noqa: E402
from jax.profiler import ProfileData  # noqa: E402

import ehs_jax.internal as eji  # noqa: E402
from ehs_jax.io import write_json_atomic  # noqa: E402

_PACKAGE = str(Path(ej.__file__).resolve().parent)
_SKIP_OPS = {"parameter", "constant", "bitcast", "broadcast", "get-tuple-element", "tuple", "slice"}


def _tables(hlo: str) -> dict:
    """stack_frame_id -> "module.function" of the innermost ehs_jax frame (or "other")."""
    sections, current = collections.defaultdict(dict), None
    for line in hlo.splitlines():
        row = re.match(r"^(\d+) (.*)$", line) if current else None
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            current = line
        elif row:
            sections[current][int(row.group(1))] = row.group(2)
        else:
            current = None  # a table is its header's run of numbered rows
    files = {k: v.strip('"') for k, v in sections["FileNames"].items()}
    funcs = {k: v.strip('"') for k, v in sections["FunctionNames"].items()}

    def field(text, name):
        return int(re.search(name + r"=(\d+)", text).group(1))

    locs = {k: (files[field(v, "file_name_id")], funcs[field(v, "function_name_id")])
            for k, v in sections["FileLocations"].items()}
    frames = {k: (field(v, "file_location_id"), field(v, "parent_frame_id"))
              for k, v in sections["StackFrames"].items()}

    def owner(frame: int) -> str:
        seen = set()
        while frame in frames and frame not in seen:
            seen.add(frame)
            loc, parent = frames[frame]
            path, fn = locs[loc]
            if path.startswith(_PACKAGE):
                return f"{Path(path).stem}.{fn}"
            frame = parent
        return "other"

    return {k: owner(k) for k in frames}


def _fusion_sources(hlo: str, owner: dict) -> dict:
    """fusion instruction name -> Counter of source owners of its operations."""
    comps, name = {}, None
    for line in hlo.splitlines():
        m = re.match(r"^%(\S+) \(", line)
        if m:
            name, comps[m.group(1)] = m.group(1), collections.Counter()
        elif line.startswith("}"):
            name = None
        elif name:
            op = re.search(r"=\s*\S+\s+([a-z\-]+)\(", line)
            frame = re.search(r"stack_frame_id=(\d+)", line)
            if op and frame and op.group(1) not in _SKIP_OPS:
                comps[name][owner.get(int(frame.group(1)), "other")] += 1
    out = {}
    for line in hlo.splitlines():
        m = re.search(r"%(\S+) = .* fusion\(.*calls=%([^,\s]+)", line)
        if m:
            out[m.group(1)] = comps.get(m.group(2), collections.Counter())
    return out


def _device_times(trace_dir: str) -> collections.Counter:
    """Summed device time [s] per event name on the XLA compute threads."""
    path = glob.glob(trace_dir + "/**/*.xplane.pb", recursive=True)[-1]
    times = collections.Counter()
    for plane in ProfileData.from_file(path).planes:
        for line in plane.lines:
            if "XLAEigen" in line.name:
                for ev in line.events:
                    times[ev.name] += ev.duration_ns * 1e-9
    return times


PROGRAMS = ("forward", "gradient-forward", "gradient-reverse")


def _program(name: str, n_cases: int, steps: int, stages: str):
    """(compiled program, its dynamic arguments)."""
    t_final = steps * 2e-5
    if name == "forward":
        cases = jax.device_put(ej.sample_cases(jax.random.key(0), n_cases), ej.case_sharding(n_cases))
        static, init_trajectory, traced = ej.prepare_batch(cases, "arc", solver="rk4", t_final=t_final, stages=stages)
        return eji.batch_program.lower(static, init_trajectory, ej.case_sharding(n_cases).mesh, traced, cases).compile(), (traced, cases)
    cases = jax.device_put(ej.tuning_cases(jax.random.key(1), n_cases), ej.case_sharding(n_cases))
    program = ej.loss_program(cases, "arc", name.split("-")[1], solver="rk4", t_final=t_final, stages=stages)
    # the compiled program takes the traced arguments only: the loop inputs, the base gains, flat, cases
    return program.lower(program.flat0, cases).compile(), (program.traced, program.base, program.flat0, cases)


def profile(n_cases: int, steps: int, stages: str | None = None, program: str = "forward") -> dict:
    stages = stages or ("unrolled" if program == "forward" else "scan")
    compiled, args = _program(program, n_cases, steps, stages)
    hlo = compiled.as_text()
    jax.block_until_ready(compiled(*args))
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    untraced = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as trace_dir:
        jax.profiler.start_trace(trace_dir)
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        traced = time.perf_counter() - start
        jax.profiler.stop_trace()
        times = _device_times(trace_dir)
    sources = _fusion_sources(hlo, _tables(hlo))
    by_source, unattributed = collections.Counter(), 0.0
    for name, seconds in times.items():
        ops = sources.get(name)
        if ops is None:
            continue  # loops, the executor: they contain the fusions
        total = sum(ops.values())
        if not total:
            unattributed += seconds
            continue
        for src, count in ops.items():
            by_source[src] += seconds * count / total
    fused = sum(by_source.values()) + unattributed
    by_module = collections.Counter()
    for src, seconds in by_source.items():
        by_module[src.split(".")[0]] += seconds
    share = lambda c: {k: v / fused for k, v in c.most_common()}  # noqa: E731
    return {"program": program, "cases": n_cases, "steps": steps, "stages": stages,
            "devices": len(jax.devices()),
            "untraced_s": untraced, "traced_s": traced, "fusions": len(sources),
            "fusion_time_s": fused, "unattributed_share": unattributed / fused,
            "by_module": share(by_module), "by_function": share(by_source)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=2048)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--stages", choices=ej.STAGES, default=None,
                    help="RK4 stage layout (default: unrolled for forward; scan, what ej.tune runs, for gradients)")
    ap.add_argument("--program", choices=PROGRAMS, default="forward")
    ap.add_argument("--out", default="results/profile")
    args = ap.parse_args(argv)
    report = profile(args.cases, args.steps, args.stages, args.program)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / ("profile.json" if args.program == "forward" else f"profile_{args.program}.json")
    write_json_atomic(path, report)
    print(f"{args.program}, {args.cases} cases x {args.steps} steps ({args.stages}): {report['fusions']} fusions, "
          f"untraced {report['untraced_s']:.3f} s, traced {report['traced_s']:.3f} s")
    print("share of fusion time by module:")
    for k, v in report["by_module"].items():
        print(f"  {100 * v:5.1f} %  {k}")
    print("top functions:")
    for k, v in list(report["by_function"].items())[:15]:
        print(f"  {100 * v:5.1f} %  {k}")
    print(f"wrote {path}")
    return report


if __name__ == "__main__":
    main()
