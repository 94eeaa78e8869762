"""The octree engine (vilma_opt.filtering.octree) against a brute-force search, bit for bit.

The brute force computes every pairwise distance in the engines' float64 formula
``sqrt((dx^2 + dy^2) + dz^2)``, sorts each row and takes numpy's mean and std of the nearest
k (``distance_stats``): what the paper's rule reads. The octree must give exactly those numbers
on random sets and on the sets that break grid searches: duplicates (more copies than k),
collinear and coplanar points (ties), points exactly on the octree's cell boundaries, isolated
points far from everything, densities 10^4 apart side by side, large coordinate offsets.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.hypothesis_profiles import examples
from vilma_opt.errors import DataError
from vilma_opt.filtering import octree
from vilma_opt.filtering.knn import KnnIndex, distance_stats, knn_distance_stats_kdtree
from vilma_opt.filtering.octree import knn_self_stats


def brute(points: np.ndarray, neighbors: int, n_queries: int | None = None):
    """(mean, std, (k+1)-th distance) of the first n_queries points by all pairwise distances."""
    p = np.asarray(points, np.float64)
    q = p[: p.shape[0] if n_queries is None else n_queries]
    e = [p[None, :, a] - q[:, None, a] for a in range(3)]
    d = np.sqrt((e[0] * e[0] + e[1] * e[1]) + e[2] * e[2])
    d.sort(axis=1)
    d = d[:, : neighbors + 1]
    mean, std = distance_stats(d[:, 1:])
    return mean, std, d[:, -1]


def assert_same(got, want):
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


def lattice_on_cell_boundaries() -> np.ndarray:
    """A lattice whose every point lies exactly on octree cell faces, edges and corners.

    Two corner points fix the bounding cube's side at (2**21 - 1) * 2**-20, so the grid's cell is
    h = 2**-20 exactly; the lattice's spacing 2**-14 is 64 cells, a level-6 cell side, and its
    coordinates are exact binary fractions: every point sits on cell boundaries of levels 0-6.
    """
    side = (2**21 - 1) * 2.0**-20
    i = np.arange(9) * 2.0**-14 + 0.25  # 0.25 m = 2**18 cells: a boundary at every level
    grid = np.stack(np.meshgrid(i, i, i[:4], indexing="ij"), -1).reshape(-1, 3)
    return np.concatenate([grid, [[0.0, 0.0, 0.0], [side, side, side]]])


def adversarial_sets() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    t = np.linspace(0.0, 1.0, 400)
    plane = np.c_[rng.random((1500, 2)) * 4.0, np.zeros(1500)]
    return {
        "uniform": rng.random((2000, 3)),
        "duplicates": np.concatenate(
            [np.repeat(rng.random((25, 3)), 70, axis=0), np.repeat(rng.random((3, 3)), 5, axis=0)]
        ),
        "all_identical": np.full((60, 3), 3.25),
        "collinear_equal_steps": np.c_[t, np.zeros_like(t), np.zeros_like(t)],
        "collinear_diagonal": np.c_[t, 2.0 * t, -3.0 * t] + 0.1,
        "cell_boundaries": lattice_on_cell_boundaries(),
        "plane_with_far_outliers": np.concatenate(
            [plane, [[2.0, 2.0, 30.0], [-50.0, 0.0, 1.0], [2.0, 2.0, 0.5]]]
        ),
        "dense_next_to_sparse": np.concatenate(
            [rng.normal(0.0, 1e-4, (1200, 3)), rng.uniform(-2.0, 2.0, (500, 3))]
        ),
        "utm_offsets": rng.normal(0.0, 2.0, (1500, 3)) + [512_345.678, 5_432_109.876, 312.5],
        "profile_lines": np.concatenate(  # a scanner's profiles: dense lines 1 cm apart
            [np.c_[np.full(300, 0.01 * j), np.linspace(-1, 1, 300), np.zeros(300)]
             for j in range(8)]
        ),
    }


@pytest.mark.parametrize("name", list(adversarial_sets()))
def test_equals_brute_force(name):
    pts = adversarial_sets()[name]
    assert_same(knn_self_stats(pts, 50), brute(pts, 50))


@pytest.mark.parametrize("neighbors", [1, 7, 8, 9, 50, 127, 128, 129, 200])
def test_summation_order_is_numpys_for_any_k(neighbors):
    """numpy sums pairwise (plain below 8 values, 8 accumulators to 128, halves above): mean and
    std equal numpy's bit for bit whichever branch k falls in."""
    rng = np.random.default_rng(neighbors)
    pts = np.exp(rng.normal(0.0, 1.0, (700, 3)))  # distances over several binary exponents
    assert_same(knn_self_stats(pts, neighbors), brute(pts, neighbors))


def test_the_first_queries_only_and_the_rest_as_candidates():
    pts = adversarial_sets()["plane_with_far_outliers"]
    assert_same(knn_self_stats(pts, 30, n_queries=100), brute(pts, 30, n_queries=100))
    empty = knn_self_stats(pts, 30, n_queries=0)
    assert all(v.shape == (0,) for v in empty)


@pytest.mark.parametrize("name", ["dense_next_to_sparse", "few_copies"])
def test_every_search_path_is_taken_and_exact(monkeypatch, name):
    """Small leaves force the parent-block search and, with no room there, the best-first walk;
    each path alone gives the brute force's numbers. "few_copies": 30 copies of each of 40
    points (more than a node's scan size, fewer than k + 1), so the walk meets level-0 nodes
    that cannot be split."""
    rng = np.random.default_rng(5)
    sets = {**adversarial_sets(), "few_copies": np.repeat(rng.random((40, 3)), 30, axis=0)}
    pts = sets[name]
    want = brute(pts, 50)
    walked = []
    walk = octree._best_first

    def counting(sorted_pts, key, lo, h, tol, queries, *args):
        walked.append(int(queries.size))
        return walk(sorted_pts, key, lo, h, tol, queries, *args)

    monkeypatch.setattr(octree, "_best_first", counting)
    for leaf, parent in ((512, 2048), (60, 240), (60, 0)):
        monkeypatch.setattr(octree, "LEAF_CANDIDATES", leaf)
        monkeypatch.setattr(octree, "PARENT_CANDIDATES", parent)
        walked.clear()
        assert_same(knn_self_stats(pts, 50), want)
    assert sum(walked) > len(pts) // 2  # the last: most points walk the tree


def test_through_the_engine_option_with_queries():
    """engine="octree" of knn_distance_stats_kdtree, with unsorted and repeated query indices,
    equals scipy's float64 tree."""
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.normal(5, 1, (900, 3)), rng.uniform(-3, 13, (60, 3))])
    queries = np.array([5, 950, 3, 5, 700, 0])
    for q in (None, queries):
        a = knn_distance_stats_kdtree(pts, 50, queries=q, engine="octree")
        b = knn_distance_stats_kdtree(pts, 50, queries=q, engine="scipy")
        assert_same(a, b)
    few = knn_distance_stats_kdtree(pts[:30], 50, engine="octree")  # fewer than k + 1: inf
    assert np.all(np.isinf(few[0]))


def test_bad_input_is_refused():
    pts = np.random.default_rng(0).random((100, 3))
    with pytest.raises(DataError, match="needs 51 points, the set has 40"):
        knn_self_stats(pts[:40], 50)
    bad = pts.copy()
    bad[7, 1] = np.nan
    with pytest.raises(DataError, match="finite coordinates"):
        knn_self_stats(bad, 50)
    with pytest.raises(ValueError, match="n_queries"):
        knn_self_stats(pts, 50, n_queries=101)
    with pytest.raises(ValueError, match="unknown nearest-neighbour engine 'kd'"):
        KnnIndex(pts, "kd")


def test_progress_reaches_the_total(monkeypatch):
    monkeypatch.setattr(octree, "PROGRESS_POINTS", 300)
    pts = adversarial_sets()["uniform"]
    ticks = []
    knn_self_stats(pts, 20, n_queries=1500, progress=lambda d, t: ticks.append((d, t)))
    assert len(ticks) >= 5 and ticks[-1] == (1500, 1500)
    assert all(a[0] <= b[0] for a, b in zip(ticks, ticks[1:]))


@st.composite
def clouds(draw):
    """Mixtures of what breaks grids: lattices, duplicates, clusters, lines, scattered points."""
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    parts = []
    for kind in draw(st.lists(st.sampled_from(range(5)), min_size=1, max_size=4)):
        n = int(rng.integers(10, 400))
        scale = 10.0 ** rng.uniform(-4, 2)
        centre = rng.normal(0, 10, 3)
        if kind == 0:
            parts.append(centre + rng.normal(0, scale, (n, 3)))
        elif kind == 1:  # a lattice at a power-of-two spacing (exact cell boundaries)
            m = max(2, round(n ** (1 / 3)))
            i = np.arange(m) * 2.0 ** np.floor(np.log2(scale))
            parts.append(np.stack(np.meshgrid(i, i, i, indexing="ij"), -1).reshape(-1, 3))
        elif kind == 2:  # repeated points
            parts.append(np.repeat(centre + rng.normal(0, scale, (max(1, n // 40), 3)), 40, axis=0))
        elif kind == 3:  # a line
            parts.append(centre + np.outer(np.linspace(0, scale, n), rng.normal(0, 1, 3)))
        else:
            parts.append(rng.uniform(-100, 100, (n, 3)))
    pts = np.concatenate(parts)
    k = draw(st.integers(1, min(60, pts.shape[0] - 1)))
    return pts, k


@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(clouds())
def test_equals_scipy_on_random_mixtures(case):
    pts, k = case
    d = KnnIndex(pts, "scipy").query(pts, k + 1)
    mean, std = distance_stats(d[:, 1:])
    assert_same(knn_self_stats(pts, k), (mean, std, d[:, -1]))


@pytest.mark.parametrize("name", ["uniform", "duplicates", "cell_boundaries", "utm_offsets"])
def test_index_for_any_query_points_equals_scipy(name):
    """KnnIndex(engine="octree") (best-first walks) for query points in the set, near it and far
    outside its bounding box, and for a set smaller than k + 1 (rows padded with inf)."""
    pts = adversarial_sets()[name]
    rng = np.random.default_rng(11)
    span = pts.max(axis=0) - pts.min(axis=0) + 1.0
    near = pts[:50] + rng.normal(0, 1e-3, (50, 3))
    far = pts.mean(axis=0) + 3 * span * rng.normal(size=(20, 3))
    queries = np.concatenate([pts[::7], near, far])
    for kq in (1, 51):
        np.testing.assert_array_equal(
            KnnIndex(pts, "octree").query(queries, kq), KnnIndex(pts, "scipy").query(queries, kq)
        )
    few = KnnIndex(pts[:10], "octree").query(queries[:5], 51)
    np.testing.assert_array_equal(few, KnnIndex(pts[:10], "scipy").query(queries[:5], 51))
    assert np.isinf(few[:, 10:]).all() and np.isfinite(few[:, :10]).all()


def test_walks_that_outgrow_their_heap():
    """Points in the air above a dense floor (sporadic returns): the 51st neighbour of one is on
    the floor ~1 m away, inside a ball holding thousands of octree nodes, so its walk's heap grows
    (it starts at 256) mid-walk. The version whose growing heap lived in the parallel loop's body
    got 8 of these 200 points wrong here (and 17 of 9.6 M points of a 30 s capture); the walk is
    a function of its own now."""
    rng = np.random.default_rng(21)
    floor = np.c_[rng.random((200_000, 2)), rng.normal(0.0, 1e-4, 200_000)]
    air = np.c_[rng.random((200, 2)), rng.uniform(0.2, 2.0, 200)]
    pts = np.concatenate([floor, air])
    got = knn_self_stats(pts, 50)
    d = KnnIndex(pts, "scipy").query(pts, 51)
    assert_same(got, (*distance_stats(d[:, 1:]), d[:, -1]))
