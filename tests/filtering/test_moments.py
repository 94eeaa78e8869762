"""Exact moments (the outlier rule's mu and sigma) on values whose moments are known exactly.

:class:`ExactMoments` promises the exact sum and sum of squares, so its mean is the correctly
rounded exact mean and its standard deviation the rounded root of the exact population variance,
whatever the grouping. Each case below is one a float64 accumulation gets wrong or one the
implementation could lose (a value alone, a mantissa with an empty low half, a cancellation),
and each is asserted with ``==``: exactness is the property, so there is no tolerance.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from vilma_opt.errors import DataError
from vilma_opt.filtering.moments import ExactMoments


def _moments(*groups) -> ExactMoments:
    m = ExactMoments()
    for g in groups:
        m.add(np.asarray(g, np.float64))
    return m


def test_no_values_give_nan_and_empty_groups_change_nothing():
    """Nothing to average: NaN, not 0 (a threshold of 0 would reject every point)."""
    empty = _moments([])
    assert empty.n == 0 and math.isnan(empty.mean()) and math.isnan(empty.std())
    assert math.isnan(empty.threshold(0.15))
    m = _moments([], [0.5, 1.5], [])
    assert (m.n, m.mean(), m.std()) == (2, 1.0, 0.5)


def test_equal_values_have_zero_spread_exactly():
    """Equal values: the mean is the value and sigma exactly 0, so the threshold is mu itself.

    0.25 and 1.5 have mantissas whose low 26 bits are zero (a sum of only high halves).
    """
    for v in (0.25, 1.5, 0.1):
        m = _moments(np.full(7, v))
        assert (m.mean(), m.std()) == (v, 0.0)
        assert m.threshold(0.15) == v


def test_a_single_value_counts_and_groups_of_one_equal_the_whole():
    """One value is a sample of one (mean itself, std 0); adding values one by one is adding them
    together, bit for bit, and also equals numpy's population std here within 1 ulp."""
    assert (_moments([0.375]).mean(), _moments([0.375]).std()) == (0.375, 0.0)
    x = np.array([0.5, 0.125, 3.0, 0.75, 1.0, 2.5])
    one_by_one = _moments(*[[v] for v in x])
    whole = _moments(x)
    assert one_by_one.n == whole.n == 6
    assert (one_by_one.mean(), one_by_one.std()) == (whole.mean(), whole.std())
    assert whole.mean() == float(sum(Fraction(v) for v in x) / 6) == x.mean()  # dyadic: exact
    assert whole.std() == pytest.approx(x.std(), rel=2.3e-16, abs=0)


@pytest.mark.parametrize(
    ("values", "exact_mean"),
    [
        ([2.0**53, 1.0, -(2.0**53)], Fraction(1, 3)),  # float64 summation gives 0
        ([1.0 + 2.0**-52, -1.0], Fraction(1, 2**53)),  # high halves cancel, low halves do not
        ([1.0 + 2.0**-26, -1.0], Fraction(1, 2**27)),  # high halves leave 1, low halves 0
        ([1.0, 1.0 + 2.0**-52], Fraction(2**53 + 1, 2**53)),  # a tie: rounds to even, 1.0
    ],
)
def test_the_mean_is_the_exact_mean_correctly_rounded(values, exact_mean):
    m = _moments(values)
    assert m.mean() == float(exact_mean)
    assert _moments(values[::-1]).mean() == m.mean()


def test_the_std_is_the_root_of_the_exact_variance():
    """(1, 3): variance exactly 1. (0, 1, 2): 2/3, whose root rounds to the float nearest
    sqrt(2/3) (checked between neighbouring floats in exact arithmetic)."""
    assert _moments([1.0, 3.0]).std() == 1.0
    s = _moments([0.0, 1.0, 2.0]).std()
    lo, hi = Fraction(np.nextafter(s, 0)), Fraction(np.nextafter(s, np.inf))
    mid_lo, mid_hi = (lo + Fraction(s)) / 2, (Fraction(s) + hi) / 2
    assert mid_lo**2 < Fraction(2, 3) < mid_hi**2


def test_threshold_is_mean_plus_multiplier_times_std():
    """Sec. 3.3's mu + m_sd * sigma on (1, 3): 2 + m_sd, exactly for dyadic m_sd."""
    m = _moments([1.0, 3.0])
    assert m.threshold(0.25) == 2.25
    assert m.threshold(0.0) == 2.0
    assert m.threshold(2) == 4.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_distance_is_refused_by_name(bad):
    m = ExactMoments()
    with pytest.raises(DataError, match="^outlier removal: a neighbour distance is not finite$"):
        m.add(np.array([1.0, bad]))
    assert m.n == 0  # nothing half-added


def _exact_var(values: np.ndarray) -> Fraction:
    """The exact population variance as a fraction."""
    xs = [Fraction(v) for v in values.tolist()]
    mean = sum(xs) / len(xs)
    return sum((v - mean) ** 2 for v in xs) / len(xs)


def _is_rounded_root(s: float, var: Fraction) -> bool:
    """s is the float64 nearest sqrt(var): var lies between the squares of the midpoints."""
    lo, hi = Fraction(np.nextafter(s, 0)), Fraction(np.nextafter(s, np.inf))
    return ((lo + Fraction(s)) / 2) ** 2 < var < ((Fraction(s) + hi) / 2) ** 2


def test_the_std_stays_exact_when_the_mean_dwarfs_the_spread():
    """Values 1000 +- 1 mm: mean^2 / variance ~ 1e12, where s2 / n - mean^2 loses 12 digits in
    float64 (numpy's two-pass std keeps ~1e-13 here; a sum of squares off by one rounding per
    value would be off by ~1e-4). The exact sums give the correctly rounded root."""
    x = 1000.0 + np.random.default_rng(4).normal(0.0, 1e-3, 300)
    var = _exact_var(x)
    s = _moments(x).std()
    assert _is_rounded_root(s, var)
    assert s == pytest.approx(x.std(), rel=1e-9)


def test_float32_and_integer_values_are_taken_as_their_float64_values():
    """Distances may come as float32 (the grid search) or integers: the moments are those of the
    same numbers in float64, exactly (the square splitting is float64 arithmetic)."""
    x32 = (1000.0 + np.random.default_rng(6).normal(0.0, 0.01, 200)).astype(np.float32)
    a, b = ExactMoments(), ExactMoments()
    a.add(x32)  # as given, not through _moments (which converts first)
    b.add(x32.astype(np.float64))
    assert (a.mean(), a.std()) == (b.mean(), b.std())
    assert _is_rounded_root(a.std(), _exact_var(x32.astype(np.float64)))
    ints = ExactMoments()
    ints.add(np.array([3, 7, 7, 11]))
    assert (ints.mean(), ints.std()) == (7.0, 8.0**0.5)


def test_sums_are_exact_for_subnormal_negative_and_far_apart_values():
    """The binned integer sums are the exact sums (in units of 2**-1126): subnormals and signs
    in the sum, values 2**-470 to 2**470 in the sum of squares."""
    x = np.array([5e-324, -1e-310, 2.0**-1000, -3.0, 0.1, -0.0, 2.0**1000, -(2.0**1000)])
    m = ExactMoments()
    m.add(x)
    assert Fraction(m.s1, 2**1126) == sum(Fraction(v) for v in x.tolist())
    y = np.array([2.0**-470, -(2.0**470), 0.1, -0.3, 1.0 + 2.0**-52])
    m = ExactMoments()
    m.add(y)
    assert Fraction(m.s2, 2**1126) == sum(Fraction(v) ** 2 for v in y.tolist())
