"""Studies over many cases: the problem setup, sampled cases, batch runs, the worst-case search, plots.

Modules (private; the public names are re-exported by :mod:`ehs_jax`):

- ``_setup``: the problem setup (:class:`Setup`, the design notes' benchmark)
  and the controller comparison on it;
- ``_cases``: sampled uncertain cases (:func:`sample_cases`);
- ``_batch``: scenarios and :func:`run_batch`, with ``_grouping``'s pilot run;
- ``_worst_case``: the gradient search for the worst case in a box;
- ``_statistics``: paired comparisons of controllers with bootstrap intervals;
- ``_plots``: the studies' figures.
"""

from ._batch import (MATCHED, REALISTIC, UNROLL_CASE_STEPS, BatchResult, Scenario, counted_current, prepare_batch,
                     run_batch, summarize)
from ._cases import (DISTURBANCE_KINDS, Cases, CylinderSpreads, Spreads, broadcast_cylinder, case_count,
                     sample_cases)
from ._grouping import Pilot
from ._plots import CONTROLLER_COLORS, CONTROLLER_LABELS, plot_envelopes, plot_metric_cdf, plot_theta_envelopes, plot_V4_bound
from ._compare import COMPARED_CONTROLLERS, compare_controllers, comparison_metrics
from ._setup import Setup, default_setup
from ._statistics import PairedComparison, paired_comparison
from ._worst_case import SearchBox, WorstCase, cases_from_unit, worst_case_search

__all__ = ["CONTROLLER_COLORS", "CONTROLLER_LABELS", "PairedComparison", "paired_comparison", "counted_current", "Scenario", "MATCHED", "REALISTIC", "UNROLL_CASE_STEPS", "BatchResult", "prepare_batch", "run_batch",
           "summarize", "Cases", "Spreads", "CylinderSpreads", "sample_cases", "DISTURBANCE_KINDS", "case_count",
           "broadcast_cylinder", "Pilot", "plot_metric_cdf", "plot_envelopes", "plot_theta_envelopes",
           "plot_V4_bound", "Setup", "default_setup", "comparison_metrics", "compare_controllers",
           "COMPARED_CONTROLLERS", "SearchBox", "WorstCase", "worst_case_search", "cases_from_unit"]
