"""ehs_jax: a differentiable, batched JAX simulator of electro-hydraulic servo
systems under nonlinear adaptive robust control (ARC).

Call :func:`enable_x64` once at program start; simulation is meant for float64.

The package is layered; each subpackage keeps its modules private and this
module re-exports the public names:

- the plant: :mod:`~ehs_jax.params`, :mod:`~ehs_jax.plant` (the paper's
  model), :mod:`~ehs_jax.cylinder` (the two-chamber cylinder),
  :mod:`~ehs_jax.references`, :mod:`~ehs_jax.disturbances`;
- ``controllers``: the :class:`Controller` protocol, the ARC family and PID;
- ``numerics``: the integration engines, RK4, float64;
- ``simulation``: :func:`simulate`, its engines, metrics and results;
- ``studies``: the problem :class:`Setup`, sampled cases, :func:`run_batch`,
  the worst-case search, the controller comparison, plots;
- ``tuning``: :func:`tune` and the validation of tuned gains;
- :mod:`~ehs_jax.devices` and :mod:`~ehs_jax.distributed`: devices and processes;
- semi-public: :mod:`ehs_jax.io` (atomic result files) and
  :mod:`ehs_jax.internal` (for benchmarks and extensions).
"""

from . import distributed
from .controllers import (AC, ARC, ARC_PRACTICAL, ARC_TUNABLE, CONTROLLERS, DRC, NOMINAL, PID_TUNABLE, ARCConfig,
                          ARCLaw, Controller, LawOutput, PIDLaw, arc_control, filter_coefficients,
                          initial_planning_error, lyapunov_V4, pid_control, reference_with_filter, resolve_controller,
                          smooth_projection)
from .cylinder import (CylinderParams, bulk_modulus, chamber_pressures, chamber_volumes, check_cylinder, load_pressure,
                       natural_frequency, orifice_flow, plant_rhs_two_chamber, port_flows, specific_volume)
from .devices import (case_sharding, devices_dividing, fetch, per_device, place, replicate, use_compilation_cache,
                      use_host_devices)
from .disturbances import ConstantDisturbance, MultisineDisturbance, SinusoidalDisturbance
from .numerics import (ADJOINTS, DEFAULT_ATOL, DEFAULT_DT0, DEFAULT_MAX_STEPS, DEFAULT_RTOL, DEFAULT_SOLVER, SOLVERS,
                       STAGES, Adaptive, FixedStep, enable_x64, resolve_solver, rk4_stability, rk4_step, sincos,
                       x64_enabled)
from .params import (VALVE_CURRENT_LIMIT, ARCGains, Bounds, PIDGains, PlantParams, default_bounds, plant_with_theta,
                     replace, theta_from_plant)
from .plant import FRICTION_MODELS, friction, load_flow, load_flow_gain, plant_rhs, plant_rhs_full
from .references import FunctionReference, PointToPoint, Sinusoid, from_function, point_to_point, sinusoid
from .simulation import (PLANTS, STATE_SCALES, CaseMetrics, ClosedLoopODE, LoopState, Solution, Status,
                         closed_loop_ode, rms, simulate)
from .studies import (COMPARED_CONTROLLERS, CONTROLLER_COLORS, CONTROLLER_LABELS, DISTURBANCE_KINDS, MATCHED, REALISTIC, UNROLL_CASE_STEPS, BatchResult,
                      Cases, CylinderSpreads, PairedComparison, Pilot, Scenario, SearchBox, Setup, Spreads, WorstCase,
                      broadcast_cylinder, case_count, cases_from_unit, compare_controllers, comparison_metrics,
                      counted_current, default_setup, paired_comparison, plot_envelopes, plot_metric_cdf, plot_theta_envelopes,
                      plot_V4_bound, prepare_batch, run_batch, sample_cases, summarize, worst_case_search)
from .tuning import (GRADIENT_MODES, REVERSE_FROM_CASES, TUNING, GainSpace, LossProgram, PeakScreen, TuneLoss,
                     SmoothedGradient, TuneResult, Validation, back_off, gain_space, gains_from_dict, gains_to_dict,
                     heldout_summary, load_gains, loss_program, save_gains, select_validated, smoothing_directions, tune,
                     tuning_cases)

__version__ = "0.1.0"

__all__ = [
    # the plant
    "PlantParams", "ARCGains", "PIDGains", "Bounds", "default_bounds", "replace", "theta_from_plant", "plant_with_theta",
    "VALVE_CURRENT_LIMIT",
    "FRICTION_MODELS", "friction", "load_flow", "load_flow_gain", "plant_rhs", "plant_rhs_full", "PLANTS",
    "CylinderParams", "bulk_modulus", "chamber_pressures", "chamber_volumes", "check_cylinder", "load_pressure",
    "natural_frequency", "orifice_flow", "plant_rhs_two_chamber", "port_flows", "specific_volume",
    "FunctionReference", "PointToPoint", "Sinusoid", "from_function", "point_to_point", "sinusoid",
    "ConstantDisturbance", "SinusoidalDisturbance", "MultisineDisturbance",
    # controllers
    "Controller", "LawOutput", "ARCLaw", "PIDLaw", "CONTROLLERS", "resolve_controller", "ARC_TUNABLE", "PID_TUNABLE",
    "ARCConfig", "ARC", "DRC", "AC", "NOMINAL", "ARC_PRACTICAL", "arc_control", "lyapunov_V4", "pid_control",
    "smooth_projection", "filter_coefficients", "initial_planning_error", "reference_with_filter",
    # numerics
    "Adaptive", "FixedStep", "resolve_solver", "SOLVERS", "DEFAULT_SOLVER", "DEFAULT_RTOL", "DEFAULT_ATOL",
    "DEFAULT_MAX_STEPS", "DEFAULT_DT0", "ADJOINTS", "STAGES", "rk4_step", "rk4_stability", "enable_x64",
    "x64_enabled", "sincos",
    # simulation
    "simulate", "Solution", "CaseMetrics", "Status", "LoopState", "ClosedLoopODE", "closed_loop_ode", "rms",
    "STATE_SCALES",
    # studies
    "Setup", "default_setup", "counted_current", "Scenario", "MATCHED", "REALISTIC", "Cases", "Spreads",
    "CylinderSpreads", "sample_cases", "DISTURBANCE_KINDS", "case_count", "broadcast_cylinder", "run_batch",
    "prepare_batch", "BatchResult", "summarize", "UNROLL_CASE_STEPS", "Pilot", "SearchBox", "WorstCase",
    "worst_case_search", "cases_from_unit", "COMPARED_CONTROLLERS", "comparison_metrics", "compare_controllers",
    "paired_comparison", "PairedComparison",
    "plot_metric_cdf", "plot_envelopes", "plot_theta_envelopes", "plot_V4_bound", "CONTROLLER_COLORS", "CONTROLLER_LABELS",
    # tuning
    "tune", "TuneResult", "TuneLoss", "PeakScreen", "GainSpace", "gain_space", "TUNING", "tuning_cases",
    "LossProgram", "loss_program", "GRADIENT_MODES", "REVERSE_FROM_CASES", "SmoothedGradient", "smoothing_directions",
    "Validation", "back_off",
    "select_validated", "heldout_summary", "gains_to_dict", "gains_from_dict", "save_gains", "load_gains",
    # devices and processes
    "use_host_devices", "use_compilation_cache", "devices_dividing", "case_sharding", "per_device", "place",
    "replicate", "fetch", "distributed",
]
