"""Atomic result writing for the experiments: an interrupted run never leaves a half-written file."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path


@contextlib.contextmanager
def _atomic(path: Path):
    """Yield a temp path beside ``path``; rename it over ``path`` only on success."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=path.suffix)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_json_atomic(path: Path, data) -> None:
    with _atomic(path) as tmp, open(tmp, "w") as f:
        json.dump(data, f, indent=2)


def save_figure_atomic(fig, path: Path, **kwargs) -> None:
    with _atomic(path) as tmp:
        fig.savefig(tmp, **kwargs)
