"""A small job for tests/test_distributed.py, run in one process or across several.

    python tests/distributed_worker.py --out OUT.json [--die-before-gather]
        [--coordinator 127.0.0.1:PORT --num-processes N --process-id I]

Runs, on every process: ``run_batch`` of PID on 6 cases (on RK4 and on the
default engine), two ``tune`` steps of PID (forward mode) and a
one-iteration worst-case search.  Process 0 writes what each returned to OUT.json.
``--die-before-gather``: process 1 exits (code 3) right before its first
batch, to test what its peers see.
"""

import argparse
import json
import os
import sys

import ehs_jax as ej

ap = argparse.ArgumentParser()
ap.add_argument("--out", required=True)
ap.add_argument("--die-before-gather", action="store_true")
ej.distributed.add_arguments(ap)
args = ap.parse_args()
if not ej.distributed.from_arguments(args, sys.argv):
    sys.exit(0)
ej.enable_x64()

import jax  # noqa: E402
import numpy as np  # noqa: E402

where = ej.distributed.processes()
if args.die_before_gather and where.index == 1:
    os._exit(3)
T, SETTLE = 0.02, 0.01
cases = ej.sample_cases(jax.random.key(3), 6)
out = {"processes": list(where)}
# PID on RK4 and on the default engine: its programs compile in seconds, and the plumbing across processes is
# the controller's; the ARC law on a 2-device mesh is test_batch's sharded test
for name, controller, kw in (("rk4", "pid", dict(solver="rk4", dt=2e-5)), ("adaptive", "pid", {})):
    # chunks of 4 over 2 devices: 6 cases make a padded second chunk, and the Pilot reorders them
    res = ej.run_batch(cases, controller, t_final=T, t_settle=SETTLE, chunk_size=4, group=ej.Pilot(chunk_size=4),
                       **kw)
    out[name] = {f: np.asarray(getattr(res.metrics, f)).tolist() for f in ("rms_e", "max_u", "status", "n_steps")}
    out[name]["order"] = None if res.order is None else res.order.tolist()
result = ej.tune(jax.random.key(5), "pid", n_steps=2, batch_size=4, t_final=T, t_settle=SETTLE, gradient="forward",
                 progress=False)
out["tune"] = {"loss": result.loss.tolist(), "gains": ej.gains_to_dict(result.gains)}
found = ej.worst_case_search(jax.random.key(7), "pid", t_final=T, t_settle=SETTLE, n_starts=4, n_iters=1)
out["worst_case"] = {"history": np.asarray(found.history).tolist(), "q": np.asarray(found.q).tolist()}
if ej.distributed.is_main():
    with open(args.out, "w") as f:
        json.dump(out, f)
