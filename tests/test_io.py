"""Result files: complete or absent, never half-written; permissions of a plain file; the commit stamp."""

import json
import os
import stat
import subprocess
from pathlib import Path

import jax
import numpy as np
import pytest

from ehs_jax.io import atomic_path, cpu_model, git_commit, run_stamp, write_json_atomic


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


def test_results_are_stamped_with_the_checkout_they_were_made_at(tmp_path):
    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                          check=True).stdout.strip()
    assert git_commit() == head == git_commit(root) and len(head) >= 7
    assert git_commit(tmp_path) == "unknown"  # not a checkout
    stamp = run_stamp()
    assert stamp["commit"] == head and stamp["cpu"] == cpu_model() and stamp["jax"] == jax.__version__
    assert stamp["devices"] == jax.device_count() >= 1 and stamp["processes"] == jax.process_count() == 1


def test_the_cpu_stamp_is_the_first_model_name_of_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: X\nmodel name\t: Test CPU 9000 @ 3 GHz\n\n"
                    "processor\t: 1\nmodel name\t: Other\n")
    assert cpu_model(info) == "Test CPU 9000 @ 3 GHz"
    info.write_text("processor\t: 0\nmodel name\t:\n")    # empty: no model
    assert cpu_model(info) == "unknown"
    assert cpu_model(tmp_path / "absent") == "unknown"
