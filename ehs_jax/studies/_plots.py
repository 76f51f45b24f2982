"""Matplotlib figures of batched studies: error CDFs, percentile envelopes, estimates, V4 vs. its bound.

Every function takes :class:`~ehs_jax.BatchResult` objects and an optional
``ax`` (or ``axes``) and returns the figure, so it composes into a user's own
layout or saves on its own.  A named controller has one colour in every
figure (:data:`CONTROLLER_COLORS`, read from ``BatchResult.controller``).
"""

from __future__ import annotations

from typing import Mapping

import matplotlib

import numpy as np

from ._batch import BatchResult
from ._cases import Cases

__all__ = ["CONTROLLER_COLORS", "plot_metric_cdf", "plot_envelopes", "plot_theta_envelopes", "plot_V4_bound"]

CONTROLLER_COLORS = {"arc": "C0", "drc": "C1", "ac": "C2", "nominal": "C3", "arc-practical": "C4", "pid": "C5"}
"""One matplotlib colour per named controller, in every figure of the library and the experiments."""
CONTROLLER_LABELS = {"arc": "ARC", "drc": "DRC", "ac": "AC", "nominal": "nominal", "arc-practical": "ARC-practical",
                     "pid": "PID"}
"""The name each named controller goes by in tables and legends."""

_PARAM_LABELS = (r"$\hat\theta_1 / \theta_1$ (1/m)", r"$\hat\theta_2 - \theta_2$ (d$_n$) [m/s$^2$]",
                 r"$\hat\theta_3 / \theta_3$ (4$\beta_e$/V$_t$)")


def _axes(ax, nrows=1, ncols=1, **kw):
    if ax is not None:
        return ax.figure, ax
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(nrows, ncols, **kw)
    return fig, ax


def _stable(result: BatchResult) -> np.ndarray:
    return ~result.diverged


def _colors(results: Mapping[str, BatchResult]) -> list:
    """A controller's own colour where it has one, else the next of tab10 not taken."""
    cycle = [c for c in matplotlib.colormaps["tab10"].colors]
    named = [CONTROLLER_COLORS.get(str(res.controller).lower()) for res in results.values()]
    spare = iter(f"C{i}" for i in range(len(CONTROLLER_COLORS), 10))
    return [c if c is not None else next(spare, cycle[0]) for c in named]


def plot_metric_cdf(results: Mapping[str, BatchResult], metric: str = "rms_e", ax=None, scale: float = 1e6,
                    unit: str = "um", title: str | None = None, linestyle: str = "-"):
    """Empirical CDF of a per-case metric for each controller (cases that did not diverge; the diverged counted in the legend).

    ``linestyle`` draws every curve of this call (e.g. "--" for default gains
    over the solid tuned ones on one ``ax``).
    """
    fig, ax = _axes(ax, figsize=(6, 4))
    for (name, res), color in zip(results.items(), _colors(results)):
        values = np.sort(np.asarray(getattr(res.metrics, metric))[_stable(res)]) * scale
        n_bad = int(np.sum(res.diverged))
        label = name + (f" ({n_bad} diverged)" if n_bad else "")
        if values.size:
            ax.step(values, np.arange(1, values.size + 1) / res.n, linestyle, where="post", label=label, color=color)
        else:
            ax.plot([], [], linestyle, label=label, color=color)
    ax.set_xscale("log")
    ax.set_xlabel(f"{metric} [{unit}]")
    ax.set_ylabel("fraction of cases")
    ax.set_ylim(0, 1)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def _band(ax, t, values, color, label, percentiles=(5, 50, 95)):
    lo, mid, hi = np.nanpercentile(values, percentiles, axis=0)
    ax.fill_between(t, lo, hi, color=color, alpha=0.25, linewidth=0)
    ax.plot(t, mid, color=color, label=f"{label} (p{percentiles[1]}, p{percentiles[0]}-p{percentiles[2]})")


def plot_envelopes(results: Mapping[str, BatchResult], axes=None, percentiles=(5, 50, 95)):
    """Percentile envelopes of e(t) [um] and u(t) [mA] over the stable cases of each controller.

    The results need trajectories with fields "e" and "u" (``run_batch(..., save_every=...)``).
    """
    fig, axes = _axes(axes, 2, 1, figsize=(7, 6), sharex=True)
    for (name, res), color in zip(results.items(), _colors(results)):
        traj, keep = res.trajectories, _stable(res)
        if traj is None or traj.e is None or not keep.any():
            continue
        _band(axes[0], traj.t, np.abs(traj.e[keep]) * 1e6, color, name, percentiles)
        _band(axes[1], traj.t, traj.u[keep] * 1e3, color, name, percentiles)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("|e| = |x_L - x_Ld| [um]")
    axes[1].set_ylabel("u [mA]")
    axes[1].set_xlabel("t [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    return fig


def plot_theta_envelopes(result: BatchResult, cases: Cases, axes=None, percentiles=(5, 50, 95)):
    """Envelopes of theta_hat(t) against the true theta of each case (ratios for theta1, theta3)."""
    fig, axes = _axes(axes, 3, 1, figsize=(7, 7), sharex=True)
    traj, keep = result.trajectories, _stable(result)
    theta = np.asarray(cases.theta)[keep]
    est = np.asarray(traj.theta_hat)[keep]  # (n, T, 3)
    rel = [est[..., 0] / theta[:, None, 0], est[..., 1] - theta[:, None, 1], est[..., 2] / theta[:, None, 2]]
    for i, (a, values) in enumerate(zip(axes, rel)):
        _band(a, traj.t, values, _colors({"": result})[0], result.controller, percentiles)
        a.axhline(0.0 if i == 1 else 1.0, color="k", lw=0.8, ls="--", label="true value")
        a.set_ylabel(_PARAM_LABELS[i], fontsize=8)
        a.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t [s]")
    return fig


def plot_V4_bound(results: Mapping[str, BatchResult], ax=None, percentiles=(50, 95, 100)):
    """V4(t) percentiles over the stable cases against the Theorem 1 A bound."""
    fig, ax = _axes(ax, figsize=(7, 4))
    bound_drawn = False
    for (name, res), color in zip(results.items(), _colors(results)):
        traj, keep = res.trajectories, _stable(res)
        if traj is None or traj.V4 is None or not keep.any() or np.all(np.isnan(traj.V4_bound)):
            continue
        V = np.asarray(traj.V4)[keep]
        for q, style in zip(percentiles, ("-", "--", ":")):
            label = f"{name} V4 p{q}" if q < 100 else f"{name} V4 max"
            ax.plot(traj.t, np.percentile(V, q, axis=0), style, color=color, label=label)
        if not bound_drawn:
            bound = np.asarray(traj.V4_bound)
            if bound.ndim == 2:  # per case: equal where V4(0) = 0 (trajectory initialization)
                bound = bound[keep].max(axis=0)
            ax.plot(traj.t, bound, "k", lw=2, label="Theorem 1 A bound (ARC gains)")
            bound_drawn = True
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("V4")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return fig
