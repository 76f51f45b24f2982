"""Runs across processes: JAX's multi-process runtime, on one machine or a cluster.

A study outgrows one process when it outgrows one machine's cores.  JAX's
multi-controller runtime runs the same program in every process; after
:func:`initialize`, ``jax.devices()`` lists every process's devices, and
every batch program of the library splits its cases over all of them
(:mod:`ehs_jax.devices`).  The user-facing calls do not change:

- :func:`~ehs_jax.run_batch` returns the metrics of all n cases, in the
  cases' order, on every process;
- :func:`~ehs_jax.tune` and :func:`~ehs_jax.loss_program` compute the batch
  loss and its gradient over every process's cases, and every process holds
  the same gains after every step; checkpoints are written by process 0;
- :func:`~ehs_jax.worst_case_search` splits its starts the same way.

Every process must make the same calls with the same arguments (the same
keys, so the same cases): that is JAX's multi-controller contract.  On CPUs
the collectives are gloo's, over TCP.

:func:`launch_local` starts N worker processes of a script on 127.0.0.1,
which is what ``--num-processes N`` of ``experiments/robustness.py`` and
``experiments/tune.py`` does; :func:`add_arguments` and :func:`from_arguments`
give any script the same options.  On a cluster, run one process per host
with ``--coordinator HOST:PORT --num-processes N --process-id I``, or
``--coordinator auto`` under SLURM or Open MPI (JAX's cluster detection).
"""

from __future__ import annotations

import argparse
import errno
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from typing import NamedTuple

__all__ = ["initialize", "launch_local", "add_arguments", "from_arguments", "is_main", "processes", "Processes"]


class Processes(NamedTuple):
    """Where this process stands: ``index`` of ``count`` processes, with ``local_devices`` of ``devices`` in all."""

    index: int
    count: int
    local_devices: int
    devices: int


def processes() -> Processes:
    """This process's :class:`Processes` (one process: index 0 of 1)."""
    import jax

    return Processes(jax.process_index(), jax.process_count(), jax.local_device_count(), jax.device_count())


def is_main() -> bool:
    """True on process 0 (and in a single-process run): the process that writes results and shows progress."""
    import jax

    return jax.process_index() == 0


def _address(coordinator: str) -> tuple[str, int]:
    found = re.fullmatch(r"\[?([^\[\]]+?)\]?:(\d+)", coordinator or "")
    if not found or not 0 < int(found.group(2)) < 65536:
        raise ValueError(f"coordinator must be 'HOST:PORT' with a port in 1..65535, got {coordinator!r}")
    return found.group(1), int(found.group(2))


def _check_port_free(host: str, port: int) -> None:
    """Process 0 binds the coordinator's port: say so plainly if something else holds it."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as e:
            # only a port in use is ours to report; an address that is not this host's is JAX's to resolve
            if e.errno == errno.EADDRINUSE:
                raise ValueError(f"the coordinator port {host}:{port} is already in use on process 0: pick a free "
                                 "port") from None


def initialize(*, coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               timeout_s: int = 120, heartbeat_s: int = 30) -> Processes:
    """Join the multi-process runtime (``jax.distributed.initialize``), before any JAX computation.

    Args:
      coordinator: "HOST:PORT" of process 0's coordinator, or None with
        num_processes and process_id None too: JAX's cluster detection
        (SLURM, Open MPI, ...).
      num_processes: the number of processes, >= 1.
      process_id: this process's index, in [0, num_processes).
      timeout_s: how long to wait for every process to join [s].
      heartbeat_s: a process silent this long counts as dead, and the others
        stop with an error [s].
    Returns:
      :class:`Processes`.
    Raises:
      ValueError: a partial or out-of-range configuration, a malformed or
        busy coordinator port, or a JAX backend already started.
    """
    import jax
    import jax._src.xla_bridge as xb

    given = (coordinator is not None, num_processes is not None, process_id is not None)
    if any(given) and not all(given):
        raise ValueError("give coordinator, num_processes and process_id together, or none of them (cluster "
                         "detection)")
    for name, value in (("timeout_s", timeout_s), ("heartbeat_s", heartbeat_s)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int [s], got {value!r}")
    if all(given):
        host, port = _address(coordinator)
        if not isinstance(num_processes, int) or num_processes < 1:
            raise ValueError(f"num_processes must be a positive int, got {num_processes!r}")
        if not isinstance(process_id, int) or not 0 <= process_id < num_processes:
            raise ValueError(f"process_id must be an int in [0, {num_processes}), got {process_id!r}")
        if process_id == 0:
            _check_port_free(host, port)
    if xb.backends_are_initialized():
        raise ValueError("JAX's backend has already started: call ehs_jax.distributed.initialize before the first "
                         "JAX computation")
    # CPU collectives (the gather of the metrics, the reduction of a loss) go over gloo; accelerators keep theirs
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kw = dict(initialization_timeout=timeout_s, heartbeat_timeout_seconds=heartbeat_s)
    if all(given):
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, **kw)
    else:
        jax.distributed.initialize(**kw)
    return processes()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--num-processes``, ``--coordinator``, ``--process-id`` and ``--devices-per-process`` to a script's parser."""
    group = parser.add_argument_group("processes", "run across processes (see ehs_jax.distributed)")
    group.add_argument("--num-processes", type=int, default=None,
                       help="alone: start this many local worker processes on 127.0.0.1 and wait for them; with "
                            "--coordinator and --process-id: the cluster's process count")
    group.add_argument("--coordinator", default=None,
                       help="HOST:PORT of process 0's coordinator, or 'auto' (JAX's SLURM / Open MPI detection)")
    group.add_argument("--process-id", type=int, default=None, help="this process's index, 0 .. N-1")
    group.add_argument("--devices-per-process", type=int, default=1,
                       help="CPU devices of each local worker (with --num-processes alone; default 1)")


def from_arguments(args: argparse.Namespace, argv: list[str], *, timeout_s: float | None = None) -> bool:
    """Act on :func:`add_arguments`' options: True if this process should go on and run the job.

    - none given: one process; True.
    - ``--num-processes N`` alone: start N workers of ``argv`` (the script and
      its arguments, e.g. ``sys.argv``) with :func:`launch_local`, wait for
      them, and return False: the workers did the job.
    - ``--coordinator ... --num-processes N --process-id I``, or
      ``--coordinator auto``: :func:`initialize`; True.
    """
    if args.coordinator is None and args.process_id is None:
        if args.num_processes is None or args.num_processes == 1:
            return True
        launch_local(argv, num_processes=args.num_processes, devices_per_process=args.devices_per_process,
                     timeout_s=timeout_s)
        return False
    if args.coordinator == "auto":
        if args.num_processes is not None or args.process_id is not None:
            raise ValueError("--coordinator auto takes the process count and index from the cluster; drop "
                             "--num-processes and --process-id")
        initialize()
        return True
    if args.coordinator is None or args.num_processes is None or args.process_id is None:
        raise ValueError("--coordinator, --num-processes and --process-id go together")
    initialize(coordinator=args.coordinator, num_processes=args.num_processes, process_id=args.process_id)
    return True


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker_env(devices_per_process: int) -> dict:
    env = dict(os.environ)
    flags = re.sub(r"--xla_force_host_platform_device_count=\d+", "", env.get("XLA_FLAGS", ""))
    env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={devices_per_process}".strip()
    env["PYTHONUNBUFFERED"] = "1"
    return env


def launch_local(argv: list[str], *, num_processes: int, devices_per_process: int = 1, port: int | None = None,
                 timeout_s: float | None = None, poll_s: float = 0.2) -> None:
    """Run ``python argv ... --coordinator 127.0.0.1:PORT --num-processes N --process-id I`` for I = 0 .. N-1.

    Process 0's output goes to this process's stdout and stderr; the others'
    to log files, whose tails are shown if they fail.  When a worker fails,
    the others are stopped at once.

    Args:
      argv: the script and its arguments (without the process options), e.g.
        ``[path, "--cases", "64"]``; ``--num-processes`` is dropped from it.
      num_processes: N >= 1.
      devices_per_process: each worker's CPU devices.
      port: the coordinator's port on 127.0.0.1 (default a free one).
      timeout_s: stop every worker after this long [s] (default none).
    Raises:
      ValueError: bad arguments.
      RuntimeError: a worker exited non-zero, or the timeout passed.
    """
    if not isinstance(num_processes, int) or num_processes < 1:
        raise ValueError(f"num_processes must be a positive int, got {num_processes!r}")
    if not isinstance(devices_per_process, int) or devices_per_process < 1:
        raise ValueError(f"devices_per_process must be a positive int, got {devices_per_process!r}")
    if timeout_s is not None and not timeout_s > 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
    port = _free_port() if port is None else port
    _check_port_free("127.0.0.1", port)
    argv = _without(list(argv), ("--num-processes", "--devices-per-process", "--coordinator", "--process-id"))
    logdir = tempfile.mkdtemp(prefix="ehs_jax_workers_")
    env = _worker_env(devices_per_process)
    procs, logs = [], []
    for i in range(num_processes):
        cmd = [sys.executable, *argv, "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(num_processes),
               "--process-id", str(i)]
        log = None if i == 0 else open(os.path.join(logdir, f"process{i}.log"), "w")
        logs.append(log)
        procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT if log else None))
    start = time.monotonic()
    try:
        while True:
            codes = [p.poll() for p in procs]
            failed = [i for i, c in enumerate(codes) if c not in (None, 0)]
            if failed:
                raise RuntimeError(f"worker process {failed[0]} of {num_processes} exited with code "
                                   f"{codes[failed[0]]}; the others were stopped.{_tails(logdir, failed)}")
            if all(c == 0 for c in codes):
                return
            if timeout_s is not None and time.monotonic() - start > timeout_s:
                raise RuntimeError(f"the {num_processes} worker processes did not finish within {timeout_s:g} s; "
                                   f"stopped.{_tails(logdir, range(1, num_processes))}")
            time.sleep(poll_s)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            p.wait()
        for log in logs:
            if log is not None:
                log.close()


def _without(argv: list[str], options: tuple) -> list[str]:
    """argv without the given options and their values (``--opt value`` or ``--opt=value``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        name = a.split("=", 1)[0]
        if name in options:
            skip = "=" not in a
            continue
        out.append(a)
    return out


def _tails(logdir: str, which, lines: int = 15) -> str:
    parts = []
    for i in which:
        path = os.path.join(logdir, f"process{i}.log")
        if os.path.exists(path):
            with open(path) as f:
                tail = f.read().splitlines()[-lines:]
            parts.append(f"\n--- process {i} ({path}), last lines:\n" + "\n".join(tail))
    return "".join(parts)
