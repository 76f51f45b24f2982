"""Result files: atomic writes (an interrupted run never leaves a half-written JSON, PNG or checkpoint) and their stamp."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["write_json_atomic", "save_figure_atomic", "atomic_path", "params_to_dict", "git_commit", "cpu_model"]


def _plain_file_mode() -> int:
    """The permissions open(path, "w") would give a new file: 0666 less the umask."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_path(path: Path):
    """Yield a temp path beside ``path``; rename it over ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=path.suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, _plain_file_mode())  # mkstemp's 0600 would make committed results private
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_json_atomic(path: Path, data) -> None:
    """json.dump(data) to path, atomically (strict JSON: NaN and inf are refused)."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(data, f, indent=2, allow_nan=False)


def save_figure_atomic(fig, path: Path, **kwargs) -> None:
    """fig.savefig(path, **kwargs), atomically."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **kwargs)


def params_to_dict(params) -> dict:
    """{field: float, or a list for an array field} of a parameter dataclass or NamedTuple (JSON-ready)."""
    names = [f.name for f in dataclasses.fields(params)] if dataclasses.is_dataclass(params) else params._fields
    out = {}
    for name in names:
        value = np.asarray(getattr(params, name), dtype=float)
        out[name] = value.tolist() if value.ndim else float(value)
    return out


def git_commit(cwd: Path | None = None) -> str:
    """The short hash of the checkout's HEAD that a result was made at ("unknown" outside a git checkout).

    cwd: a directory inside the checkout (default the package's own).
    """
    where = Path(__file__).resolve().parent if cwd is None else Path(cwd)
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=where, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name, for a result's machine stamp ("unknown" where ``cpuinfo`` does not say).

    A run in a chaotic regime (the realistic loop at railing gains) is reproducible bit for bit on
    one machine, not necessarily on another CPU, so results carry the model beside the architecture.
    """
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return "unknown"


def run_stamp(cwd: Path | None = None) -> dict:
    """Where and with what a result was made: {commit, machine, cpu, devices, processes, jax}.

    commit: :func:`git_commit` of ``cwd``; machine: the architecture; cpu: :func:`cpu_model`;
    devices and processes: JAX's (every process's devices).  Call it after JAX's devices are set.
    """
    import platform

    import jax

    return {"commit": git_commit(cwd), "machine": platform.machine(), "cpu": cpu_model(),
            "devices": jax.device_count(), "processes": jax.process_count(), "jax": jax.__version__}
