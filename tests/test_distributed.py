"""Runs across processes, for real: 2 local processes of 1 CPU device each, on 127.0.0.1 only.

The same job (tests/distributed_worker.py) runs once in one process and once
across two; the multi-process run must give every case's metrics in the
cases' order, the same tuned gains and the same worst case, to round-off.
A case put back in the wrong place, a process's share run twice, or a
gradient summed over one process only is off by O(1).
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ehs_jax as ej

WORKER = str(Path(__file__).with_name("distributed_worker.py"))
TIMEOUT_S = 480  # every wait is bounded


def _env(devices: int = 1) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(one process's output, two processes' output) of the worker job."""
    tmp = tmp_path_factory.mktemp("distributed")
    one, two = tmp / "one.json", tmp / "two.json"
    out = subprocess.run([sys.executable, WORKER, "--out", str(one)], env=_env(), capture_output=True, text=True,
                         timeout=TIMEOUT_S)
    assert out.returncode == 0, out.stderr[-3000:]
    code = (f"import ehs_jax as ej; ej.distributed.launch_local([{WORKER!r}, '--out', {str(two)!r}], "
            f"num_processes=2, timeout_s={TIMEOUT_S - 30})")
    out = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=TIMEOUT_S)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(one.read_text()), json.loads(two.read_text())


def test_run_batch_across_two_processes_returns_every_case_in_order(runs):
    one, two = runs
    assert one["processes"] == [0, 1, 1, 1] and two["processes"] == [0, 2, 1, 2]  # index, count, local, global
    for engine in ("rk4", "adaptive"):
        a, b = one[engine], two[engine]
        assert a["status"] == b["status"] and a["order"] == b["order"]
        ok = np.asarray(a["status"]) == 0
        assert ok.sum() >= 4  # the comparison has cases to compare
        # fixed steps: the same arithmetic per lane (measured: equal, max_u to 2e-16); the adaptive runs'
        # step sequences may part where round-off flips an acceptance (docs/engine.md)
        rtol = 1e-13 if engine == "rk4" else 1e-7
        for field in ("rms_e", "max_u"):
            np.testing.assert_allclose(np.asarray(b[field])[ok], np.asarray(a[field])[ok], rtol=rtol,
                                       err_msg=f"{engine} {field}")
    assert one["rk4"]["n_steps"] == two["rk4"]["n_steps"]


def test_tuning_steps_across_two_processes_give_the_single_process_gains(runs):
    one, two = runs
    np.testing.assert_allclose(two["tune"]["loss"], one["tune"]["loss"], rtol=1e-12)
    for name, value in one["tune"]["gains"].items():
        assert two["tune"]["gains"][name] == pytest.approx(value, rel=1e-12), name
    assert one["tune"]["gains"] != ej.gains_to_dict(ej.PIDGains())  # the steps moved the gains


def test_worst_case_search_across_two_processes_equals_one_process(runs):
    one, two = runs
    np.testing.assert_allclose(two["worst_case"]["history"], one["worst_case"]["history"], rtol=1e-12)
    np.testing.assert_allclose(two["worst_case"]["q"], one["worst_case"]["q"], rtol=1e-12)


def test_a_dead_worker_stops_its_peer_with_a_clear_error(tmp_path):
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, WORKER, "--out", str(tmp_path / "x.json"), "--die-before-gather",
                               "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
                              env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    outputs = [p.communicate(timeout=TIMEOUT_S) for p in procs]  # raises TimeoutExpired on a hang
    assert procs[1].returncode == 3
    assert procs[0].returncode != 0
    stderr = outputs[0][1]
    assert "another process died" in stderr or "another task died" in stderr, stderr[-3000:]
    # the launcher stops the survivors at once and says which worker failed
    code = (f"import ehs_jax as ej; ej.distributed.launch_local([{WORKER!r}, '--out', {str(tmp_path / 'y.json')!r}, "
            f"'--die-before-gather'], num_processes=2, timeout_s={TIMEOUT_S - 30})")
    out = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=TIMEOUT_S)
    assert out.returncode != 0 and "worker process 1 of 2 exited with code 3" in out.stderr, out.stderr[-3000:]


def test_bad_launch_arguments_are_refused_before_anything_starts():
    with pytest.raises(ValueError, match="process_id must be an int in"):
        ej.distributed.initialize(coordinator="127.0.0.1:1234", num_processes=2, process_id=2)
    with pytest.raises(ValueError, match="together"):
        ej.distributed.initialize(coordinator="127.0.0.1:1234")
    with pytest.raises(ValueError, match="HOST:PORT"):
        ej.distributed.initialize(coordinator="127.0.0.1", num_processes=2, process_id=1)
    with pytest.raises(ValueError, match="num_processes must be"):
        ej.distributed.launch_local([WORKER], num_processes=0)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ValueError, match="already in use"):
            ej.distributed.initialize(coordinator=f"127.0.0.1:{port}", num_processes=2, process_id=0)
        with pytest.raises(ValueError, match="already in use"):
            ej.distributed.launch_local([WORKER], num_processes=2, port=port)
    import jax

    jax.numpy.zeros(1).block_until_ready()  # this test process's JAX backend is running
    with pytest.raises(ValueError, match="already started"):
        ej.distributed.initialize(coordinator=f"127.0.0.1:{_free_port()}", num_processes=1, process_id=0)
    import argparse

    ap = argparse.ArgumentParser()
    ej.distributed.add_arguments(ap)
    with pytest.raises(ValueError, match="cluster"):
        ej.distributed.from_arguments(ap.parse_args(["--coordinator", "auto", "--process-id", "1"]), [WORKER])
    with pytest.raises(ValueError, match="go together"):
        ej.distributed.from_arguments(ap.parse_args(["--process-id", "1"]), [WORKER])
