"""The paired comparison of two controllers: against the t-interval of the case-wise differences."""

import numpy as np
import pytest
from scipy import stats

import ehs_jax as ej


def _paired_samples(n=400, shift=0.3, seed=0):
    rng = np.random.default_rng(seed)
    plant = rng.lognormal(0.0, 1.0, n) * 10.0  # a case effect far larger than the difference
    a = plant + rng.normal(0.0, 1.0, n)
    b = plant + shift + rng.normal(0.0, 1.0, n)
    return a, b


def test_the_difference_interval_is_the_t_interval_of_the_pairs():
    # paired resampling sees only the case-wise differences: its interval is the t-interval's
    # width; an unpaired bootstrap would carry the case effect and be ~20x wider
    a, b = _paired_samples()
    cmp = ej.paired_comparison(a, b, level=0.95, seed=1)
    d = a - b
    half = stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)
    assert cmp.n == d.size and cmp.n_excluded == 0
    assert cmp.difference == pytest.approx(d.mean(), rel=1e-12)
    low, high = cmp.difference_ci
    assert low < d.mean() < high
    assert (high - low) == pytest.approx(2 * half, rel=0.15)
    assert cmp.ratio == pytest.approx(a.mean() / b.mean(), rel=1e-12)
    assert cmp.ratio_ci[0] < cmp.ratio < cmp.ratio_ci[1]


def test_the_interval_covers_the_true_shift_at_about_its_level():
    hits = 0
    for seed in range(40):
        a, b = _paired_samples(n=100, seed=seed)
        low, high = ej.paired_comparison(a, b, level=0.9, n_resamples=1999, seed=seed).difference_ci
        hits += low <= -0.3 <= high
    assert 30 <= hits <= 40  # 36 expected at 90 %; a binomial(40, 0.9) lies in [30, 40] with p > 0.99


def test_failed_cases_are_left_out_and_counted():
    a, b = _paired_samples(n=50)
    a[3], b[7] = np.nan, np.inf
    valid = np.ones(50, bool)
    valid[11] = False
    cmp = ej.paired_comparison(a, b, valid=valid)
    keep = np.ones(50, bool)
    keep[[3, 7, 11]] = False
    assert (cmp.n, cmp.n_excluded) == (47, 3)
    assert cmp.mean_a == pytest.approx(a[keep].mean(), rel=1e-12)
    assert cmp.as_dict()["difference_ci"] == list(cmp.difference_ci)


def test_identical_or_proportional_samples_give_point_intervals():
    a = np.linspace(1.0, 2.0, 20)
    same = ej.paired_comparison(a, a)
    assert same.difference_ci == (0.0, 0.0) and same.ratio == 1.0
    half = ej.paired_comparison(a, 2 * a)  # every resample has ratio 1/2
    assert half.ratio_ci[0] == pytest.approx(0.5, rel=1e-12) and half.ratio_ci[1] == pytest.approx(0.5, rel=1e-12)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="same cases"):
        ej.paired_comparison(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="level"):
        ej.paired_comparison(np.ones(3), np.ones(3), level=1.5)
    with pytest.raises(ValueError, match="at least 2"):
        ej.paired_comparison(np.array([1.0, np.nan]), np.array([1.0, 2.0]))
