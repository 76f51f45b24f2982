"""Shared fixtures.  float64 and strict dtype promotion are set here, explicitly."""

import json
import os
import time
from collections import defaultdict
from pathlib import Path

import jax
import numpy as np
import pytest

import ehs_jax as ej

ej.enable_x64()
jax.config.update("jax_numpy_dtype_promotion", "strict")

ROOT = Path(__file__).resolve().parents[1]

# One XLA compilation per program and machine: the test workers, the notebooks' kernels and the
# subprocesses share JAX's persistent cache, where tests that build the same program load it.  It lives
# outside the clone, under the user's cache directory and keyed by the jax and jaxlib versions, so a run
# after another on the same machine (a fresh clone's CI included) starts warm; JAX keys each entry by
# the program and the XLA version too, so a stale entry is never loaded.  The environment carries it to
# the kernels and subprocesses; $EHS_JAX_CACHE picks another directory.
_MIN_COMPILE_S = 0.5


def _user_cache() -> str:
    import jaxlib

    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "ehs_jax", f"xla-tests-jax{jax.__version__}-jaxlib{jaxlib.__version__}")


_CACHE = ej.use_compilation_cache(os.environ.get("EHS_JAX_CACHE") or _user_cache(),
                                  min_compile_time_s=_MIN_COMPILE_S)
os.environ.update(EHS_JAX_CACHE=_CACHE, JAX_COMPILATION_CACHE_DIR=_CACHE,
                  JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=str(_MIN_COMPILE_S),
                  JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1")

# $EHS_JAX_TEST_PROFILE=DIR: each worker appends, per test, its wall time, the seconds JAX spent
# tracing, lowering and compiling in it, and each program that took a second or more to compile, to
# DIR/<worker>.jsonl: where the suite's time goes (notebook kernels and subprocesses are other
# processes, not counted).
_PROFILE = os.environ.get("EHS_JAX_TEST_PROFILE")
if _PROFILE:
    _SPENT, _PROGRAMS = defaultdict(float), []
    Path(_PROFILE).mkdir(parents=True, exist_ok=True)
    _EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
               "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
               "/jax/core/compile/backend_compile_duration": "compile"}

    def _spent(name, duration, fun_name="?", **_):
        if name in _EVENTS:
            _SPENT[_EVENTS[name]] += duration
            if _EVENTS[name] == "compile" and duration >= 1.0:
                _PROGRAMS.append((fun_name, round(duration, 2)))

    jax.monitoring.register_event_duration_secs_listener(_spent)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        before, t0 = dict(_SPENT), time.perf_counter()
        _PROGRAMS.clear()
        yield
        row = {"test": item.nodeid, "wall": time.perf_counter() - t0,
               **{k: _SPENT[k] - before.get(k, 0.0) for k in _EVENTS.values()}, "programs": list(_PROGRAMS)}
        with open(Path(_PROFILE) / f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")


@pytest.fixture(scope="session")
def model():
    return ej.PlantParams()


@pytest.fixture(scope="session")
def gains():
    return ej.ARCGains()


@pytest.fixture(scope="session")
def bounds():
    return ej.Bounds()


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


@pytest.fixture(scope="session")
def tuned_gains():
    """The committed tuned ARC gains: kI = 96 > 0, so the integral-state terms of the law are live."""
    g = ej.load_gains(ROOT / "results" / "tune" / "arc_gains.json")
    assert float(g.kI) > 1.0
    return g


@pytest.fixture(scope="session", params=["default", "tuned"])
def gain_set(request, gains, tuned_gains):
    """Each law test twice: the default gains (kI = 0) and the committed tuned gains (kI = 96)."""
    return gains if request.param == "default" else tuned_gains
