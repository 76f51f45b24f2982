"""Local devices for sharded batches: expose the host's CPU cores as JAX devices."""

from __future__ import annotations

import os
import re

__all__ = ["use_host_devices", "use_compilation_cache", "devices_dividing", "case_sharding", "per_device"]


def use_host_devices(n: int | None = None) -> int:
    """Ask XLA for n CPU devices (default: one per core), before JAX starts its backend.

    ``run_batch`` shards each chunk's case axis over ``jax.local_devices()``;
    on a CPU-only machine XLA shows a single device unless
    ``--xla_force_host_platform_device_count`` is set, which must happen
    before the first JAX computation.  Call this at the top of a script.
    Returns the number requested.  An existing setting in ``XLA_FLAGS`` wins.
    Raises ValueError if JAX's backend is already running with a different count.
    """
    n = (os.cpu_count() or 1) if n is None else int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    flags = os.environ.get("XLA_FLAGS", "")
    found = re.search(r"--xla_force_host_platform_device_count=(\d+)", flags)
    if found:
        return int(found.group(1))
    import jax._src.xla_bridge as xb

    if xb.backends_are_initialized():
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

    A batch simulation compiles for 10-20 s per static configuration (the
    ARC law is a large program); with the cache a second run of the same
    experiment can load XLA's compiled program instead of compiling it
    (tracing still runs, about half of the cold time; experiments/benchmark.py
    measures both and has not yet shown a gain in one process).
    Entries are keyed by the program and the JAX/XLA version, so a stale one
    is never reused.  ``path`` defaults to ``$EHS_JAX_CACHE`` or
    ``~/.cache/ehs_jax/xla``; only programs that took at least
    ``min_compile_time_s`` to compile are stored.  Returns the directory.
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
    """The longest prefix of ``devices`` (default ``jax.local_devices()``; or a Mesh's devices) whose length divides n.

    A case axis of length n shards evenly over these (one device at worst).
    """
    import jax
    from jax.sharding import Mesh

    if isinstance(devices, Mesh):
        devices = devices.devices.ravel()
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty")
    while n % len(devices):
        devices = devices[:-1]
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
