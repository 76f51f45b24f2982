"""Local devices for sharded batches: expose the host's CPU cores as JAX devices."""

from __future__ import annotations

import os
import re

__all__ = ["use_host_devices"]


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
