"""The tiled (out-of-core) statistical outlier filter equals the untiled one, decision for decision.

The untiled reference is ``statistical_outlier_filter(cloud, method=PAPER_KDTREE)`` with scipy's
float64 cKDTree. Both engines return exact float64 neighbour distances and the threshold comes
from exact sums, so keep masks, mu_p, sigma_p and the threshold are asserted *identical* (not
close) for every tiling, chunking and arrival order.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from vilma_opt.config import FilterConfig, OutlierMethod, ReconstructMode
from vilma_opt.errors import ConfigError, DataError
from vilma_opt.filtering import (
    TiledOutlierFilter,
    knn_distance_stats_kdtree,
    statistical_outlier_filter,
    tiled_statistical_outlier_filter,
)
from vilma_opt.filtering import knn as filtering_knn
from vilma_opt.filtering.moments import ExactMoments
from vilma_opt.model import Cloud
from vilma_opt.reconstruct import reconstruct
from vilma_opt.testing.analytic import analytic_capture, constant_speed, small_device


@pytest.fixture(scope="module")
def corridor():
    """Two turns of the analytic corridor, 201 beams: 38 k points over 2.2 m x 18 m (moved to
    x, y > 0 so that one 100 m tile of the grid, which starts at 0, holds them all)."""
    dev = small_device(beams=201)
    ac = analytic_capture(constant_speed(1.0), 2.0, device=dev, noise_m=0.001)
    cloud = reconstruct(ac.capture, ac.truth(), dev, ReconstructMode.PER_POINT)
    return Cloud(
        points_xyz=cloud.points_xyz + (10.0, 10.0, 0.0),
        t_s=cloud.t_s,
        intensity=cloud.intensity,
        profile_index=cloud.profile_index,
        beam_index=cloud.beam_index,
    )


@pytest.fixture(scope="module")
def clusters():
    """Three Gaussian clusters and isolated outliers scattered over a 20 m x 20 m x 3 m box."""
    rng = np.random.default_rng(11)
    parts = [
        rng.normal(c, s, (4000, 3))
        for c, s in (((2, 3, 1), 0.4), ((9, 12, 1.5), 0.8), ((15, 4, 0.5), 0.2))
    ]
    parts.append(rng.uniform((0, 0, 0), (20, 20, 3), (300, 3)))
    return _cloud(np.concatenate(parts), rng)


@pytest.fixture(scope="module")
def uneven():
    """A dense 0.5 m blob of 12 k points in a sparse 30 m field of 600: far neighbours."""
    rng = np.random.default_rng(5)
    dense = rng.uniform((4.0, 4.0, 0.0), (4.5, 4.5, 0.5), (12_000, 3))
    sparse = rng.uniform((-15.0, -15.0, -1.0), (15.0, 15.0, 2.0), (600, 3))
    return _cloud(np.concatenate([dense, sparse]), rng)


def _cloud(xyz: np.ndarray, rng: np.random.Generator) -> Cloud:
    n = xyz.shape[0]
    return Cloud(
        points_xyz=xyz,
        t_s=np.arange(n) * 1e-3,
        intensity=rng.uniform(0, 1, n).astype(np.float32),
        profile_index=np.arange(n) // 100,
        beam_index=(np.arange(n) % 100).astype(np.int32),
    )


_REFERENCE: dict[int, object] = {}


def _reference(cloud: Cloud):
    """The untiled filter with scipy's float64 tree (cached per cloud)."""
    key = id(cloud)
    if key not in _REFERENCE:
        _REFERENCE[key] = statistical_outlier_filter(
            cloud, method=OutlierMethod.PAPER_KDTREE, engine="scipy"
        )
    return _REFERENCE[key]


def _assert_identical(result, reference) -> None:
    np.testing.assert_array_equal(result.keep, reference.keep)
    np.testing.assert_array_equal(result.mean_distance_m, reference.mean_distance_m)
    np.testing.assert_array_equal(result.std_distance_m, reference.std_distance_m)
    assert result.threshold_m == reference.threshold_m
    mu = reference.mean_distance_m
    numpy_threshold = mu.mean() + 0.15 * mu.std()
    assert result.threshold_m == pytest.approx(numpy_threshold, rel=1e-12, abs=0)


def test_engines_give_the_same_distances_bit_for_bit(clusters, monkeypatch):
    """open3d (float32 candidates, float64 distances) == scipy (float64 tree), exactly."""
    monkeypatch.setattr(filtering_knn, "_O3D_MIN_POINTS", 0)  # open3d even for this small cloud
    pts = clusters.points_xyz
    a = knn_distance_stats_kdtree(pts, 50, engine="scipy")
    b = knn_distance_stats_kdtree(pts, 50, engine="open3d")
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    res = statistical_outlier_filter(clusters, engine="open3d")
    _assert_identical(res, _reference(clusters))
    # No spare candidates: every query fails the float32 check and is asked again with 4x more.
    monkeypatch.setattr(filtering_knn, "_O3D_EXTRA", 0)
    c = knn_distance_stats_kdtree(pts, 50, engine="open3d")
    np.testing.assert_array_equal(a[0], c[0])
    few = knn_distance_stats_kdtree(pts[:60], 50, engine="open3d")  # candidates: all points
    np.testing.assert_array_equal(
        few[0], knn_distance_stats_kdtree(pts[:60], 50, engine="scipy")[0]
    )


def test_exact_moments_are_exact_and_grouping_free():
    rng = np.random.default_rng(2)
    x = np.exp(rng.normal(-3, 2, 50_001))  # spread over many binary exponents
    whole = ExactMoments()
    whole.add(x)
    exact_sum = sum(Fraction(v) for v in x.tolist())
    assert whole.mean() == float(exact_sum / x.size)  # correctly rounded
    head = [Fraction(v) for v in x[:2000].tolist()]
    head_mean = sum(head) / len(head)
    exact_var = sum((v - head_mean) ** 2 for v in head) / len(head)
    few = ExactMoments()
    few.add(x[:2000])
    assert few.std() ** 2 == pytest.approx(float(exact_var), rel=1e-15)
    below, above = Fraction(few.std()), Fraction(np.nextafter(few.std(), np.inf))
    assert below**2 <= exact_var < above**2 or abs(few.std() ** 2 / float(exact_var) - 1) < 3e-16
    assert whole.mean() == pytest.approx(x.mean(), rel=1e-15)
    assert whole.std() == pytest.approx(x.std(), rel=1e-14)
    parts = ExactMoments()
    order = rng.permutation(x.size)
    for chunk in np.array_split(x[order], 17):
        parts.add(chunk)
    assert (parts.mean(), parts.std()) == (whole.mean(), whole.std())  # bit for bit


@pytest.mark.parametrize("engine", ["scipy", "open3d", "octree"])
@pytest.mark.parametrize(
    ("tile_m", "tiles"),
    [(100.0, 1), (1.5, 42)],  # one tile; many
)
def test_tiled_equals_untiled_on_the_corridor(corridor, engine, tile_m, tiles):
    res = tiled_statistical_outlier_filter(
        corridor, engine=engine, tile_m=tile_m, chunk_points=7000
    )
    _assert_identical(res, _reference(corridor))
    st = res.stats
    assert st.tiles == tiles and st.tiles_split == 0
    assert st.points_in == len(corridor) and st.points_kept == res.keep.sum()
    if tiles > 1:
        assert st.points_recomputed > 0


@pytest.mark.parametrize(
    "engine", [pytest.param("scipy", marks=pytest.mark.slow), "open3d", "octree"]
)
def test_tiles_smaller_than_the_neighbour_distance(clusters, engine):
    """0.2 m tiles, while the 50th neighbour lies 0.23 m away (median): the margin (capped at one
    tile) misses many neighbours, most points take the exact search, and it stays exact."""
    from scipy.spatial import cKDTree

    res = tiled_statistical_outlier_filter(clusters, engine=engine, tile_m=0.2)
    ref = _reference(clusters)
    _assert_identical(res, ref)
    st = res.stats
    assert st.margin_m == 0.2 and st.tiles > 800
    d50 = cKDTree(clusters.points_xyz).query(clusters.points_xyz, k=51)[0][:, 50]
    assert np.median(d50) > st.tile_m
    assert st.points_recomputed > len(clusters) / 2


def test_tiled_equals_untiled_with_clusters_and_outliers_in_shuffled_chunks(clusters, tmp_path):
    """Chunks in random order, one empty, one holding a single tile's points; output per tile."""
    rng = np.random.default_rng(8)
    n = len(clusters)
    one_tile = np.flatnonzero(np.all(np.floor(clusters.points_xyz[:, :2] / 2.0) == (1, 1), axis=1))
    rest = rng.permutation(np.setdiff1d(np.arange(n), one_tile))
    pieces = [rest[a : a + 1500] for a in range(0, rest.size, 1500)]
    pieces.insert(3, np.zeros(0, np.int64))
    pieces.insert(5, one_tile)
    f = TiledOutlierFilter(tmp_path, tile_m=2.0, track_index=True, engine="open3d")
    for p in pieces:
        f.add(clusters.select(p))
    added = np.concatenate(pieces)  # track_index counts points in the order of add()
    keep = np.zeros(n, bool)
    seen = np.zeros(n, int)
    kept_clouds = []
    for tile in f.finish_tiles():
        i = added[tile.index]
        keep[i] = tile.keep
        seen[i] += 1
        np.testing.assert_array_equal(tile.cloud.points_xyz, clusters.points_xyz[i])
        np.testing.assert_array_equal(tile.cloud.t_s, clusters.t_s[i])
        np.testing.assert_array_equal(tile.cloud.intensity, clusters.intensity[i])
        np.testing.assert_array_equal(tile.cloud.profile_index, clusters.profile_index[i])
        np.testing.assert_array_equal(tile.cloud.beam_index, clusters.beam_index[i])
        kept_clouds.append(tile.kept())
    assert np.all(seen == 1)
    ref = _reference(clusters)
    np.testing.assert_array_equal(keep, ref.keep)
    assert ref.keep[-300:].mean() < 0.2  # the scattered points are the outliers
    st = f.summary
    assert st.tiles > 20 and st.points_recomputed > 0
    assert st.threshold_m == ref.threshold_m and st.points_kept == ref.keep.sum()
    assert sum(len(c) for c in kept_clouds) == ref.keep.sum()
    assert not f.folder.exists() and list(tmp_path.iterdir()) == []  # spill files removed


def test_uneven_density_needs_the_bigger_search_and_stays_exact(uneven):
    """Sparse points far from everything fail the margin check (their 50th neighbour lies beyond
    the halo, sometimes the halo holds fewer than 51 points) and are searched over all the tiles
    their neighbours can be in; the result is still the exact one."""
    res = tiled_statistical_outlier_filter(uneven, tile_m=3.0, margin_m=0.05, chunk_points=2500)
    _assert_identical(res, _reference(uneven))
    st = res.stats
    assert st.points_recomputed >= 500  # most of the 600 sparse points, and the blob's rim
    assert st.regions_recomputed > st.tiles / 2  # many tiles were read for them
    auto = tiled_statistical_outlier_filter(uneven, tile_m=3.0, chunk_points=2500)
    _assert_identical(auto, _reference(uneven))


def test_over_full_tiles_are_split_and_stay_exact(clusters):
    """tile_points small: tiles split in two (streamed) until each owns at most that many."""
    res = tiled_statistical_outlier_filter(
        clusters, tile_m=50.0, tile_points=1500, chunk_points=5000, engine="scipy"
    )
    _assert_identical(res, _reference(clusters))
    st = res.stats
    assert st.tiles_split >= 8 and st.max_tile_points <= 1500
    assert st.max_region_points > st.max_tile_points  # the halves' halos


def test_automatic_tile_size_and_margin(corridor):
    res = tiled_statistical_outlier_filter(corridor, tile_points=4000, chunk_points=10_000)
    _assert_identical(res, _reference(corridor))
    st = res.stats
    assert st.tiles > 4 and st.tile_m >= 8 * st.margin_m > 0


def test_streaming_api_removes_its_folder(tmp_path, clusters):
    f = TiledOutlierFilter(tmp_path, tile_m=4.0, margin_m=0.5)
    f.add(clusters)
    folder = f.folder
    assert folder.parent == tmp_path and any(folder.iterdir())
    out = f.finish()
    first = next(out)
    assert isinstance(first, Cloud)
    out.close()  # abandoned after one tile
    assert not folder.exists()
    with pytest.raises(RuntimeError):
        f.add(clusters)
    g = TiledOutlierFilter(tmp_path, tile_m=4.0)
    g.add(clusters)
    g.close()
    assert list(tmp_path.iterdir()) == []


def test_config_keys_and_methods(tmp_path, clusters):
    cfg = FilterConfig(tile_m=5.0, tile_margin_m=0.5, tile_points=100_000)
    f = TiledOutlierFilter(tmp_path, cfg)
    f.add(clusters)
    kept = Cloud.concatenate(list(f.finish()))
    stats = f.stats()
    assert stats["tile_m"] == 5.0 and stats["margin_m"] == 0.5 and stats["tiled"] is True
    assert stats["kept"] == len(kept) == _reference(clusters).keep.sum()
    with pytest.raises(ConfigError, match="paper-kdtree"):
        TiledOutlierFilter(tmp_path, FilterConfig(outlier_method=OutlierMethod.OPEN3D))
    res = statistical_outlier_filter(clusters, tile_m=5.0)
    _assert_identical(res, _reference(clusters))


def test_too_few_points(tmp_path):
    cloud = Cloud.from_points(np.random.default_rng(0).normal(size=(40, 3)))
    f = TiledOutlierFilter(tmp_path, tile_m=1.0)
    f.add(cloud)
    assert sum(len(c) for c in f.finish()) == 40  # nothing to judge against: all kept
    with pytest.raises(DataError, match="more than 50"):
        tiled_statistical_outlier_filter(cloud)
    empty = TiledOutlierFilter(tmp_path)
    empty.add(cloud.select(np.zeros(40, bool)))
    assert list(empty.finish()) == []


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["scipy", "open3d", "octree"])
def test_tiled_equals_untiled_on_a_bigger_capture(engine):
    """Four turns at 401 beams (152 k points), tiles 0.5-3 m, split tiles, shuffled chunks."""
    dev = small_device(beams=401)
    ac = analytic_capture(constant_speed(1.0), 4.0, device=dev, noise_m=0.001)
    cloud = reconstruct(ac.capture, ac.truth(), dev, ReconstructMode.PER_POINT)
    ref = _reference(cloud)
    shuffled = cloud.select(np.random.default_rng(1).permutation(len(cloud)))
    back = np.argsort(np.random.default_rng(1).permutation(len(cloud)))
    for tile_m, tile_points in ((3.0, None), (0.5, None), (20.0, 10_000)):
        res = tiled_statistical_outlier_filter(
            shuffled, engine=engine, tile_m=tile_m, tile_points=tile_points, chunk_points=20_000
        )
        np.testing.assert_array_equal(res.keep[back], ref.keep)
        np.testing.assert_array_equal(res.mean_distance_m[back], ref.mean_distance_m)
        assert res.threshold_m == ref.threshold_m
