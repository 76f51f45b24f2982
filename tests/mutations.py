"""Mutation checks: each deliberate error in the law must make at least one test fail.

    python tests/mutations.py            # every mutation, in parallel worker processes
    python tests/mutations.py --list     # what each mutation changes
    python tests/mutations.py --only xi_term_dropped

Each mutation is a one-line source edit of one function of :mod:`ehs_jax.controllers._arc`.
A worker process imports the package, re-executes that function's edited
source in its module (so every caller in the module sees it), and runs the law's
test files with pytest.  The script first runs the same tests unmutated (they
must pass), then every mutation (some test must fail), and prints which tests
caught each one.  Exit status 0 when the baseline passes and every mutation is
caught.  CI runs it (.ci/run).
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

HERE = Path(__file__).resolve().parent
# the law's own tests: the autodiff identities of Lemma 3 and the symbolic oracle
TESTS = ("test_arc_law.py", "test_symbolic_oracle.py")


class Mutation(NamedTuple):
    module: str
    function: str
    old: str   # must occur exactly once in the function's source
    new: str
    what: str


MUTATIONS = {
    "theta_contraction_sign": Mutation(
        "ehs_jax.controllers._arc", "_step2", "- alpha3e - adapt2) / thp[2]", "- alpha3e + adapt2) / thp[2]",
        "(28): the sign of the d alpha2/d theta_hat . Gamma tau3 contraction flipped"),
    "xi_term_dropped": Mutation(
        "ehs_jax.controllers._arc", "_calculable_flow_nonzero", "_XI: P.x[0] - P.r[0]}", "}",
        "(23), (38): the d alpha/d xi . e1 term dropped from the calculable flow"),
    "x4_factor_dropped": Mutation(
        "ehs_jax.controllers._arc", "_step3", "jax.grad(load_flow)(x3, x4, p, min_drop)",
        "jax.grad(load_flow_gain)(x3, x4, p, min_drop)",
        "(36), (41): dg3/dx3 in place of dQ_L/dx3 = x4 dg3/dx3"),
    "phi4c_takes_x_v": Mutation(
        "ehs_jax.controllers._arc", "_step3", "(dQL_dx3 - D3.d_x3) * (f3 + QL)", "(dQL_dx3 - D3.d_x3) * (f3 + x4)",
        "(41): phi4c with x_v in place of Q_L"),
    "theta1M_is_theta1min": Mutation(
        "ehs_jax.controllers._arc", "_step1", "h2 = (thM[0] ** 2 *", "h2 = (bounds.theta_min[0] ** 2 *",
        "(15): theta1min in place of theta1M in h2"),
    "projection_is_clip": Mutation(
        "ehs_jax.controllers._arc", "_project",
        "smooth_projection(th, bounds.theta_min[i], bounds.theta_max[i], bounds.eps_theta[i])",
        "jnp.clip(th, bounds.theta_min[i], bounds.theta_max[i])",
        "Property 1: the smooth projection replaced by a clip to Omega_theta"),
}


def _edited(name: str):
    """(module, edited source of the function); ValueError if the edit does not apply exactly once."""
    m = MUTATIONS[name]
    module = importlib.import_module(m.module)
    source = textwrap.dedent(inspect.getsource(getattr(module, m.function)))
    if source.count(m.old) != 1:
        raise ValueError(f"mutation {name}: {m.old!r} occurs {source.count(m.old)} times in "
                         f"{m.module}.{m.function}; the mutation no longer matches the code")
    return module, source.replace(m.old, m.new)


def apply(name: str) -> None:
    """Edit one function's source in its (imported) module (every caller in the module sees it)."""
    module, source = _edited(name)
    exec(compile(source, f"<mutation {name}>", "exec"), module.__dict__)


def _run(name: str | None, report: Path) -> dict:
    """One worker: pytest over TESTS with mutation ``name`` applied (None: the baseline)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name or "", "--junit", str(report)]
    proc = subprocess.run(cmd, cwd=HERE.parent, capture_output=True, text=True,
                          env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
    failed, total = [], 0
    if report.exists():
        for case in ET.parse(report).getroot().iter("testcase"):
            total += 1
            if case.find("failure") is not None or case.find("error") is not None:
                failed.append(f"{case.get('classname', '').rsplit('.', 1)[-1]}::{case.get('name')}")
    return {"returncode": proc.returncode, "failed": failed, "total": total,
            "tail": "" if proc.returncode in (0, 1) else proc.stdout[-2000:] + proc.stderr[-2000:]}


def _worker(name: str, junit: str) -> int:
    import pytest

    if name:
        apply(name)
    args = [str(HERE / t) for t in TESTS] + ["-q", "-n0", "-p", "no:cacheprovider", f"--junitxml={junit}",
                                            "-o", "addopts="]
    return pytest.main(args)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--list", action="store_true", help="print the mutations and exit")
    ap.add_argument("--only", nargs="*", choices=sorted(MUTATIONS), help="run these mutations only")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes at once (default 2)")
    ap.add_argument("--out", type=Path, help="also write the report as JSON here")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--junit", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        return _worker(args.worker, args.junit)
    if args.list:
        for name, m in MUTATIONS.items():
            print(f"{name:24s} {m.module}.{m.function}: {m.what}\n{'':24s}   {m.old!r} -> {m.new!r}")
        return 0
    names = args.only or list(MUTATIONS)
    try:  # fail fast if the code moved under a mutation
        for name in names:
            _edited(name)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(args.jobs) as pool:
        jobs = {name: pool.submit(_run, name or None, Path(tmp) / f"{name or 'baseline'}.xml")
                for name in [""] + names}
        results = {name or "baseline": job.result() for name, job in jobs.items()}
    base = results.pop("baseline")
    ok = base["returncode"] == 0 and base["total"] > 0
    print(f"baseline: {base['total']} tests, {len(base['failed'])} failed" + ("" if ok else "  <-- must pass"))
    if base["tail"]:
        print(base["tail"])
    for name in names:
        r = results[name]
        caught = bool(r["failed"])
        ok &= caught
        print(f"{name:24s} {'caught' if caught else 'SURVIVED':8s} {len(r['failed'])}/{r['total']} tests failed"
              + "".join(f"\n{'':26s}{t}" for t in r["failed"]))
        if r["tail"]:
            print(r["tail"])
    if args.out:
        report = {"tests": list(TESTS), "baseline": base,
                  "mutations": {n: {**results[n], "what": MUTATIONS[n].what} for n in names}, "all_caught": ok}
        args.out.write_text(json.dumps(report, indent=1))
    print("every mutation caught" if ok else "NOT every mutation caught, or the baseline failed")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
