"""Step two of Sec. 3.3, statistical outlier removal, on a cloud in memory.

With the paper's criterion: for each point p the distances to its 50 nearest neighbours (other
points) have mean mu_p and standard deviation sigma_p; mu and sigma are the mean and the standard
deviation of mu_p over all points (our reading of "the average mean and the standard deviation
over all points"; standard deviations are population ones); p is rejected when
``mu_p + sigma_p > mu + sigma * m_sd`` with m_sd = 0.15. Open3D's ``remove_statistical_outlier``
is a different rule (it compares only the mean distance, counts the point itself among its
neighbours and keeps ``mu_p < mu + std_ratio * sigma``); it is offered as ``OutlierMethod.OPEN3D``
with std_ratio = m_sd.

The neighbours for the paper's rule come, by default, from an exact search (``PAPER_KDTREE``,
:mod:`vilma_opt.filtering.knn`; its engines give the same float64 distances bit for bit:
``octree``, the default, an implicit octree over Morton-sorted points, compiled and parallel
(:mod:`vilma_opt.filtering.octree`); ``open3d``, Open3D's nanoflann tree proposing candidates
in float32, their distances recomputed in float64; ``scipy``, the float64 cKDTree, the
reference) or from the scan grid (``PAPER_GRID``,
:mod:`vilma_opt.filtering.grid`): candidates from the point's own profile and its neighbours', an
approximate search, slower than the k-d tree and not the default.

**Clouds larger than memory**: :class:`~vilma_opt.filtering.tiled.TiledOutlierFilter` spills
the points to disk in XY tiles with overlapping halos and filters tile by tile, with exactly the
untiled decisions (exact distances and an exact, grouping-free mu and sigma);
:func:`tiled_statistical_outlier_filter` runs it on an in-memory cloud.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from ..config import OutlierMethod
from ..errors import ConfigError, DataError
from ..model import Cloud
from ..numerics import ProgressFn
from .grid import knn_distance_stats_grid
from .knn import knn_distance_stats_kdtree
from .moments import ExactMoments
from .tiled import TiledOutlierFilter
from .tiles import TiledOutlierStats


@dataclass(frozen=True, eq=False)
class OutlierResult:
    """Per-point decisions of a statistical outlier filter, shape (N,) each."""

    keep: np.ndarray  # bool
    mean_distance_m: np.ndarray | None  # mu_p (None for open3d, which does not expose it)
    std_distance_m: np.ndarray | None  # sigma_p
    threshold_m: float  # mu + m_sd * sigma (open3d: its own threshold, NaN)
    method: OutlierMethod


@dataclass(frozen=True, eq=False)
class TiledOutlierResult(OutlierResult):
    """:class:`OutlierResult` of the tiled filter, with what it did."""

    stats: TiledOutlierStats | None = None


def statistical_outlier_filter(
    cloud: Cloud,
    *,
    method: OutlierMethod = OutlierMethod.PAPER_KDTREE,
    neighbors: int = 50,
    std_multiplier: float = 0.15,
    beam_window: int = 40,
    profile_window: int = 16,
    cross_beams: int = 6,
    progress: ProgressFn | None = None,
    engine: str = "octree",
    tile_m: float | None = None,
    tile_points: int | None = None,
) -> OutlierResult:
    """Step two (Sec. 3.3): statistical outlier removal, by default with the paper's rule.

    ``engine``: the exact search of ``PAPER_KDTREE`` (octree, open3d or scipy; the same exact
    distances, :func:`~vilma_opt.filtering.knn.knn_distance_stats_kdtree`).
    ``tile_m`` or ``tile_points`` runs it tiled (:func:`tiled_statistical_outlier_filter`, the
    same decisions with bounded memory; ``PAPER_KDTREE`` only).
    """
    method = OutlierMethod(method)
    n = len(cloud)
    if n <= neighbors:
        raise DataError(f"outlier removal needs more than {neighbors} points, the cloud has {n}")
    if tile_m is not None or tile_points is not None:
        if method is not OutlierMethod.PAPER_KDTREE:
            raise ConfigError(f"tiled outlier removal is paper-kdtree only, not {method.value}")
        return tiled_statistical_outlier_filter(
            cloud,
            neighbors=neighbors,
            std_multiplier=std_multiplier,
            engine=engine,
            tile_m=tile_m,
            tile_points=tile_points,
            progress=progress,
        )
    if method is OutlierMethod.OPEN3D:
        return _open3d_filter(cloud, neighbors, std_multiplier)
    if method is OutlierMethod.PAPER_KDTREE:
        mean, std = knn_distance_stats_kdtree(
            cloud.points_xyz, neighbors, engine=engine, progress=progress
        )
    else:
        mean, std = knn_distance_stats_grid(
            cloud,
            neighbors,
            beam_window=beam_window,
            profile_window=profile_window,
            cross_beams=cross_beams,
            progress=progress,
        )
    keep, threshold = paper_outlier_rule(mean, std, std_multiplier)
    return OutlierResult(
        keep=keep, mean_distance_m=mean, std_distance_m=std, threshold_m=threshold, method=method
    )


def paper_outlier_rule(
    mean_distance_m: np.ndarray, std_distance_m: np.ndarray, std_multiplier: float
) -> tuple[np.ndarray, float]:
    """Keep mask and threshold of Sec. 3.3: reject ``mu_p + sigma_p > mu + sigma * m_sd``.

    mu and sigma (population) come from exact sums (:class:`ExactMoments`): within ~1e-16 of
    numpy's ``mean`` and ``std``, and the same float64 numbers however the values are grouped,
    so the tiled filter's threshold is this one's bit for bit.
    """
    moments = ExactMoments()
    moments.add(mean_distance_m)
    threshold = moments.threshold(std_multiplier)
    return ~(mean_distance_m + std_distance_m > threshold), threshold


def _open3d_filter(cloud: Cloud, neighbors: int, std_ratio: float) -> OutlierResult:
    from .._deps import import_open3d

    o3d = import_open3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(cloud.points_xyz, np.float64)))
    _, kept = pc.remove_statistical_outlier(nb_neighbors=int(neighbors), std_ratio=float(std_ratio))
    keep = np.zeros(len(cloud), bool)
    keep[np.asarray(kept, np.int64)] = True
    return OutlierResult(
        keep=keep,
        mean_distance_m=None,
        std_distance_m=None,
        threshold_m=math.nan,
        method=OutlierMethod.OPEN3D,
    )


def tiled_statistical_outlier_filter(
    cloud: Cloud,
    *,
    neighbors: int = 50,
    std_multiplier: float = 0.15,
    engine: str = "octree",
    tile_m: float | None = None,
    tile_points: int | None = None,
    margin_m: float | None = None,
    chunk_points: int = 2_000_000,
    workdir: str | os.PathLike[str] | None = None,
    progress: ProgressFn | None = None,
) -> TiledOutlierResult:
    """Step two by :class:`TiledOutlierFilter` on an in-memory cloud, masks in the cloud's order.

    The cloud is added in chunks of ``chunk_points``; the spill files go to a temporary folder
    (inside ``workdir`` if given). The decisions equal :func:`statistical_outlier_filter`'s.
    """
    n = len(cloud)
    if n <= neighbors:
        raise DataError(f"outlier removal needs more than {neighbors} points, the cloud has {n}")
    with tempfile.TemporaryDirectory(prefix="vilma-sor-", dir=workdir) as tmp:
        f = TiledOutlierFilter(
            tmp,
            neighbors=neighbors,
            std_multiplier=std_multiplier,
            engine=engine,
            tile_m=tile_m,
            tile_points=tile_points,
            margin_m=margin_m,
            track_index=True,
        )
        step = max(1, int(chunk_points))  # the same step for the loop and the slice
        for a in range(0, n, step):
            f.add(cloud.select(slice(a, a + step)))
        keep = np.empty(n, bool)
        mean = np.empty(n)
        std = np.empty(n)
        for tile in f.finish_tiles(progress):
            keep[tile.index] = tile.keep
            mean[tile.index] = tile.mean_distance_m
            std[tile.index] = tile.std_distance_m
    return TiledOutlierResult(
        keep=keep,
        mean_distance_m=mean,
        std_distance_m=std,
        threshold_m=f.summary.threshold_m,
        method=OutlierMethod.PAPER_KDTREE,
        stats=f.summary,
    )
