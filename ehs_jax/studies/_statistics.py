"""Paired comparisons of two controllers over the same cases, with bootstrap confidence intervals.

Two controllers run on the same cases give paired samples of a metric (e.g.
rms_e per case).  Their difference is then estimated case by case, which
removes the spread between plants from the comparison: "ARC beats AC" becomes
a mean difference with an interval.  The intervals are SciPy's paired
bootstrap (``scipy.stats.bootstrap(..., paired=True)``, BCa).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
from jax.typing import ArrayLike

__all__ = ["PairedComparison", "paired_comparison"]


class PairedComparison(NamedTuple):
    """Controller a against controller b on the same cases (host floats, the metric's units).

    n: the pairs compared (cases where both values are finite and valid);
    n_excluded: the other cases (a failed run on either side).
    mean_a, mean_b: the means over the n pairs.
    difference, difference_ci: mean(a - b) and its bootstrap interval.
    ratio, ratio_ci: mean(a) / mean(b) and its bootstrap interval (< 1: a lower).
    level: the intervals' confidence level.
    """

    n: int
    n_excluded: int
    mean_a: float
    mean_b: float
    difference: float
    difference_ci: tuple[float, float]
    ratio: float
    ratio_ci: tuple[float, float]
    level: float

    def as_dict(self) -> dict:
        """A JSON-ready dict (intervals as [low, high])."""
        out = self._asdict()
        out["difference_ci"], out["ratio_ci"] = list(self.difference_ci), list(self.ratio_ci)
        return out


def _interval(data: tuple, statistic, *, level: float, n_resamples: int, seed: int) -> tuple[float, float]:
    from scipy import stats

    value = float(statistic(*data, axis=-1))
    if all(np.ptp(x) == 0 for x in data):  # no spread to resample: the interval is the point
        return value, value
    # BCa's acceleration is undefined for degenerate resamples: SciPy then warns and returns NaN
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        warnings.simplefilter("ignore", category=stats.DegenerateDataWarning)
        for method in ("BCa", "percentile"):  # BCa is NaN where the resampled statistic does not vary
            res = stats.bootstrap(data, statistic, paired=True, vectorized=True, n_resamples=n_resamples,
                                  confidence_level=level, method=method, rng=np.random.default_rng(seed))
            low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
            if np.isfinite(low) and np.isfinite(high):
                break
    return low, high


def _mean_difference(x, y, axis=-1):
    return np.mean(x - y, axis=axis)


def _ratio_of_means(x, y, axis=-1):
    return np.mean(x, axis=axis) / np.mean(y, axis=axis)


def paired_comparison(a: ArrayLike, b: ArrayLike, *, valid: ArrayLike | None = None, level: float = 0.95,
                      n_resamples: int = 9999, seed: int = 0) -> PairedComparison:
    """Compare a metric of two controllers case by case: mean difference and ratio, with paired bootstrap intervals.

    Args:
      a, b: (n,) the metric of controllers a and b on the same n cases (e.g.
        ``BatchResult.metrics.rms_e`` of two runs on one :class:`~ehs_jax.Cases`).
      valid: optional (n,) bool, the cases to compare (e.g. neither run
        failed); non-finite values are always left out.
      level: confidence level of the intervals.
      n_resamples, seed: of the bootstrap (the same seed gives the same intervals).
    Returns:
      :class:`PairedComparison`.
    Raises:
      ValueError: for arrays of different shapes, a level outside (0, 1), or fewer than 2 pairs.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(f"a and b must be 1-D arrays over the same cases, got shapes {a.shape} and {b.shape}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level!r}")
    keep = np.isfinite(a) & np.isfinite(b)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != a.shape:
            raise ValueError(f"valid must have shape {a.shape}, got {valid.shape}")
        keep &= valid
    n = int(keep.sum())
    if n < 2:
        raise ValueError(f"a paired comparison needs at least 2 pairs with finite values, got {n}")
    x, y = a[keep], b[keep]
    opts = dict(level=level, n_resamples=n_resamples, seed=seed)
    return PairedComparison(
        n=n, n_excluded=int(a.size - n), mean_a=float(np.mean(x)), mean_b=float(np.mean(y)),
        difference=float(_mean_difference(x, y)), difference_ci=_interval((x, y), _mean_difference, **opts),
        ratio=float(_ratio_of_means(x, y)), ratio_ci=_interval((x, y), _ratio_of_means, **opts), level=level)
