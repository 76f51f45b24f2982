"""Shared fixtures.  float64 and strict dtype promotion are set here, explicitly."""

import json
import os
import time
from collections import defaultdict
from pathlib import Path

# equinox's runtime checks (diffrax's check of the save times) are host callbacks, and JAX never stores a
# program that holds one in its cache, so every simulate() that saves points compiled anew on every run.
# ehs_jax validates those inputs before tracing and reports failures as Status flags, so the tests turn
# the checks into NaN: every program is cacheable.  Set before equinox is imported; children inherit it.
os.environ.setdefault("EQX_ON_ERROR", "nan")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import ehs_jax as ej  # noqa: E402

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


def _memory_maps() -> int:
    try:
        with open(f"/proc/{os.getpid()}/maps") as f:
            return sum(1 for _ in f)
    except OSError:                      # not Linux
        return 0


def _max_map_count() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


# Each program XLA:CPU compiles keeps about six memory mappings for its code while it is alive, and JAX's
# in-memory caches keep every program a process ever ran.  A test worker that runs many files (thousands
# of programs, eager operations included) passes Linux's vm.max_map_count (65,530 by default) and the
# next compilation segfaults inside LLVM: the crashed workers of two CI runs (docs/history.md).  So when
# a file ends with the worker past half the limit (one file maps at most ~16,000), its programs are
# dropped; a later file that needs one loads it from the persistent cache above.
_MAPS_HIGH = _max_map_count() // 2


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    yield
    if _memory_maps() > _MAPS_HIGH:
        jax.clear_caches()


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


# The quick tier: `pytest -m quick`, what to run while developing (<= 5 min on 2 cores; CI and the README's
# command run everything).  It touches every source module: each equation's independent check (the SymPy
# law, the NumPy/SciPy loop on a few cases, closed forms), every Status flag on every engine, the fused
# step against diffrax, the bad-input checks, and the cheap parts of the studies and tuning.  A file
# maps to ALL of its tests or to the names (a parametrized test's "name[id]" picks one case) it
# contributes; the slow rest (long runs, sharding, processes, notebooks, whole tuning runs) is left out.
ALL = "all"
QUICK = {
    "test_cylinder.py": ALL, "test_params.py": ALL, "test_statistics.py": ALL, "test_io.py": ALL,
    "test_docs.py": ALL, "test_references.py": ALL, "test_plant.py": ALL, "test_fastmath.py": ALL,
    "test_trajectory.py": ALL, "test_projection.py": ALL, "test_symbolic_oracle.py": ALL, "test_status.py": ALL,
    "test_claims.py": ALL,
    "test_arc_law.py": ("test_autodiff_partials_match_finite_differences", "test_lemma3b_identity_for_adaptive_backstepping",
                        "test_dense_and_sparse_partials_give_the_same_law", "test_arc_control_public_signature",
                        "test_lemma3a_where_the_robust_term_is_critical"),
    "test_fused.py": ("test_fused_step_is_diffrax_step", "test_tableau_of_other_solvers_is_none",
                      "test_runaway_case_stops_flagged", "test_auto_stages_unroll_a_batch_from_the_same_size_as_rk4"),
    "test_engine.py": ("test_bad_numerics_are_refused_before_anything_runs",
                       "test_a_step_budget_is_its_own_status_and_divergence_another"),
    "test_oracle_loop.py": ("test_simulate_matches_the_independent_oracle[pid]",
                            "test_simulate_matches_the_independent_oracle[arc_on_ref]",
                            "test_simulate_matches_the_independent_oracle[drc_on_ref]",
                            "test_max_u_counts_the_current_at_t0[forward]"),
    "test_tuning.py": ("test_auto_gradient_takes_reverse_mode_from_its_batch_size_on", "test_gains_json_roundtrip",
                       "test_the_default_space_holds_exactly_the_gains_the_variant_reads",
                       "test_a_monotone_step_must_not_raise_the_loss_on_its_own_batch",
                       "test_heldout_summary_counts_diverged_cases",
                       "test_steps_with_more_diverged_cases_or_railing_than_tolerated_are_rejected",
                       "test_gain_space_roundtrip_freeze_and_projection", "test_peak_screen_term_and_options",
                       "test_peak_screen_picks_the_worst_stable_peaks_and_tolerates_the_starts_divergence",
                       "test_loss_reductions_and_terms",
                       "test_the_saturation_term_leaves_out_failed_and_force_limited_cases_and_is_bounded_per_case",
                       "test_a_diverged_case_counts_as_diverged_rms_without_gradient",
                       "test_bad_tuning_configuration_is_refused", "test_resume_continues_an_interrupted_run_exactly",
                       "test_the_smoothed_gradient_is_the_antithetic_mean_of_its_directions"),
    "test_simulate_api.py": ("test_numerics_as_one_object_equal_the_keywords_and_refuse_both",
                             "test_bad_configuration_raises", "test_a_fixed_step_object_runs_as_rk4_does",
                             "test_compare_controllers_runs_the_given_gains_and_refuses_strangers"),
    "test_controller.py": ("test_a_gains_pytree_of_another_law_is_refused", "test_the_named_controllers_resolve_to_two_laws",
                           "test_the_laws_feedback_closes_the_loop",
                           "test_the_gradient_through_the_law_matches_finite_differences",
                           "test_the_loop_applies_the_law_on_the_raw_reference_and_reports_no_lyapunov_terms",
                           "test_run_batch_runs_the_law_case_by_case"),
    "test_batch.py": ("test_worst_case_ratio_to_a_diverged_random_sample_is_no_number", "test_drift_changes_the_true_plant",
                      "test_sample_cases_options_and_determinism", "test_plots_draw_from_batch_results",
                      "test_sample_cases_cover_the_uncertainty_set_and_keep_assumption_1",
                      "test_bad_input_is_refused_clearly", "test_one_rule_says_which_current_a_study_counts"),
    "test_two_chamber_loop.py": ("test_time_at_the_force_limit_is_the_trajectorys",
                                 "test_bad_two_chamber_input_is_refused_clearly",
                                 "test_sample_cases_draws_cylinders_within_their_spreads_on_their_own_stream",
                                 "test_a_chamber_driven_empty_stops_the_run_with_its_own_flag[rk4]"),
    "test_closed_loop.py": ("test_reduced_valve_coordinates_keep_x_v_past_the_pressure_limit",
                            "test_pid_run_through_the_pressure_limit_matches_scipy_in_physical_coordinates"),
    "test_notebooks.py": ("test_notebook_is_committed_executed_top_to_bottom",),
    "test_distributed.py": ("test_bad_launch_arguments_are_refused_before_anything_starts",),
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        chosen = QUICK.get(item.path.name, ())
        if chosen == ALL or getattr(item, "originalname", item.name) in chosen or item.name in chosen:
            item.add_marker(pytest.mark.quick)
