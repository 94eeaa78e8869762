"""The Sec. 3.3 filters: the sin(theta) score's fractions and the paper's outlier rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vilma_opt.config import FilterConfig, OutlierMethod, ReconstructMode, SinScore
from vilma_opt.filtering import (
    filter_cloud,
    knn_distance_stats_grid,
    knn_distance_stats_kdtree,
    sin_theta_filter,
    statistical_outlier_filter,
)
from vilma_opt.model import Cloud, ThetaSeries
from vilma_opt.reconstruct import reconstruct
from vilma_opt.testing.analytic import analytic_capture, constant_speed, pushed_motion, small_device


@pytest.fixture(scope="module")
def rolling():
    """Four whole turns at one turn per second, 401 beams: 152,000 points."""
    dev = small_device(beams=401)
    ac = analytic_capture(constant_speed(1.0), 4.0, device=dev, noise_m=0.001)
    truth = ac.truth()
    return reconstruct(ac.capture, truth, dev, ReconstructMode.PER_POINT), truth


def _reference_score(values: np.ndarray, score: SinScore, limit: float = 1.0) -> np.ndarray:
    """The text as a loop: add sin(theta) to S; S >= 1 accepts and resets S to 0."""
    total, keep = 0.0, np.zeros(values.size, bool)
    for i, v in enumerate(values):
        total += abs(v) if score is SinScore.ABS else v
        if score is SinScore.CLAMPED:
            total = max(0.0, total)
        if total >= limit:
            keep[i], total = True, 0.0
    return keep


@pytest.mark.parametrize("score", list(SinScore))
def test_sin_score_is_the_texts_loop(score):
    t = np.linspace(0, 3, 4000)
    theta = ThetaSeries(t_s=t, theta_rad=5.0 * t + 0.3 * np.sin(7 * t))
    cloud = Cloud.from_points(np.zeros((t.size, 3)), t_s=t)
    keep = sin_theta_filter(cloud, theta, score=score)
    np.testing.assert_array_equal(keep, _reference_score(np.sin(theta.theta_rad), score))


def test_sin_score_fractions_on_whole_turns(rolling):
    """Measured on four whole turns (the simulator's scenes: see the slow test below):

    abs keeps 40.5 %, the paper's "about 40 %" (expected: the mean over theta of
    1 / ceil(1 / |sin theta|) = 0.4047); clamped 20.2 %, all in the first half of each turn; the
    literal signed score 5.1 %, nearly all in the first half turn (S then sinks by ~2/pi per point
    through every negative half turn and climbs back only to about 0 in the next).
    """
    cloud, truth = rolling
    th = np.linspace(0, 2 * math.pi, 1_000_001)[:-1]
    expected = np.mean(1.0 / np.ceil(1.0 / np.maximum(np.abs(np.sin(th)), 1e-12)))
    assert expected == pytest.approx(0.4047, abs=5e-4)
    kept = {s: sin_theta_filter(cloud, truth, score=s).mean() for s in SinScore}
    assert kept[SinScore.ABS] == pytest.approx(expected, abs=0.005)  # measured 0.4047
    assert kept[SinScore.CLAMPED] == pytest.approx(expected / 2, abs=0.005)  # measured 0.2025
    assert kept[SinScore.SIGNED] < 0.1  # measured 0.051
    signed = sin_theta_filter(cloud, truth, score=SinScore.SIGNED)
    assert np.mean(cloud.t_s[signed] < 0.5) > 0.9  # the first half turn


def test_sin_score_removes_the_points_near_the_vertical(rolling):
    """'Most filtered points reside near PTF position': removed points gather at vertical scan planes."""
    cloud, truth = rolling
    keep = sin_theta_filter(cloud, truth)
    s = np.abs(np.sin(truth.interpolate(cloud.t_s)))
    near_vertical, near_flat = s < 0.25, s > 0.5
    assert keep[near_flat].mean() == pytest.approx(0.5, abs=0.01)  # one in two
    assert keep[near_vertical].mean() < 0.2
    cos = np.cos(truth.interpolate(cloud.t_s))
    removed_upside_down = np.mean(cos[~keep & near_vertical] < 0)
    assert removed_upside_down == pytest.approx(0.5, abs=0.05)  # PTF and zenith-up alike


def _brute_force_paper_rule(points: np.ndarray, k: int, m_sd: float):
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    d = np.sort(d, axis=1)[:, 1 : k + 1]
    mu_p, sigma_p = d.mean(axis=1), d.std(axis=1)
    threshold = mu_p.mean() + m_sd * mu_p.std()
    return mu_p, sigma_p, ~(mu_p + sigma_p > threshold)


@pytest.mark.parametrize(
    ("engine", "rtol"), [("scipy", 1e-12), ("open3d", 1e-12), ("octree", 1e-12)]
)
def test_paper_rule_equals_brute_force(engine, rtol):
    """Every engine's distances are float64-exact (open3d's float32 candidates are recomputed in
    float64), so mu_p equals the brute force's to its summation order, decisions unchanged."""
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.normal(5, 1, (700, 3)), rng.uniform(-3, 13, (60, 3))])
    mu, sigma = knn_distance_stats_kdtree(pts, 50, engine=engine)
    mu_p, sigma_p, keep = _brute_force_paper_rule(pts, 50, 0.15)
    np.testing.assert_allclose(mu, mu_p, rtol=rtol)
    np.testing.assert_allclose(sigma, sigma_p, rtol=100 * rtol, atol=1e-9)
    res = statistical_outlier_filter(Cloud.from_points(pts), neighbors=50, std_multiplier=0.15)
    assert res.method is OutlierMethod.PAPER_KDTREE  # the default
    np.testing.assert_array_equal(res.keep, keep)
    assert res.keep[700:].mean() < 0.1  # the scattered points are the outliers


def test_open3d_rule_differs_from_the_papers():
    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.normal(0, 1, (3000, 3)), rng.uniform(-8, 8, (100, 3))])
    cloud = Cloud.from_points(pts)
    o3d_res = statistical_outlier_filter(
        cloud, method=OutlierMethod.OPEN3D, neighbors=50, std_multiplier=0.15
    )
    paper = statistical_outlier_filter(
        cloud, method=OutlierMethod.PAPER_KDTREE, neighbors=50, std_multiplier=0.15
    )
    # Open3D: mean distance over k neighbours counting the point itself, keep mu < mean + r * std
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pts).query(pts, k=50)
    mean = d.mean(axis=1)
    expected = mean < mean.mean() + 0.15 * mean.std(ddof=1)
    assert (o3d_res.keep == expected).mean() > 0.999
    assert abs(o3d_res.keep.mean() - paper.keep.mean()) > 0.05


def test_open3d_result_is_a_mask_and_says_it_has_no_threshold():
    """Open3D's rule gives a boolean keep mask (one that selects points, not a 0/1 float array),
    no mu_p, sigma_p or threshold of ours (NaN, not None: the report writes it as a number) and
    names its method; the far point of this cluster is the one rejected."""
    pts = np.concatenate([np.random.default_rng(5).normal(0, 0.1, (200, 3)), [[5.0, 5.0, 5.0]]])
    res = statistical_outlier_filter(
        Cloud.from_points(pts), method=OutlierMethod.OPEN3D, neighbors=10, std_multiplier=1.0
    )
    assert res.keep.dtype == np.bool_ and res.keep.shape == (201,)
    assert not res.keep[200] and res.keep[:200].mean() > 0.8
    assert res.mean_distance_m is None and res.std_distance_m is None
    assert isinstance(res.threshold_m, float) and math.isnan(res.threshold_m)
    assert res.method is OutlierMethod.OPEN3D


def test_grid_neighbours_are_a_subset_and_mostly_agree(rolling):
    """The scan grid's candidates are a subset, so its mu_p is never below the exact one.

    Agreement with the exact decisions is limited because, in this geometry, a point's nearest
    neighbours often lie in far-away profiles: profiles pile up near the wheel's contact point
    (the instant centre of rotation) and profile lines cross on the walls within a turn.
    Measured on this cloud: 87.0 % identical decisions (81 % at 9 M points with 8534 beams, see
    benchmarks/results/filter.md).
    """
    cloud, _ = rolling
    exact_mu, _ = knn_distance_stats_kdtree(cloud.points_xyz, 50, engine="scipy")
    grid_mu, _ = knn_distance_stats_grid(cloud, 50)
    assert np.all(grid_mu >= exact_mu * (1 - 1e-5))  # float32 distances in the grid search
    exact = statistical_outlier_filter(cloud, method=OutlierMethod.PAPER_KDTREE)
    grid = statistical_outlier_filter(cloud, method=OutlierMethod.PAPER_GRID)
    assert (grid.keep == exact.keep).mean() > 0.85


def test_grid_search_needs_the_grid():
    with pytest.raises(Exception, match="profile and beam index"):
        knn_distance_stats_grid(
            Cloud.from_points(np.random.default_rng(0).normal(size=(100, 3))), 50
        )


def test_filter_cloud_chains_the_steps():
    dev = small_device(beams=301)
    ac = analytic_capture(pushed_motion(), 3.0, device=dev, noise_m=0.001)
    truth = ac.truth()
    cloud = reconstruct(ac.capture, truth, dev, ReconstructMode.PER_POINT)
    out = filter_cloud(cloud, truth, FilterConfig())
    np.testing.assert_array_equal(out.sin_keep, sin_theta_filter(cloud, truth))
    assert not np.any(out.keep & ~out.sin_keep)
    survivors = cloud.select(out.sin_keep)
    step2 = statistical_outlier_filter(survivors)
    np.testing.assert_array_equal(out.keep[out.sin_keep], step2.keep)
    assert len(out.cloud) == out.keep.sum()
    off = filter_cloud(cloud, truth, FilterConfig(enabled=False))
    assert off.keep.all() and len(off.cloud) == len(cloud)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["hallway", "carpark"])
def test_sin_score_fractions_on_simulated_scenes(scene):
    """Simulated 12 s (2001 beams), rebuilt with the paper's own estimate.

    Measured: abs keeps 36.8 % (hallway) and 37.3 % (car park), a little under 40 % because the
    wheel rests upright (sin theta = 0) before its first push; signed 2.3-2.6 %; clamped about
    half of abs (18.1 %, 19.5 %). Asserted: abs within 33-43 %, signed under 5 %, clamped
    40-60 % of abs.
    """
    from vilma_opt.estimate import estimate_theta
    from vilma_opt.testing.simulated import simulate_scene, with_geometric_r2

    sim, device = simulate_scene(scene, 12.0, 2001)
    theta = estimate_theta(sim.capture, with_geometric_r2(device)).theta
    cloud = reconstruct(sim.capture, theta, device, ReconstructMode.PER_POINT)
    kept = {s: sin_theta_filter(cloud, theta, score=s).mean() for s in SinScore}
    assert 0.33 < kept[SinScore.ABS] < 0.43
    assert kept[SinScore.SIGNED] < 0.05
    assert 0.4 < kept[SinScore.CLAMPED] / kept[SinScore.ABS] < 0.6
