"""The paper's outlier rule (Sec. 3.3) pinned on point sets whose outcome is known exactly.

A point p is rejected when ``mu_p + sigma_p > mu + m_sd * sigma``: mu_p and sigma_p the mean and
population std of its distances to its k = 50 nearest other points, mu and sigma the mean and
population std of mu_p over all points, m_sd = 0.15. Points on the x axis at integer or dyadic
coordinates have distances that are exact in float64, so every number below is exact: the
comparison's strictness, k and m_sd are asserted as equalities, not within a tolerance.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from vilma_opt.config import FilterConfig, OutlierMethod
from vilma_opt.errors import DataError
from vilma_opt.filtering import (
    paper_outlier_rule,
    statistical_outlier_filter,
    tiled_statistical_outlier_filter,
)
from vilma_opt.model import Cloud


def _on_x_axis(x: list[float] | np.ndarray) -> Cloud:
    x = np.asarray(x, np.float64)
    return Cloud.from_points(np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1))


# Three far-apart pairs whose nearest-neighbour distances are 1, 3 and 2: with k = 1 each point's
# mu_p is its pair's spacing and sigma_p = 0; mu_p over all points is (1, 1, 3, 3, 2, 2).
PAIRS = _on_x_axis([0.0, 1.0, 100.0, 103.0, 200.0, 202.0])


def test_a_point_exactly_on_the_threshold_is_kept():
    """Rejected only when strictly above: mu = 2 and sigma = sqrt(2/3); with m_sd = 0 the pair
    spaced 2 sits exactly on the threshold 2 and is kept, the pair spaced 3 is rejected."""
    res = statistical_outlier_filter(PAIRS, neighbors=1, std_multiplier=0.0)
    np.testing.assert_array_equal(res.mean_distance_m, [1, 1, 3, 3, 2, 2])
    np.testing.assert_array_equal(res.std_distance_m, 0.0)
    assert res.threshold_m == 2.0
    np.testing.assert_array_equal(res.keep, [True, True, False, False, True, True])


def test_the_rule_adds_sigma_p_and_compares_strictly():
    """Straight on the rule's inputs: mu_p + sigma_p against mu + m_sd * sigma, exact numbers.

    mu_p = (1, 3, 1, 3): mu = 2, sigma = 1 (population), so m_sd = 1 puts the threshold at 3.
    The second point (3 + 0) is on it and kept; the third (1 + 2.5) is above only because its
    sigma_p counts, and rejected; a rule of mu_p alone, of mu_p - sigma_p or with ``>=`` fails.
    """
    mu_p = np.array([1.0, 3.0, 1.0, 3.0])
    sigma_p = np.array([0.0, 0.0, 2.5, 0.5])
    keep, threshold = paper_outlier_rule(mu_p, sigma_p, 1.0)
    assert threshold == 3.0
    np.testing.assert_array_equal(keep, [True, True, False, False])
    keep, threshold = paper_outlier_rule(mu_p, sigma_p, 0.0)  # threshold mu = 2
    assert threshold == 2.0
    np.testing.assert_array_equal(keep, [True, False, False, False])


def _run_and_tail() -> Cloud:
    """60 points 1/64 m apart on the x axis and four beyond it at 2, 3, 4 and 5 m (dyadic: every
    distance and every sum of distances is exact in float64)."""
    return _on_x_axis(np.concatenate([np.arange(60) / 64.0, [2.0, 3.0, 4.0, 5.0]]))


def _exact_knn_moments(x: np.ndarray, k: int) -> tuple[list[Fraction], list[Fraction]]:
    """mu_p and sigma_p^2 as exact fractions by brute force over the sorted distances."""
    xs = [Fraction(v) for v in x.tolist()]
    mu, var = [], []
    for a in xs:
        d = sorted(abs(a - b) for b in xs)[1 : k + 1]  # the point itself (0) excluded
        m = sum(d) / k
        mu.append(m)
        var.append(sum((v - m) ** 2 for v in d) / k)
    return mu, var


@pytest.mark.parametrize("tiled", [False, True])
def test_defaults_are_the_papers_k_50_and_m_sd_0_15(tiled):
    """The defaults use k = 50 and m_sd = 0.15 (Sec. 3.3), against the rule in exact fractions.

    mu_p is the exact 50-neighbour mean correctly rounded (a sum of dyadic distances is exact, one
    division rounds); sigma_p within 1e-12 (a square root); the threshold mu + 0.15 sigma within
    4e-16 (exact moments, then one multiply-add). The tail and the run's first 7 and last 7
    points are rejected (46 of 64 kept); k = 49 keeps 48, m_sd = 1.15 keeps 60, and k = 49 or 51
    moves every mu_p by more than 3e-3.
    """
    cloud = _run_and_tail()
    x = cloud.points_xyz[:, 0]
    run = tiled_statistical_outlier_filter if tiled else statistical_outlier_filter
    res = run(cloud)
    mu, var = _exact_knn_moments(x, 50)
    np.testing.assert_array_equal(res.mean_distance_m, [float(m) for m in mu])
    np.testing.assert_allclose(
        res.std_distance_m, [float(v) ** 0.5 for v in var], rtol=1e-12, atol=1e-15
    )
    n = len(mu)
    mean = sum(mu) / n
    sigma = float(sum((m - mean) ** 2 for m in mu) / n) ** 0.5
    assert res.threshold_m == pytest.approx(float(mean) + 0.15 * sigma, rel=4e-16, abs=0)
    exact_keep = [
        float(m) + float(v) ** 0.5 <= float(mean) + 0.15 * sigma for m, v in zip(mu, var)
    ]
    np.testing.assert_array_equal(res.keep, exact_keep)
    assert res.keep.sum() == 46 and not res.keep[60:].any()
    assert FilterConfig().outlier_neighbors == 50
    assert FilterConfig().outlier_std_multiplier == 0.15


@pytest.mark.parametrize("run", [statistical_outlier_filter, tiled_statistical_outlier_filter])
def test_more_points_than_neighbours_are_needed(run):
    """The rule needs k + 1 points (k others each); k points are refused with both numbers."""
    with pytest.raises(DataError, match="needs more than 5 points, the cloud has 5"):
        run(_on_x_axis(np.arange(5.0)), neighbors=5)
    res = run(_on_x_axis(np.arange(6.0)), neighbors=5)  # k + 1 points: judged
    assert res.keep.shape == (6,)
    assert res.method is OutlierMethod.PAPER_KDTREE
