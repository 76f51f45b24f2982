"""Devices for sharded batches: the host's CPU cores as JAX devices, and batches placed over them.

Every batch program of the library (``run_batch``, the tuning loss, the
worst-case search) splits its case axis over a mesh of devices, by default
``jax.devices()``: the local devices in one process, and every process's
devices after ``jax.distributed.initialize`` (:mod:`ehs_jax.distributed`).
Across processes the arrays inside those programs are global; everything
else stays process-local and identical on every process.  :func:`place`
puts a process-local batch onto a mesh, and :func:`fetch` brings a
program's output back to every process, whole.
"""

from __future__ import annotations

import os
import re

__all__ = ["use_host_devices", "use_compilation_cache", "devices_dividing", "case_sharding", "per_device", "place",
           "replicate", "fetch"]


COLLECTIVE_WAIT_S = 86400
"""How long [s] a CPU device may wait for the others at a collective, as :func:`use_host_devices` sets it."""
_COLLECTIVE_FLAGS = (("xla_cpu_collective_call_terminate_timeout_seconds", COLLECTIVE_WAIT_S),
                     ("xla_cpu_collective_call_warn_stuck_timeout_seconds", 600))


def use_host_devices(n: int | None = None) -> int:
    """Ask XLA for n CPU devices (default: one per core), before JAX starts its backend.

    ``run_batch`` shards each chunk's case axis over ``jax.local_devices()``;
    on a CPU-only machine XLA shows a single device unless
    ``--xla_force_host_platform_device_count`` is set, which must happen
    before the first JAX computation.  Call this at the top of a script.
    Returns the number requested.  An existing setting in ``XLA_FLAGS`` wins.

    It also lifts XLA's limit on how long one CPU device waits for the others
    at a collective (by default the process is killed after about a minute):
    each device steps its own share of a batch, and a share with a stiff case
    legitimately finishes minutes after the others.  Every case has a step
    budget, so every share ends; the limit set is a day
    (:data:`COLLECTIVE_WAIT_S`).
    Raises ValueError if JAX's backend is already running with a different count.
    """
    n = (os.cpu_count() or 1) if n is None else int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    flags = os.environ.get("XLA_FLAGS", "")
    for flag, value in _COLLECTIVE_FLAGS:
        if flag not in flags:
            flags = f"{flags} --{flag}={value}".strip()
    found = re.search(r"--xla_force_host_platform_device_count=(\d+)", flags)
    import jax._src.xla_bridge as xb

    started = xb.backends_are_initialized()
    if not started:
        os.environ["XLA_FLAGS"] = flags
    if found:
        return int(found.group(1))
    if started:
        import jax

        have = jax.local_device_count()
        if have != n and jax.default_backend() == "cpu":
            raise ValueError(f"JAX's CPU backend already started with {have} device(s); call "
                             "use_host_devices before the first JAX computation")
        return have
    os.environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={n}").strip()
    return n


def use_compilation_cache(path=None, min_compile_time_s: float = 1.0) -> str:
    """Keep compiled programs on disk, so a re-run skips XLA compilation.

    A batch simulation compiles once per static configuration, and the ARC
    law is a large program; with the cache a later run of the same
    experiment loads XLA's compiled program instead of compiling it.
    Tracing still runs, so the cache saves XLA's share of a cold compile
    only (experiments/benchmark.py measures the cold and the cached compile).
    Entries are keyed by the program and the JAX/XLA version, so a stale one
    is never reused.  JAX never stores a program that holds a host callback:
    batch, tuning and worst-case programs hold none, but a run that saves
    trajectory points (``save_dt`` / ``ts``) does, from diffrax's check of
    the save times, unless ``EQX_ON_ERROR=nan`` is set before ``import
    ehs_jax`` (this package validates the save times before tracing).
    ``path`` defaults to ``$EHS_JAX_CACHE`` or ``~/.cache/ehs_jax/xla``;
    only programs that took at least ``min_compile_time_s`` to compile are
    stored.  Returns the directory.
    The cache is trusted code: do not point it at a directory others can write.
    """
    import jax

    path = path or os.environ.get("EHS_JAX_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "ehs_jax", "xla")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return str(path)


def devices_dividing(n: int, devices=None) -> list:
    """The longest prefix of ``devices`` (default ``jax.devices()``; or a Mesh's devices) whose length divides n.

    A case axis of length n shards evenly over these (one device at worst).
    Raises ValueError if the prefix leaves out a process: across processes
    every process must hold a share of every batch program.
    """
    import jax
    from jax.sharding import Mesh

    if isinstance(devices, Mesh):
        devices = devices.devices.ravel()
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty")
    processes = {d.process_index for d in devices}
    while n % len(devices):
        devices = devices[:-1]
    if len(processes) > 1 and {d.process_index for d in devices} != processes:
        raise ValueError(f"a batch of {n} cases does not split over the devices of all {len(processes)} processes "
                         f"(the longest prefix of the devices that divides it has {len(devices)}); use a batch size "
                         "divisible by the number of processes' devices")
    return devices


def case_sharding(n: int, devices=None, axis: int = 0):
    """A NamedSharding of a case axis of length n (array axis ``axis``) over :func:`devices_dividing` (n, devices)."""
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    return NamedSharding(Mesh(np.array(devices_dividing(n, devices)), ("cases",)),
                         PartitionSpec(*([None] * axis), "cases"))


def per_device(fn, mesh, *, shared: int, axis: int = 0):
    """fn(*shared_args, *case_args) -> per-case outputs, run as one independent program per device.

    The first ``shared`` arguments are replicated; the others, and every
    output, carry the case axis ``axis``, split over the "cases" axis of
    ``mesh`` (a :func:`case_sharding` mesh).  Call it inside ``jit``.

    Each device loops over its own share only, so an adaptive solve (a
    while loop under vmap) on one device ends when that device's cases end.
    Left to XLA's automatic partitioning, the vmapped loop instead runs in
    lockstep on every device until the slowest case anywhere has ended, at
    about the cost of one device doing all the work (docs/engine.md).  A mesh
    of one device (or None) returns fn itself.
    """
    if mesh is None or mesh.size == 1:
        return fn
    import jax
    from jax.sharding import PartitionSpec

    cases = PartitionSpec(*([None] * axis), "cases")

    def run(*args):
        specs = (PartitionSpec(),) * shared + (cases,) * (len(args) - shared)
        # check_vma off: diffrax's loops mix replicated and per-device values, which is exactly what is meant
        return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=cases, check_vma=False)(*args)

    return run


def place(tree, sharding):
    """``tree`` (host or device arrays, the same on every process) put onto ``sharding``.

    In one process this is ``jax.device_put``.  Across processes, where the
    sharding spans devices of other processes, each process puts its own
    devices' slices from its (identical) copy; PRNG key arrays keep their
    key type.
    """
    import jax
    import numpy as np

    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)

    def put(leaf):
        if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(put(np.asarray(jax.random.key_data(leaf))),
                                            impl=jax.random.key_impl(leaf))
        return jax.device_put(np.asarray(leaf), sharding)

    return jax.tree_util.tree_map(put, tree)


def replicate(tree, mesh):
    """``tree`` as a shared (replicated) input of a program on ``mesh``.

    As it is when mesh holds only this process's devices (jit places it);
    across processes, put on every device of mesh with :func:`place`.
    """
    from jax.sharding import NamedSharding, PartitionSpec

    sharding = NamedSharding(mesh, PartitionSpec())
    return tree if sharding.is_fully_addressable else place(tree, sharding)


def fetch(tree):
    """``tree`` of a batch program's outputs as NumPy arrays, whole, on every process (``jax.device_get`` in one)."""
    import jax

    def get(leaf):
        if not isinstance(leaf, jax.Array) or leaf.is_fully_addressable:
            return jax.device_get(leaf)
        if leaf.is_fully_replicated:
            return jax.device_get(leaf.addressable_data(0))
        from jax.experimental import multihost_utils

        try:
            return multihost_utils.process_allgather(leaf, tiled=True)
        except Exception as e:  # gloo and the coordination service raise plain runtime errors
            raise RuntimeError(f"process {jax.process_index()} of {jax.process_count()}: gathering a batch's "
                               f"results across processes failed, most likely because another process died or "
                               f"stopped early ({type(e).__name__}: {e})") from e

    return jax.tree_util.tree_map(get, tree)
