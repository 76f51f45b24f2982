"""Atomic result files: complete or absent, never half-written; permissions of a plain file."""

import json
import os
import stat

import numpy as np
import pytest

from ehs_jax.io import atomic_path, write_json_atomic


def test_json_is_written_whole_with_a_plain_files_permissions(tmp_path):
    path = tmp_path / "sub" / "out.json"
    write_json_atomic(path, {"a": [1, 2.5], "b": None})
    assert json.loads(path.read_text()) == {"a": [1, 2.5], "b": None}
    plain = tmp_path / "plain.json"
    with open(plain, "w") as f:
        f.write("{}")
    assert stat.S_IMODE(os.stat(path).st_mode) == stat.S_IMODE(os.stat(plain).st_mode)
    assert sorted(p.name for p in path.parent.iterdir()) == ["out.json"]  # no temp file left


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    path = tmp_path / "out.json"
    write_json_atomic(path, {"old": 1})
    with pytest.raises(ValueError):  # strict JSON refuses NaN
        write_json_atomic(path, {"new": float(np.nan)})
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            with open(tmp, "w") as f:
                f.write('{"half": ')
            raise RuntimeError("interrupted")
    assert json.loads(path.read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]
