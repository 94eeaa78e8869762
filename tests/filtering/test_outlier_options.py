"""statistical_outlier_filter's options reach the search they name, and its result says what ran.

The k-d tree, tiled and grid searches give exact (or, for the grid, deterministic) numbers, so
an option that is dropped on the way shows as a changed number or a missing field, asserted
exactly; the tiled filter's decisions equal the untiled ones bit for bit (tests/filtering/
test_tiled.py), which is why what it did is checked through its stats.
"""

from __future__ import annotations

import numpy as np
import pytest

from vilma_opt.config import FilterConfig, OutlierMethod, ReconstructMode
from vilma_opt.errors import ConfigError
from vilma_opt.filtering import (
    OutlierResult,
    TiledOutlierResult,
    knn_distance_stats_grid,
    statistical_outlier_filter,
    tiled_statistical_outlier_filter,
)
from vilma_opt.model import Cloud
from vilma_opt.reconstruct import reconstruct
from vilma_opt.testing.analytic import analytic_capture, constant_speed, small_device


@pytest.fixture(scope="module")
def blobs() -> Cloud:
    """Two Gaussian blobs and a few scattered points, 2 m apart in x and y (several 1 m tiles)."""
    rng = np.random.default_rng(8)
    pts = np.concatenate(
        [
            rng.normal((1.0, 1.0, 0.5), 0.2, (800, 3)),
            rng.normal((3.0, 3.0, 0.5), 0.3, (800, 3)),
            rng.uniform((0.0, 0.0, 0.0), (4.0, 4.0, 1.0), (40, 3)),
        ]
    )
    return Cloud.from_points(pts)


@pytest.fixture(scope="module")
def scan() -> Cloud:
    """A third of a turn of the analytic corridor at 101 beams: a cloud with its scan grid."""
    dev = small_device(beams=101)
    ac = analytic_capture(constant_speed(1.0), 0.35, device=dev, noise_m=0.001)
    return reconstruct(ac.capture, ac.truth(), dev, ReconstructMode.PER_POINT)


def _same_decisions(a: OutlierResult, b: OutlierResult) -> None:
    np.testing.assert_array_equal(a.keep, b.keep)
    np.testing.assert_array_equal(a.mean_distance_m, b.mean_distance_m)
    np.testing.assert_array_equal(a.std_distance_m, b.std_distance_m)
    assert a.threshold_m == b.threshold_m


def test_tile_m_or_tile_points_runs_the_tiled_filter_with_every_option(blobs):
    """Either tiling option alone asks for the tiled filter (a TiledOutlierResult whose stats
    carry the k, m_sd, engine, tile size and margin asked for); neither gives the in-memory
    result. k = 20, m_sd = 0.5 and scipy are not the defaults, so a dropped option shows in the
    stats (and k and m_sd in the numbers)."""
    options = dict(neighbors=20, std_multiplier=0.5, engine="scipy")
    plain = statistical_outlier_filter(blobs, **options)
    assert type(plain) is OutlierResult
    by_size = statistical_outlier_filter(blobs, tile_m=1.0, **options)
    by_count = statistical_outlier_filter(blobs, tile_points=600, **options)
    for res in (by_size, by_count):
        assert isinstance(res, TiledOutlierResult) and res.stats is not None
        stats = res.stats
        assert (stats.neighbors, stats.std_multiplier, stats.engine) == (20, 0.5, "scipy")
        assert res.stats.points_in == len(blobs) == res.keep.size
        assert res.keep.dtype == np.bool_
        assert res.method is OutlierMethod.PAPER_KDTREE
        _same_decisions(res, plain)
    assert by_size.stats.tile_m == 1.0
    assert by_count.stats.tiles > 1  # 600 points a tile: the cloud is cut
    direct = tiled_statistical_outlier_filter(blobs, tile_m=1.0, margin_m=0.75, **options)
    assert (direct.stats.tile_m, direct.stats.margin_m, direct.stats.engine) == (1.0, 0.75, "scipy")
    _same_decisions(direct, plain)
    assert direct.stats.points_kept == plain.keep.sum()


@pytest.mark.parametrize("method", [OutlierMethod.OPEN3D, OutlierMethod.PAPER_GRID])
def test_tiling_other_methods_is_refused_by_name(blobs, method):
    with pytest.raises(ConfigError, match=f"paper-kdtree only, not {method.value}$"):
        statistical_outlier_filter(blobs, method=method, tile_m=1.0)


def test_tiled_filter_spills_into_workdir_and_cleans_up(blobs, tmp_path):
    """The spill folder is a ``vilma-sor-*`` folder inside ``workdir`` (the scratch disk the
    caller chose) while the search runs, reported through progress up to (n, n), and is gone
    afterwards. Adding the cloud one point at a time changes nothing (every 8th point: 205)."""
    sparse = blobs.select(np.arange(0, len(blobs), 8))
    seen, ticks = [], []

    def progress(done, total):
        ticks.append((done, total))
        seen.extend(p.name for p in tmp_path.iterdir())

    res = tiled_statistical_outlier_filter(
        sparse, tile_m=1.0, workdir=tmp_path, progress=progress, chunk_points=1
    )
    assert seen and all(name.startswith("vilma-sor-") for name in seen)
    assert ticks[-1] == (len(sparse), len(sparse))
    assert list(tmp_path.iterdir()) == []
    _same_decisions(res, statistical_outlier_filter(sparse))


@pytest.mark.parametrize("tiled", [False, True])
def test_the_kdtree_search_reports_progress_to_the_end(blobs, tiled):
    ticks = []
    statistical_outlier_filter(
        blobs,
        progress=lambda done, total: ticks.append((done, total)),
        tile_m=1.0 if tiled else None,
    )
    assert ticks and ticks[-1] == (len(blobs), len(blobs))
    assert all(a <= b for (a, _), (b, _) in zip(ticks, ticks[1:]))  # never backwards


def _two_lines(n: int = 120) -> Cloud:
    """Two profiles of n beams 1 cm apart on parallel lines 10 m apart: near a profile's end its
    own beams within the window are all the near candidates there are, so the window's size
    (40 or 41 beams) shows in mu_p."""
    x = np.tile(np.arange(n) * 0.01, 2)
    y = np.repeat([0.0, 10.0], n)
    return Cloud(
        points_xyz=np.stack([x, y, np.zeros_like(x)], axis=1),
        t_s=np.arange(2 * n) * 1e-4,
        intensity=np.zeros(2 * n, np.float32),
        profile_index=np.repeat([0, 1], n),
        beam_index=np.tile(np.arange(n), 2).astype(np.int32),
    )


def test_grid_options_reach_the_grid_search(scan):
    """PAPER_GRID with its windows (defaults 40 beams, 16 profiles, 6 cross beams, as in
    FilterConfig) searches exactly as knn_distance_stats_grid with the same numbers; other windows
    change the candidates (and mu_p), so each option is seen to arrive."""
    ticks = []
    default = statistical_outlier_filter(
        scan, method=OutlierMethod.PAPER_GRID, progress=lambda d, t: ticks.append((d, t))
    )
    mu, sigma = knn_distance_stats_grid(
        scan, 50, beam_window=40, profile_window=16, cross_beams=6
    )
    np.testing.assert_array_equal(default.mean_distance_m, mu)
    np.testing.assert_array_equal(default.std_distance_m, sigma)
    assert default.method is OutlierMethod.PAPER_GRID
    assert ticks[-1] == (len(scan), len(scan))
    lines = _two_lines()
    np.testing.assert_array_equal(
        statistical_outlier_filter(lines, method=OutlierMethod.PAPER_GRID).mean_distance_m,
        knn_distance_stats_grid(lines, 50, beam_window=40, profile_window=16, cross_beams=6)[0],
    )
    cfg = FilterConfig()
    assert (cfg.grid_beam_window, cfg.grid_profile_window, cfg.grid_cross_beams) == (40, 16, 6)
    windows = dict(beam_window=10, profile_window=3, cross_beams=2)
    narrow = statistical_outlier_filter(
        scan, method=OutlierMethod.PAPER_GRID, neighbors=20, **windows
    )
    mu, sigma = knn_distance_stats_grid(scan, 20, **windows)
    np.testing.assert_array_equal(narrow.mean_distance_m, mu)
    np.testing.assert_array_equal(narrow.std_distance_m, sigma)
    defaults = dict(beam_window=40, profile_window=16, cross_beams=6)
    for name in windows:  # each window alone at its default changes some mu_p
        one = knn_distance_stats_grid(scan, 20, **{**windows, name: defaults[name]})[0]
        assert not np.array_equal(one, narrow.mean_distance_m), name


@pytest.mark.parametrize("chunk_points", [0, -5, 7])
def test_any_chunk_size_gives_the_whole_clouds_decisions(blobs, chunk_points):
    """The tiled filter adds the cloud in chunks: a chunk size of 0 or below is one point at a
    time (it once added nothing and returned uninitialised decisions), and any size decides
    every point exactly as one chunk does."""
    whole = tiled_statistical_outlier_filter(blobs, tile_m=1.0, chunk_points=len(blobs))
    res = tiled_statistical_outlier_filter(blobs, tile_m=1.0, chunk_points=chunk_points)
    np.testing.assert_array_equal(res.keep, whole.keep)
    np.testing.assert_array_equal(res.mean_distance_m, whole.mean_distance_m)
