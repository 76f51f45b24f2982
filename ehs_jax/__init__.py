"""ehs_jax: a differentiable, batched JAX simulator of electro-hydraulic servo
systems under nonlinear adaptive robust control (ARC).

Call :func:`enable_x64` once at program start; simulation is meant for float64.
"""

from .batch import MATCHED, REALISTIC, UNROLL_CASE_STEPS, BatchResult, Scenario, prepare_batch, run_batch, summarize
from .benchmark import BENCHMARK_CONTROLLERS, Benchmark, benchmark_metrics, compare_controllers, default_benchmark
from .arc import AC, ARC, ARC_PRACTICAL, DRC, NOMINAL, ARCConfig, arc_control, lyapunov_V4
from .cases import DISTURBANCE_KINDS, Cases, CylinderSpreads, Spreads, broadcast_cylinder, case_count, sample_cases
from .cylinder import (CylinderParams, bulk_modulus, chamber_pressures, chamber_volumes, check_cylinder, load_pressure,
                       natural_frequency, orifice_flow, plant_rhs_two_chamber, port_flows, specific_volume)
from .loop import PLANTS
from .grouping import Pilot
from .devices import (case_sharding, devices_dividing, fetch, per_device, place, replicate, use_compilation_cache,
                      use_host_devices)
from . import distributed
from .disturbances import ConstantDisturbance, MultisineDisturbance, SinusoidalDisturbance
from .integrators import STAGES, rk4_stability, rk4_step
from .metrics import rms
from .params import ARCGains, Bounds, PIDGains, PlantParams, default_bounds, replace, theta_from_plant
from .pid import pid_control
from .plant import FRICTION_MODELS, friction, load_flow, load_flow_gain, plant_rhs, plant_rhs_full
from .precision import enable_x64, x64_enabled
from .projection import smooth_projection
from .references import FunctionReference, PointToPoint, Sinusoid, from_function, point_to_point, sinusoid
from .controller import (ARC_TUNABLE, CONTROLLERS, PID_TUNABLE, ARCLaw, Controller, LawOutput, PIDLaw,
                         resolve_controller)
from .simulation import CaseMetrics, ClosedLoopODE, LoopState, Solution, Status, closed_loop_ode, simulate
from .solvers import ADJOINTS, DEFAULT_ATOL, DEFAULT_DT0, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER, SOLVERS, Adaptive, FixedStep, resolve_solver
from .adaptive import STATE_SCALES
from .worst_case import SearchBox, WorstCase, cases_from_unit, worst_case_search
from .plots import plot_envelopes, plot_metric_cdf, plot_theta_envelopes, plot_V4_bound
from .tuning import (GRADIENT_MODES, REVERSE_FROM_CASES, Validation, LossProgram, loss_program, back_off, select_validated, TUNING, GainSpace, PeakScreen, TuneLoss, TuneResult, gain_space, gains_from_dict,
                     gains_to_dict, heldout_summary, load_gains, save_gains, tune, tuning_cases)
from .fastmath import sincos
from .trajectory import filter_coefficients, initial_planning_error, reference_with_filter

__version__ = "0.1.0"

__all__ = [
    "MATCHED", "REALISTIC", "UNROLL_CASE_STEPS", "BatchResult", "Scenario", "prepare_batch", "run_batch", "summarize",
    "DISTURBANCE_KINDS", "Cases", "CylinderSpreads", "Spreads", "broadcast_cylinder", "case_count", "sample_cases",
    "CylinderParams", "bulk_modulus", "chamber_pressures", "chamber_volumes", "check_cylinder", "load_pressure",
    "natural_frequency", "orifice_flow", "plant_rhs_two_chamber", "port_flows", "specific_volume", "PLANTS", "MultisineDisturbance", "Pilot",
    "use_host_devices", "use_compilation_cache", "devices_dividing", "case_sharding", "per_device", "place", "replicate", "fetch",
    "distributed", "plot_envelopes", "plot_metric_cdf", "plot_theta_envelopes", "plot_V4_bound",
    "CaseMetrics", "SearchBox", "WorstCase", "cases_from_unit", "worst_case_search",
    "BENCHMARK_CONTROLLERS", "Benchmark", "benchmark_metrics", "compare_controllers", "default_benchmark",
    "AC", "ARC", "ARC_PRACTICAL", "DRC", "NOMINAL", "ARCConfig", "arc_control", "lyapunov_V4",
    "ConstantDisturbance", "SinusoidalDisturbance",
    "STAGES", "rk4_stability", "rk4_step",
    "rms",
    "ARCGains", "Bounds", "PIDGains", "PlantParams", "default_bounds", "replace", "theta_from_plant",
    "pid_control",
    "FRICTION_MODELS", "friction", "load_flow", "load_flow_gain", "plant_rhs", "plant_rhs_full",
    "ADJOINTS", "DEFAULT_ATOL", "DEFAULT_DT0", "DEFAULT_MAX_STEPS", "DEFAULT_RTOL", "DEFAULT_SOLVER", "SOLVERS", "Adaptive", "FixedStep",
    "resolve_solver", "STATE_SCALES",
    "enable_x64", "x64_enabled",
    "smooth_projection",
    "FunctionReference", "PointToPoint", "Sinusoid", "from_function", "point_to_point", "sinusoid",
    "Controller", "LawOutput", "ARCLaw", "PIDLaw", "CONTROLLERS", "resolve_controller",
    "ClosedLoopODE", "LoopState", "Solution", "Status", "closed_loop_ode", "simulate",
    "ARC_TUNABLE", "GRADIENT_MODES", "REVERSE_FROM_CASES", "Validation", "LossProgram", "loss_program", "back_off", "select_validated", "PID_TUNABLE", "TUNING", "GainSpace", "PeakScreen", "TuneLoss", "TuneResult", "gain_space", "gains_from_dict",
    "gains_to_dict", "heldout_summary", "load_gains", "save_gains", "tune", "tuning_cases",
    "filter_coefficients", "initial_planning_error", "reference_with_filter",
    "sincos",
]
