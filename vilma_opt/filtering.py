"""Point cloud filtering as the paper does it (Sec. 3.3): a sin(theta) score, then outlier removal.

**Step one, the sin(theta) score.** "For each point sin(theta) is added into a cumulative score
S. If S >= 1, the point is accepted and S is set to zero, otherwise the point is rejected"; the
cloud is to keep "about 40 % of its original points, so that most filtered points reside near
PTF position". Read literally (``SinScore.SIGNED``), S falls by about 2/pi per point through every
half turn with sin(theta) < 0 and then climbs back only to about zero in the next: nearly all it
keeps lies in the first half turn (5.1 % of a four-turn capture, less the longer it runs;
measured in ``tests/test_filtering.py``). Clamped at zero (``CLAMPED``) it keeps 20.2 %, all in
the first half of each turn. With ``|sin(theta)|`` (``ABS``, the default; this is also the sine of
Eq. 7's theta, which lies in [0, pi]) it keeps 40.5 % (the mean of ``1 / ceil(1 / |sin theta|)``
over a turn is 0.4047): one point in two where the scan plane is within 60 deg of horizontal and
progressively fewer towards the vertical, the PTF position (and, symmetrically, zenith up).
"Filtered points" are read as the *removed* ones: they concentrate around the vertical scan
planes. Points are scored in time order with theta at each point's time. On the simulator's
captures, which start at rest, abs keeps 37 % (``tests/test_filtering.py``).

**Step two, statistical outlier removal** with the paper's criterion: for each point p the
distances to its 50 nearest neighbours (other points) have mean mu_p and standard deviation
sigma_p; mu and sigma are the mean and the standard deviation of mu_p over all points (our
reading of "the average mean and the standard deviation over all points"; standard deviations are
population ones); p is rejected when ``mu_p + sigma_p > mu + sigma * m_sd`` with m_sd = 0.15.
Open3D's ``remove_statistical_outlier`` is a different rule (it compares only the mean distance,
counts the point itself among its neighbours and keeps ``mu_p < mu + std_ratio * sigma``); it is
offered as ``OutlierMethod.OPEN3D`` with std_ratio = m_sd.

The neighbours for the paper's rule come, by default, from a k-d tree (``PAPER_KDTREE``: Open3D's
nanoflann tree on all cores finds candidates in float32 about the centroid, their distances are
recomputed in float64 and float32 near-ties asked again, so the distances are exact, bit for bit
scipy's float64 cKDTree's, at ~10 % less CPU at 9 M points, see the benchmark) or from the
scan grid (``PAPER_GRID``): the points of a profile are a polyline ordered by beam, so many of a
point's nearest neighbours are among the nearest few dozen points of its own profile and the
closest beams of the neighbouring profiles. Those candidates are searched exactly; where a profile
has too few points, the point falls back to the k-d tree. The candidates are a subset, so the
search is approximate, and in this geometry not near-exact: profiles pile up near the wheel's
contact point (the instant centre of rotation) and profile lines from other parts of a turn, and
from other turns, cross on the walls, so a point's nearest neighbours are often in far-away
profiles. Measured at 9 M points (``benchmarks/bench_filter.py``): 81 % of its decisions equal
the exact ones and it is slower than the k-d tree, so it is not the default.

**Clouds larger than memory**: :class:`TiledOutlierFilter` spills the points to disk in XY tiles
with overlapping halos and filters tile by tile, with exactly the untiled decisions (exact
distances and an exact, grouping-free mu and sigma); :func:`tiled_statistical_outlier_filter`
runs it on an in-memory cloud.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
import weakref
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Self

import numpy as np

from ._kernels import sin_score_keep
from .config import FilterConfig, OutlierMethod, SinScore
from .errors import ConfigError, DataError
from .model import Cloud, ThetaSeries
from .numerics import ProgressFn


@dataclass(frozen=True, eq=False)
class OutlierResult:
    """Per-point decisions of a statistical outlier filter, shape (N,) each."""

    keep: np.ndarray  # bool
    mean_distance_m: np.ndarray | None  # mu_p (None for open3d, which does not expose it)
    std_distance_m: np.ndarray | None  # sigma_p
    threshold_m: float  # mu + m_sd * sigma (open3d: its own threshold, NaN)
    method: OutlierMethod


@dataclass(frozen=True, eq=False)
class FilteredCloud:
    """The filtered cloud and what each step kept, as masks over the input cloud."""

    cloud: Cloud
    sin_keep: np.ndarray  # bool (N,): kept by step one (all True when it was off)
    outlier_keep: np.ndarray  # bool (N,): kept by step two, among step one's survivors
    keep: np.ndarray  # bool (N,): kept by both

    @property
    def kept_fraction(self) -> float:
        return float(self.keep.mean()) if self.keep.size else 0.0


def sin_theta_filter(
    cloud: Cloud,
    theta: ThetaSeries,
    *,
    score: SinScore = SinScore.ABS,
    accept_score: float = 1.0,
) -> np.ndarray:
    """Step one (Sec. 3.3): the (N,) keep mask of the cumulative sin(theta) score."""
    score = SinScore(score)
    order = np.argsort(cloud.t_s, kind="stable")
    s = np.sin(theta.interpolate(cloud.t_s[order]))
    if score is SinScore.ABS:
        s = np.abs(s)
    # S after adding point i's value, before the reset the acceptance causes (compiled loop).
    accepted, _ = sin_score_keep(s, float(accept_score), clamped=score is SinScore.CLAMPED)
    keep = np.empty(cloud.points_xyz.shape[0], bool)
    keep[order] = accepted
    return keep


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
    engine: str = "open3d",
    tile_m: float | None = None,
    tile_points: int | None = None,
) -> OutlierResult:
    """Step two (Sec. 3.3): statistical outlier removal, by default with the paper's rule.

    ``engine``: the k-d tree of ``PAPER_KDTREE`` (open3d or scipy; the same exact distances).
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

    mu and sigma (population) come from exact sums (:class:`_ExactMoments`): within ~1e-16 of
    numpy's ``mean`` and ``std``, and the same float64 numbers however the values are grouped,
    so the tiled filter's threshold is this one's bit for bit.
    """
    moments = _ExactMoments()
    moments.add(mean_distance_m)
    threshold = moments.threshold(std_multiplier)
    return ~(mean_distance_m + std_distance_m > threshold), threshold


def filter_cloud(
    cloud: Cloud,
    theta: ThetaSeries,
    config: FilterConfig | None = None,
    *,
    progress: ProgressFn | None = None,
) -> FilteredCloud:
    """Both steps as configured; returns the kept cloud and the masks."""
    config = config or FilterConfig()
    n = len(cloud)
    sin_keep = np.ones(n, bool)
    if config.enabled and config.sin_theta:
        sin_keep = sin_theta_filter(
            cloud, theta, score=config.sin_score, accept_score=config.sin_accept_score
        )
    outlier_keep = np.ones(n, bool)
    survivors = cloud.select(sin_keep)
    if config.enabled and config.outlier and len(survivors) > config.outlier_neighbors:
        result = statistical_outlier_filter(
            survivors,
            method=config.outlier_method,
            neighbors=config.outlier_neighbors,
            std_multiplier=config.outlier_std_multiplier,
            beam_window=config.grid_beam_window,
            profile_window=config.grid_profile_window,
            cross_beams=config.grid_cross_beams,
            progress=progress,
        )
        outlier_keep[np.flatnonzero(sin_keep)] = result.keep
    keep = sin_keep & outlier_keep
    return FilteredCloud(
        cloud=cloud.select(keep), sin_keep=sin_keep, outlier_keep=outlier_keep, keep=keep
    )


def _stats(distances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = distances.astype(np.float64)
    return d.mean(axis=1), d.std(axis=1)


def knn_distance_stats_kdtree(
    points_xyz: np.ndarray,
    neighbors: int,
    *,
    queries: np.ndarray | None = None,
    engine: str = "open3d",
    chunk: int = 65_536,
    progress: ProgressFn | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the distances to each point's ``neighbors`` nearest others, from a k-d tree.

    For every point, or only for the indices ``queries``. Both engines give the exact float64
    distances, the same numbers bit for bit (:class:`_KnnIndex`): ``engine="open3d"`` (default)
    finds candidates with Open3D's nanoflann k-d tree on all cores in float32 about the centroid
    and recomputes their distances in float64 (at 9 M points ~10 % less CPU than scipy, 22 % more
    than the float32 distances it used before); ``"scipy"`` is scipy's cKDTree in float64, the
    reference.
    """
    pts = np.asarray(points_xyz, np.float64)
    q_idx = np.arange(pts.shape[0]) if queries is None else np.asarray(queries)
    mean = np.empty(q_idx.size)
    std = np.empty(q_idx.size)
    index = _KnnIndex(pts, engine)
    for a in range(0, q_idx.size, chunk):
        b = min(a + chunk, q_idx.size)
        d = index.query(pts[q_idx[a:b]], neighbors + 1)
        mean[a:b], std[a:b] = _stats(d[:, 1:])  # column 0 is the point itself
        if progress:
            progress(b, q_idx.size)
    return mean, std


def knn_distance_stats_grid(
    cloud: Cloud,
    neighbors: int,
    *,
    beam_window: int = 40,
    profile_window: int = 16,
    cross_beams: int = 6,
    chunk: int = 262_144,
    progress: ProgressFn | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Near-exact (N,) mean and std of the distances to the ``neighbors`` nearest other points.

    Candidates per point: first the ``beam_window`` nearest points of its own profile on each
    side (in beam order, so a thinned profile still offers that many). Then, ring by ring, the
    ``cross_beams`` points on each side of its own beam in the profiles ``dp = 1, 2, ...`` away
    (both directions separately), for as long as the last ring offered a candidate nearer than
    the current ``neighbors``-th one and ``dp <= profile_window``: one ring for a rolling wheel,
    many while it rests and its profiles coincide. The nearest candidates are taken exactly.
    """
    if np.any(cloud.profile_index < 0) or np.any(cloud.beam_index < 0):
        raise DataError(
            "the scan-grid neighbour search needs each point's profile and beam index; this cloud "
            'lacks them (use filter.outlier_method = "paper-kdtree")'
        )
    if 2 * beam_window < neighbors:
        raise DataError(f"beam_window {beam_window} offers fewer than {neighbors} candidates")
    order = np.lexsort((cloud.beam_index, cloud.profile_index))
    grid = _Grid(
        pts=cloud.points_xyz[order],
        prof=cloud.profile_index[order],
        beams=np.int64(cloud.beam_index.max()) + 1,
        beam=cloud.beam_index[order].astype(np.int64),
    )
    n = grid.pts.shape[0]
    mean = np.empty(n)
    std = np.empty(n)
    short = np.zeros(n, bool)
    for a in range(0, n, chunk):
        b = min(a + chunk, n)
        best = np.partition(_same_profile(grid, a, b, beam_window), neighbors - 1, axis=1)
        best = best[:, :neighbors]
        for direction in (1, -1):
            best = _rings(grid, a, b, best, direction, profile_window, cross_beams)
        mean[a:b], std[a:b] = _stats(best)
        short[a:b] = ~np.isfinite(best[:, -1])
        if progress:
            progress(b, n)
    if short.any():  # a profile too small for the candidates: ask the exact search
        mean[short], std[short] = knn_distance_stats_kdtree(
            grid.pts, neighbors, queries=np.flatnonzero(short)
        )
    out_mean = np.empty(n)
    out_std = np.empty(n)
    out_mean[order], out_std[order] = mean, std
    return out_mean, out_std


@dataclass(frozen=True, eq=False)
class _Grid:
    """Points sorted by (profile, beam)."""

    pts: np.ndarray
    prof: np.ndarray
    beams: np.int64
    beam: np.ndarray

    @property
    def key(self) -> np.ndarray:
        return self.prof * self.beams + self.beam


def _same_profile(grid: _Grid, a: int, b: int, window: int) -> np.ndarray:
    """(b - a, 2 window) float32 distances to the nearest points of the same profile; inf: none."""
    pts, prof = grid.pts, grid.prof
    n = pts.shape[0]
    lo, hi = max(0, a - window), min(n, b + window)
    local = (pts[lo:hi] - pts[a:b].mean(axis=0)).astype(np.float32)  # float32 keeps 1 um here
    out = np.full((b - a, 2 * window), np.inf, np.float32)
    for o in range(1, window + 1):
        # Pairs (k, k + o) over the chunk and its halo, each used by both of its points.
        s0, s1 = max(lo, a - o), min(hi - o, b)
        if s1 <= s0:
            continue
        d = np.linalg.norm(local[s0 + o - lo : s1 + o - lo] - local[s0 - lo : s1 - lo], axis=1)
        d[prof[s0 + o : s1 + o] != prof[s0:s1]] = np.inf
        r0 = max(s0, a)  # as the right neighbour of k
        out[r0 - a : s1 - a, 2 * o - 2] = d[r0 - s0 :]
        l0, l1 = max(s0 + o, a), min(s1 + o, b)  # as the left neighbour of k + o
        if l1 > l0:
            out[l0 - a : l1 - a, 2 * o - 1] = d[l0 - o - s0 : l1 - o - s0]
    return out


def _rings(
    grid: _Grid, a: int, b: int, best: np.ndarray, direction: int, max_rings: int, cross_beams: int
) -> np.ndarray:
    """Merge candidates from the profiles ``direction * dp`` away while they still contribute."""
    k = best.shape[1]
    key_all = grid.key
    n = grid.pts.shape[0]
    active = np.arange(a, b)
    offsets = np.arange(-cross_beams, cross_beams + 1)
    for dp in range(1, max_rings + 1):
        if active.size == 0:
            break
        step = direction * dp
        base = np.searchsorted(key_all, key_all[active] + step * grid.beams)
        j = base[:, None] + offsets[None, :]
        ok = (j >= 0) & (j < n)
        j = np.clip(j, 0, n - 1)
        ok &= grid.prof[j] == (grid.prof[active] + step)[:, None]
        diff = (grid.pts[j] - grid.pts[active][:, None, :]).astype(np.float32)
        d = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        d[~ok] = np.inf
        rows = active - a
        kth = best[rows].max(axis=1)
        helps = d.min(axis=1) < kth
        if not helps.any():
            break
        merged = np.concatenate([best[rows[helps]], d[helps]], axis=1)
        best[rows[helps]] = np.partition(merged, k - 1, axis=1)[:, :k]
        active = active[helps]
    return best


def _open3d_filter(cloud: Cloud, neighbors: int, std_ratio: float) -> OutlierResult:
    from ._deps import import_open3d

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


class SinThetaStream:
    """Step one over a cloud that arrives in chunks, in time order: the score S carries over
    from one chunk to the next, so the chunks' keep masks joined equal
    :func:`sin_theta_filter` of the whole cloud (tested)."""

    def __init__(self, theta: ThetaSeries, *, score: SinScore = SinScore.ABS, accept_score: float = 1.0):
        self.theta = theta
        self.score = SinScore(score)
        self.limit = float(accept_score)
        self.total: float | None = None  # S after the last point seen
        self.last_t_s = -math.inf

    def keep(self, cloud: Cloud) -> np.ndarray:
        """The (N,) keep mask of this chunk; its points must follow the previous chunks' in time."""
        if len(cloud) == 0:
            return np.zeros(0, bool)
        order = np.argsort(cloud.t_s, kind="stable")
        t = cloud.t_s[order]
        if t[0] < self.last_t_s:
            raise DataError("sin(theta) filter: a chunk starts before the previous one ended")
        s = np.sin(self.theta.interpolate(t))
        if self.score is SinScore.ABS:
            s = np.abs(s)
        accepted, self.total = sin_score_keep(
            s, self.limit, clamped=self.score is SinScore.CLAMPED, total=self.total
        )
        self.last_t_s = float(t[-1])
        keep = np.empty(len(cloud), bool)
        keep[order] = accepted
        return keep


# -- exact neighbour distances and exact moments ------------------------------------------------

_O3D_EXTRA = 4  # candidates beyond the kq needed (at 3 M points 0.05 % of queries then retry)
_F32_SLACK = 2.0**-21  # |float32 distance - true distance| <= slack * (R + d), R = largest |coord|
_QUERY_ELEMENTS = 2_000_000  # open3d: queries x candidates per knn_search call (~60 MB)
_O3D_MIN_POINTS = 20_000  # smaller sets use scipy's tree: the same distances, less overhead


class _KnnIndex:
    """Exact, sorted float64 distances from query points to their ``kq`` nearest points of a set.

    The numbers depend only on the point set and the query point, not on the tree, the engine's
    rounding or the tile the set was cut from, which is what makes the tiled filter equal the
    untiled one. ``scipy``: cKDTree in float64, whose distances are ``sqrt((dx^2 + dy^2) + dz^2)``.
    ``open3d``: nanoflann in float32 about the set's centroid proposes ``kq + 4`` candidates; their
    distances are recomputed in float64 from the original coordinates in that same order of
    operations (bit-identical to scipy's, tested) and sorted. A query is accepted when its kq-th
    float64 distance is below the least true distance a non-candidate can have (the last
    candidate's float32 distance less the float32 rounding bound); otherwise it is asked again with
    4x more candidates, up to all points. Fewer than ``kq`` points: the row ends in ``inf``.
    Points and queries are put in Morton (Z curve) order first: only distances are returned, and
    the locality makes the tree build ~2x and the search ~10 % faster. Sets of fewer than 20 000
    points use scipy's tree whatever the engine (the same numbers, a fraction of the overhead).
    """

    def __init__(self, points: np.ndarray, engine: str = "open3d") -> None:
        self.points = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        self.n = int(self.points.shape[0])
        if engine not in ("open3d", "scipy"):
            raise ValueError(f"unknown k-d tree engine {engine!r} (open3d or scipy)")
        self.engine = engine if self.n >= _O3D_MIN_POINTS else "scipy"
        if self.engine == "scipy":
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points)
        else:
            from ._deps import import_open3d

            self._o3d = import_open3d()
            self.points = self.points[_morton_order(self.points)]
            self._centre = self.points.mean(axis=0) if self.n else np.zeros(3)
            local = self.points - self._centre
            self._radius = float(np.abs(local).max()) if self.n else 0.0
            tensor = self._o3d.core.Tensor(local.astype(np.float32))
            del local
            self._nns = self._o3d.core.nns.NearestNeighborSearch(tensor)
            if self.n and not self._nns.knn_index():
                raise DataError("Open3D could not build its k-d tree")

    def query(self, queries: np.ndarray, kq: int) -> np.ndarray:
        q = np.ascontiguousarray(queries, np.float64).reshape(-1, 3)
        m = q.shape[0]
        out = np.full((m, kq), np.inf)
        k = min(kq, self.n)
        if m == 0 or k == 0:
            return out
        if self.engine == "scipy":
            workers = -1 if m >= 4096 else 1  # threads cost more than they give on few queries
            out[:, :k] = np.asarray(self._tree.query(q, k=k, workers=workers)[0]).reshape(m, k)
            return out
        order = _morton_order(q)
        q = q[order]
        result, out = out, np.full_like(out, np.inf)
        local_q = q - self._centre
        radius = max(self._radius, float(np.abs(local_q).max()))
        q32 = local_q.astype(np.float32)
        del local_q
        todo = np.arange(m)
        kc = min(self.n, k + _O3D_EXTRA)
        while todo.size:
            step = max(1, _QUERY_ELEMENTS // kc)
            failed = []
            for a in range(0, todo.size, step):
                rows = todo[a : a + step]
                idx, d2 = self._nns.knn_search(self._o3d.core.Tensor(q32[rows]), kc)
                idx, d2 = idx.numpy(), d2.numpy()
                d = self._distances(idx, q[rows])
                del idx
                if kc >= self.n:  # every point is a candidate
                    ok = np.ones(rows.size, bool)
                else:
                    far = np.sqrt(d2[:, -1].astype(np.float64))
                    least = (far - _F32_SLACK * radius) / (1.0 + _F32_SLACK)
                    ok = d[:, k - 1] < least * (1.0 - 1e-12)
                out[rows[ok], :k] = d[ok, :k]
                failed.append(rows[~ok])
            todo = np.concatenate(failed)
            kc = min(self.n, 4 * kc)
        result[order] = out
        return result

    def _distances(self, idx: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(m, kc) sorted float64 distances from ``q`` to the points ``idx``, as scipy computes."""
        p = self.points
        d = p[:, 0][idx]
        d -= q[:, 0:1]
        d *= d
        for axis in (1, 2):
            e = p[:, axis][idx]
            e -= q[:, axis : axis + 1]
            e *= e
            d += e
        del e
        np.sqrt(d, out=d)
        d.sort(axis=1)
        return d


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """The low 21 bits of ``v`` spread to every third bit of a uint64."""
    v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def _morton_order(points: np.ndarray) -> np.ndarray:
    """A permutation putting (N, 3) points in Z-curve order (21 bits an axis over the bounds)."""
    if points.shape[0] < 2:
        return np.arange(points.shape[0])
    lo = points.min(axis=0)
    extent = float((points.max(axis=0) - lo).max()) or 1.0
    cells = np.floor((points - lo) * ((2**21 - 1) / extent)).astype(np.int64)
    key = _spread_bits(cells[:, 0])
    key |= _spread_bits(cells[:, 1]) << np.uint64(1)
    key |= _spread_bits(cells[:, 2]) << np.uint64(2)
    return np.argsort(key)


_MOMENT_SHIFT = 1126  # 2**-1126 is the least unit of an int mantissa of any float64
_SUM_BLOCK = 1 << 22  # values per bincount: partial sums stay below 2**53, so they are exact


def _exact_sum_scaled(values: np.ndarray) -> int:
    """The exact sum of finite float64 values, as a Python int in units of 2**-1126."""
    total = 0
    flat = np.ascontiguousarray(values, np.float64).ravel()
    for a in range(0, flat.size, _SUM_BLOCK):
        v = flat[a : a + _SUM_BLOCK]
        frac, exp = np.frexp(v)
        mant = (frac * 9007199254740992.0).astype(np.int64)  # v = mant * 2**(exp - 53), exactly
        hi = mant >> 26
        lo = mant & ((1 << 26) - 1)  # mant = hi * 2**26 + lo, 0 <= lo < 2**26, |hi| < 2**27
        e = exp.astype(np.int64) - 53
        e0 = int(e.min()) if e.size else 0
        bins = e - e0
        sum_hi = np.bincount(bins, weights=hi.astype(np.float64))
        sum_lo = np.bincount(bins, weights=lo.astype(np.float64))
        for j in np.flatnonzero((sum_hi != 0) | (sum_lo != 0)):
            part = (int(sum_hi[j]) << 26) + int(sum_lo[j])
            total += part << (e0 + int(j) + _MOMENT_SHIFT)
    return total


class _ExactMoments:
    """Count, exact sum and exact sum of squares of float64 values, accumulated in any grouping.

    The mean (correctly rounded) and the population standard deviation (the square root of the
    exact variance, to ~120 bits, then rounded) are therefore the same float64 numbers whatever
    the order or the tiles the values come in, and within ~1e-16 of numpy's ``mean`` and ``std``.
    Squares are split exactly (Veltkamp: x = h + l with 26-bit halves, x^2 = h^2 + 2hl + l^2, each
    term exact in float64); this holds for |x| between 2**-480 and 2**480 (distances in metres).
    """

    def __init__(self) -> None:
        self.n = 0
        self.s1 = 0  # units of 2**-1126
        self.s2 = 0

    def add(self, values: np.ndarray) -> None:
        x = np.asarray(values, np.float64).ravel()
        if x.size == 0:
            return
        if not np.all(np.isfinite(x)):
            raise DataError("outlier removal: a neighbour distance is not finite")
        self.n += int(x.size)
        self.s1 += _exact_sum_scaled(x)
        for a in range(0, x.size, _SUM_BLOCK):
            v = x[a : a + _SUM_BLOCK]
            c = v * 134217729.0  # 2**27 + 1
            h = c - (c - v)
            low = v - h
            self.s2 += _exact_sum_scaled(h * h)
            self.s2 += _exact_sum_scaled(2.0 * h * low)
            self.s2 += _exact_sum_scaled(low * low)

    def mean(self) -> float:
        if self.n == 0:
            return math.nan
        return float(Fraction(self.s1, self.n << _MOMENT_SHIFT))

    def std(self) -> float:
        if self.n == 0:
            return math.nan
        # var = s2 / n - (s1 / n)^2 with s = S * 2**-SHIFT: var = num / (n * 2**SHIFT)^2
        num = self.n * self.s2 * (1 << _MOMENT_SHIFT) - self.s1 * self.s1
        if num <= 0:
            return 0.0
        extra = max(0, 120 - num.bit_length() // 2)
        root = math.isqrt(num << (2 * extra))
        return float(Fraction(root, self.n << (_MOMENT_SHIFT + extra)))

    def threshold(self, std_multiplier: float) -> float:
        """Sec. 3.3's ``mu + m_sd * sigma``."""
        return float(self.mean() + float(std_multiplier) * self.std())


# -- the tiled (out-of-core) statistical outlier filter -----------------------------------------

_PAYLOAD = np.dtype(
    [("t_s", "<f8"), ("profile_index", "<i8"), ("intensity", "<f4"), ("beam_index", "<i4")]
)
_PAYLOAD_INDEXED = np.dtype(_PAYLOAD.descr + [("index", "<i8")])
_IO_ROWS = 1 << 21  # rows per block when a spill file is streamed
_MARK_CELLS = 32  # XY cells over a tile when selecting the candidates of the exact search
_MAX_RINGS = 16  # a margin wider than this many tiles is refused (the tile is far too small)


@dataclass
class TiledOutlierStats:
    """What :class:`TiledOutlierFilter` did (``stats()`` gives it as a dict)."""

    points_in: int = 0
    points_kept: int = 0
    threshold_m: float = math.nan  # mu + m_sd * sigma
    mean_m: float = math.nan  # mu: mean of mu_p over all points
    std_m: float = math.nan  # sigma: population std of mu_p
    neighbors: int = 50
    std_multiplier: float = 0.15
    engine: str = "open3d"
    tile_m: float = math.nan  # XY side of the grid's tiles (split tiles are smaller)
    margin_m: float = math.nan  # halo read around every tile
    tiles: int = 0  # tiles processed (after splitting)
    tiles_split: int = 0  # over-full tiles split (each into two, recursively)
    max_tile_points: int = 0  # most points one tile owned
    max_region_points: int = 0  # most points held with their k-d tree (tile + margin)
    points_recomputed: int = 0  # failed the margin check; searched again over a bigger region
    regions_recomputed: int = 0  # tile reads that search needed
    spill_bytes: int = 0  # largest total size of the spill files
    peak_rss_bytes: int = 0  # largest resident set seen in finish() (whole process)
    seconds_add: float = 0.0
    seconds_split: float = 0.0
    seconds_search: float = 0.0  # pass 1: neighbours, mu_p, sigma_p
    seconds_output: float = 0.0  # pass 2: threshold and kept points

    def as_dict(self) -> dict[str, Any]:
        return {
            "method": OutlierMethod.PAPER_KDTREE.value,
            "tiled": True,
            "kept": self.points_kept,
            **asdict(self),
        }


@dataclass
class _Leaf:
    """A tile: the points it owns and the closed box ``elo <= p <= ehi`` its region covers."""

    id: int
    lo: np.ndarray  # (3,) own box lo <= p < hi (the grid's XY cell; +-inf where unbounded)
    hi: np.ndarray
    elo: np.ndarray  # (3,) the region: every point of the cloud inside it is own or halo
    ehi: np.ndarray
    count: int = 0
    halo_count: int = 0
    dlo: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))  # own points' bounds
    dhi: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))


@dataclass(frozen=True, eq=False)
class TiledTile:
    """One tile's decisions from :meth:`TiledOutlierFilter.finish_tiles`: all its own points."""

    cloud: Cloud
    index: np.ndarray | None  # (n,) int64 position in the order of add() (track_index=True)
    mean_distance_m: np.ndarray  # mu_p
    std_distance_m: np.ndarray  # sigma_p
    keep: np.ndarray  # bool

    def kept(self) -> Cloud:
        return self.cloud.select(self.keep)


class TiledOutlierFilter:
    """Sec. 3.3's statistical outlier removal for clouds that do not fit in memory.

    Usage (the decisions equal :func:`statistical_outlier_filter` of the whole cloud, tested)::

        f = TiledOutlierFilter(work_dir, config.filter)   # a private folder is made inside
        for chunk in chunks:                               # any order, any sizes, empty allowed
            f.add(chunk)                                   # binned into tiles, spilled to disk
        for kept in f.finish(progress):                    # kept points, one Cloud per tile
            writer.write(kept)
        f.stats()                                          # dict: counts, threshold, tiles, ...

    **Spilling** (``add``). Points are binned into square XY tiles of side ``tile_m`` (the grid
    starts at x = y = 0; z is not cut), by default sized from the first ~100 k points' density so
    that a tile would hold a quarter of ``tile_points``, and at least 8 margins wide. Each tile's
    points are appended to its raw files in a private folder inside ``workdir``: xyz float64 and
    the payload (t_s, profile_index, intensity, beam_index): 48 bytes a point, 56 with
    ``track_index``. Each point is also appended, xyz only, to the *halo* file of every other tile
    whose box expanded by the margin (closed box, the same float expressions everywhere) contains
    it. The margin is ``margin_m``, by default twice the 99th percentile of the 50th-neighbour
    distance of 20 000 points among the first sample's first million (at least 5 mm; at most one
    tile when the tile side is given). The first sample is held until it reaches 100 k points.

    **Pass 1** (``finish``), tile by tile, holding one tile, its halo and their k-d tree. Tiles
    owning more than ``tile_points`` points are first split in two at the middle of their points'
    longest extent (x, y or z; streamed, recursively; the halves' halos come from the parent's
    files, with the margin on the new face at most a quarter of the parent's extent). Every own
    point is queried for its 50 nearest neighbours in the region (own + halo). The region holds
    every point of the cloud inside the expanded box, so a point whose 50th-neighbour distance is
    at most its distance to the box's boundary (a face beyond the cloud's bounding box is
    infinitely far) has its exact neighbours: any point outside is farther. The others
    ("recomputed") are queued, with the region's 50th distance r, an upper bound of the true one
    (the region is a subset), or, where the region held too few points, a bound from the tiles'
    point bounds. They are searched again, 250 000 at a time: every tile whose point bounds meet a
    queued point's cube of half-side r is read once, its points inside the cubes are pooled,
    pools of up to ``tile_points`` points are searched with their own k-d tree, and each point's
    nearest 51 (itself first) over the disjoint pools are merged: exact by construction. mu_p and
    sigma_p go to a per-tile stat file; the global mu and sigma come from exact sums
    (:class:`_ExactMoments`), the same float64 numbers as the untiled filter's, bit for bit.

    Exactness: both engines give the exact float64 distances (:class:`_KnnIndex`), so a point's
    sorted 51 distances, hence mu_p, sigma_p (same numpy reductions), the threshold and every
    decision equal the untiled :func:`statistical_outlier_filter`'s, for any tiling and any
    order of the chunks (tested, and measured at 9 M points in ``benchmarks/results/filter.md``).

    **Pass 2** thresholds each tile (``mu_p + sigma_p > mu + m_sd * sigma`` is rejected) and
    yields its kept points, tile by tile, then deletes its files. **The output order is tile by
    tile** (within a tile, the order of arrival), not the input order.

    Memory: one tile and its region with the k-d tree (56 bytes a region point, 104 while the
    tree is built; measured), ~200 MB of query buffers, the queue of recomputed points (48 bytes each) and one chunk in ``add``; not
    the cloud. Disk: 48-56 bytes a point plus 24 a halo copy (the halo adds ~4 margins / tile
    side of the points) plus 16 a point for the stats. The folder is removed when ``finish``
    ends (also when its iteration stops early or raises), by :meth:`close`, or at garbage
    collection. ``stats()`` reports what was done (:class:`TiledOutlierStats`).

    ``engine="open3d"`` (default) or ``"scipy"``: the same numbers; open3d takes ~10 % less CPU
    at 9 M points, scipy's tree less memory. ``track_index=True`` keeps each point's position in the order of ``add`` for
    :meth:`finish_tiles`, which yields every tile's points with mu_p, sigma_p and the keep mask.
    Fewer than ``neighbors + 1`` points in all: nothing is removed (as :func:`filter_cloud`).
    """

    def __init__(
        self,
        workdir: str | os.PathLike[str],
        config: FilterConfig | None = None,
        *,
        neighbors: int | None = None,
        std_multiplier: float | None = None,
        engine: str = "open3d",
        tile_m: float | None = None,
        tile_points: int | None = None,
        margin_m: float | None = None,
        track_index: bool = False,
    ) -> None:
        cfg = config or FilterConfig()
        if OutlierMethod(cfg.outlier_method) is not OutlierMethod.PAPER_KDTREE:
            raise ConfigError(
                "the tiled outlier filter implements filter.outlier_method = paper-kdtree (exact "
                f"neighbours) only, not {OutlierMethod(cfg.outlier_method).value}"
            )
        if engine not in ("open3d", "scipy"):
            raise ValueError(f"unknown k-d tree engine {engine!r} (open3d or scipy)")
        self.neighbors = int(neighbors if neighbors is not None else cfg.outlier_neighbors)
        self.std_multiplier = float(
            std_multiplier if std_multiplier is not None else cfg.outlier_std_multiplier
        )
        self.engine = engine
        self.tile_points = int(tile_points if tile_points is not None else cfg.tile_points)
        fixed_tile = tile_m if tile_m is not None else (cfg.tile_m or None)
        fixed_margin = margin_m if margin_m is not None else (cfg.tile_margin_m or None)
        self._tile_m = float(fixed_tile) if fixed_tile else None
        self._margin_m = float(fixed_margin) if fixed_margin else None
        if self._tile_m is not None and not (self._tile_m > 0 and math.isfinite(self._tile_m)):
            raise ValueError(f"tile_m must be positive, got {tile_m}")
        margin_ok = self._margin_m is None or (self._margin_m > 0 and math.isfinite(self._margin_m))
        if not margin_ok:
            raise ValueError(f"margin_m must be positive, got {margin_m}")
        if self.tile_points < 1:
            raise ValueError("tile_points must be >= 1")
        self.track_index = bool(track_index)
        self._dtype = _PAYLOAD_INDEXED if self.track_index else _PAYLOAD
        Path(workdir).mkdir(parents=True, exist_ok=True)
        self.folder = Path(tempfile.mkdtemp(prefix="outlier-tiles-", dir=workdir))
        self._finalizer = weakref.finalize(self, shutil.rmtree, str(self.folder), True)
        self._leaves: dict[tuple[int, int], _Leaf] = {}
        self._next_id = 0
        self._rings = 1
        self._pending: list[Cloud] = []
        self._pending_n = 0
        self._added = 0
        self._gmin = np.full(3, np.inf)
        self._gmax = np.full(3, -np.inf)
        self._state = "adding"
        self._stats = TiledOutlierStats(
            neighbors=self.neighbors, std_multiplier=self.std_multiplier, engine=engine
        )

    # -- adding ------------------------------------------------------------------------------

    def add(self, cloud: Cloud) -> None:
        """Spill a chunk of the cloud (any order, any size; the first chunks set the grid)."""
        if self._state != "adding":
            raise RuntimeError("TiledOutlierFilter.add() after finish() or close()")
        t0 = time.perf_counter()
        if len(cloud):
            fixed = self._tile_m is not None and self._margin_m is not None
            if fixed and not self._grid_ready():
                self._set_grid(cloud)
            if self._grid_ready():
                self._spill(cloud)
            else:  # the grid is set from the first ~100 k points
                self._pending.append(cloud)
                self._pending_n += len(cloud)
                if self._pending_n >= 100_000:
                    self._flush_pending()
        self._stats.seconds_add += time.perf_counter() - t0

    def _grid_ready(self) -> bool:
        return self._stats.tile_m == self._stats.tile_m  # not NaN

    def _flush_pending(self) -> None:
        if not self._pending:
            return
        pending, self._pending, self._pending_n = self._pending, [], 0
        if not self._grid_ready():
            self._set_grid(Cloud.concatenate(pending) if len(pending) > 1 else pending[0])
        for c in pending:
            self._spill(c)

    def _set_grid(self, sample: Cloud) -> None:
        xyz = sample.points_xyz
        margin = self._margin_m
        if margin is None:
            margin = 0.005
            # The first 1 M points (a stretch of the capture when chunks come in time order):
            # sparser than the whole cloud will be, so the margin errs on the wide side, and
            # the tree stays ~100 MB.
            near = xyz[:1_000_000]
            if near.shape[0] > self.neighbors + 1:
                rng = np.random.default_rng(0)
                pick = rng.choice(near.shape[0], min(near.shape[0], 20_000), replace=False)
                d = _KnnIndex(near, self.engine).query(near[pick], self.neighbors + 1)[:, -1]
                margin = max(margin, 2.0 * float(np.quantile(d, 0.99)))
            if self._tile_m is not None:  # a fixed tile: halos from at most two rings of tiles
                margin = min(margin, self._tile_m)
        tile = self._tile_m
        if tile is None:
            ext = xyz[:, :2].max(axis=0) - xyz[:, :2].min(axis=0)
            cell = max(float(np.sqrt(ext[0] * ext[1] / 4096.0)), float(ext.max()) / 4096, 1e-3)
            ij = np.floor(xyz[:, :2] / cell).astype(np.int64)
            ij -= ij.min(axis=0)
            cells = np.unique(ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]).size
            density = len(sample) / (cells * cell * cell)
            tile = math.sqrt(self.tile_points / 4.0 / density)
            tile = max(tile, 8.0 * margin)
        self._stats.tile_m = float(tile)
        self._stats.margin_m = float(margin)
        # Rings of neighbouring tiles a halo can come from: strictly more than margin / tile.
        self._rings = int(margin // tile) + 1
        if self._rings * tile - margin < 1e-9 * tile:
            self._rings += 1
        if self._rings > _MAX_RINGS:
            raise ConfigError(
                f"outlier tiles of {tile:g} m are too small for a margin of {margin:g} m; use "
                "a larger filter.tile_m"
            )

    def _leaf_for(self, i: int, j: int) -> _Leaf:
        leaf = self._leaves.get((i, j))
        if leaf is None:
            s, m = self._stats.tile_m, self._stats.margin_m
            lo = np.array([np.float64(i) * s, np.float64(j) * s, -np.inf])
            hi = np.array([np.float64(i + 1) * s, np.float64(j + 1) * s, np.inf])
            leaf = _Leaf(self._next_id, lo, hi, lo - m, hi + m)
            self._next_id += 1
            self._leaves[(i, j)] = leaf
        return leaf

    def _path(self, leaf: _Leaf, kind: str) -> Path:
        return self.folder / f"{leaf.id}.{kind}"

    def _spill(self, cloud: Cloud) -> None:
        xyz = np.ascontiguousarray(cloud.points_xyz)
        n = xyz.shape[0]
        self._gmin = np.minimum(self._gmin, xyz.min(axis=0))
        self._gmax = np.maximum(self._gmax, xyz.max(axis=0))
        rec = np.empty(n, self._dtype)
        rec["t_s"] = cloud.t_s
        rec["profile_index"] = cloud.profile_index
        rec["intensity"] = cloud.intensity
        rec["beam_index"] = cloud.beam_index
        if self.track_index:
            rec["index"] = np.arange(self._added, self._added + n)
        self._added += n
        s, m = self._stats.tile_m, self._stats.margin_m
        ti = np.floor(xyz[:, 0] / s).astype(np.int64)
        tj = np.floor(xyz[:, 1] / s).astype(np.int64)
        for (i, j), rows in _groups(ti, tj, np.arange(n)):
            leaf = self._leaf_for(i, j)
            _append(self._path(leaf, "xyz"), xyz[rows])
            _append(self._path(leaf, "pay"), rec[rows])
            leaf.count += rows.size
            leaf.dlo = np.minimum(leaf.dlo, xyz[rows].min(axis=0))
            leaf.dhi = np.maximum(leaf.dhi, xyz[rows].max(axis=0))
        # Halos: each point goes to every other tile whose expanded box holds it (the same float
        # expressions as the tiles' boxes, so membership and the boundary test agree).
        r = self._rings
        inside = []
        for axis, t in ((0, ti), (1, tj)):
            c = xyz[:, axis]
            inside.append(
                {
                    o: ((t + o).astype(np.float64) * s - m <= c)
                    & (c <= (t + o + 1).astype(np.float64) * s + m)
                    for o in range(-r, r + 1)
                }
            )
        to_i, to_j, src = [], [], []
        for oi in range(-r, r + 1):
            for oj in range(-r, r + 1):
                if oi == 0 and oj == 0:
                    continue
                rows = np.flatnonzero(inside[0][oi] & inside[1][oj])
                to_i.append(ti[rows] + oi)
                to_j.append(tj[rows] + oj)
                src.append(rows)
        del inside
        src = np.concatenate(src)
        for (i, j), sub in _groups(np.concatenate(to_i), np.concatenate(to_j), src):
            leaf = self._leaf_for(i, j)  # one write per tile and chunk
            _append(self._path(leaf, "halo"), xyz[sub])
            leaf.halo_count += sub.size
        self._note_spill()

    def _note_spill(self) -> None:
        with os.scandir(self.folder) as it:
            total = sum(e.stat().st_size for e in it if e.is_file())
        self._stats.spill_bytes = max(self._stats.spill_bytes, total)

    # -- finishing ---------------------------------------------------------------------------

    def finish(self, progress: ProgressFn | None = None) -> Iterator[Cloud]:
        """Filter and yield the kept points, one Cloud per tile (tile order, not input order).

        ``progress(points_searched, points_total)`` is called during pass 1. The spill folder is
        removed when the iteration ends or is abandoned. Call once.
        """
        for tile in self.finish_tiles(progress):
            yield tile.kept()

    def finish_tiles(self, progress: ProgressFn | None = None) -> Iterator[TiledTile]:
        """As :meth:`finish`, but yields every tile's points with their mu_p, sigma_p and keep."""
        if self._state != "adding":
            raise RuntimeError("TiledOutlierFilter.finish() runs once")
        self._state = "finishing"
        try:
            yield from self._finish(progress)
        finally:
            self.close()

    def stats(self) -> dict[str, Any]:
        """What was done, as a JSON-friendly dict (see :class:`TiledOutlierStats`)."""
        return self._stats.as_dict()

    @property
    def summary(self) -> TiledOutlierStats:
        return self._stats

    def close(self) -> None:
        """Delete the spill folder (idempotent); the filter cannot be used afterwards."""
        self._state = "closed"
        self._pending = []
        self._finalizer()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _finish(self, progress: ProgressFn | None) -> Iterator[TiledTile]:
        st = self._stats
        t0 = time.perf_counter()
        self._flush_pending()
        st.seconds_add += time.perf_counter() - t0
        t0 = time.perf_counter()
        leaves = sorted((lf for lf in self._leaves.values() if lf.count), key=lambda lf: lf.id)
        total = sum(lf.count for lf in leaves)
        st.points_in = total
        if total <= self.neighbors:  # too few points to judge: nothing is removed
            for leaf in leaves:
                xyz, rec = self._read_own(leaf)
                nan = np.full(leaf.count, np.nan)
                st.points_kept += leaf.count
                yield self._tile(xyz, rec, nan, nan, np.ones(leaf.count, bool))
                self._unlink(leaf)
            return
        final: list[_Leaf] = []
        for leaf in leaves:
            final += self._split(leaf)
        st.seconds_split = time.perf_counter() - t0
        st.tiles = len(final)
        self._final = final
        self._bounds_lo = np.array([lf.dlo for lf in final])
        self._bounds_hi = np.array([lf.dhi for lf in final])
        self._counts = np.array([lf.count for lf in final], np.int64)

        t0 = time.perf_counter()
        moments = _ExactMoments()
        self._redo = _Redo()
        done = 0
        for pos, leaf in enumerate(final):
            mean, std, exact = self._search(pos, leaf, done, total, progress)
            moments.add(mean[exact])
            np.stack([mean, std], axis=1).tofile(self._path(leaf, "stat"))
            done += leaf.count
            if self._redo.n >= _REDO_BATCH:
                self._exact_search(moments)
        self._exact_search(moments)
        if progress:
            progress(total, total)
        st.mean_m, st.std_m = moments.mean(), moments.std()
        threshold = moments.threshold(self.std_multiplier)
        st.threshold_m = threshold
        st.seconds_search = time.perf_counter() - t0

        t0 = time.perf_counter()
        for leaf in final:
            xyz, rec = self._read_own(leaf)
            stat = np.fromfile(self._path(leaf, "stat"), np.float64).reshape(-1, 2)
            mean, std = stat[:, 0], stat[:, 1]
            keep = ~(mean + std > threshold)
            st.points_kept += int(keep.sum())
            self._unlink(leaf)
            pause = time.perf_counter()
            yield self._tile(xyz, rec, mean, std, keep)
            t0 += time.perf_counter() - pause  # the caller's time is not ours
        st.seconds_output = time.perf_counter() - t0

    def _tile(self, xyz, rec, mean, std, keep) -> TiledTile:
        cloud = Cloud(
            points_xyz=xyz,
            t_s=np.ascontiguousarray(rec["t_s"]),
            intensity=np.ascontiguousarray(rec["intensity"]),
            profile_index=np.ascontiguousarray(rec["profile_index"]),
            beam_index=np.ascontiguousarray(rec["beam_index"]),
        )
        index = np.ascontiguousarray(rec["index"]) if self.track_index else None
        return TiledTile(cloud, index, mean, std, keep)

    def _read_own(self, leaf: _Leaf) -> tuple[np.ndarray, np.ndarray]:
        xyz = np.fromfile(self._path(leaf, "xyz"), np.float64).reshape(-1, 3)
        rec = np.fromfile(self._path(leaf, "pay"), self._dtype)
        return xyz, rec

    def _read_xyz(self, leaf: _Leaf, kind: str = "xyz") -> np.ndarray:
        path = self._path(leaf, kind)
        if not path.exists():
            return np.empty((0, 3))
        return np.fromfile(path, np.float64).reshape(-1, 3)

    def _unlink(self, leaf: _Leaf) -> None:
        for kind in ("xyz", "pay", "halo", "stat"):
            try:
                os.unlink(self.folder / f"{leaf.id}.{kind}")
            except FileNotFoundError:
                pass

    # -- splitting over-full tiles -----------------------------------------------------------

    def _split(self, leaf: _Leaf) -> list[_Leaf]:
        """``leaf`` if small enough, else its halves' leaves, recursively (streamed)."""
        extent = leaf.dhi - leaf.dlo
        axis = int(np.argmax(extent))
        if leaf.count <= self.tile_points or not extent[axis] > 0:
            self._stats.max_tile_points = max(self._stats.max_tile_points, leaf.count)
            return [leaf]
        mid = 0.5 * (leaf.dlo[axis] + leaf.dhi[axis])
        if not leaf.dlo[axis] < mid <= leaf.dhi[axis]:
            self._stats.max_tile_points = max(self._stats.max_tile_points, leaf.count)
            return [leaf]
        # A margin no wider than a quarter of the extent: the halves' regions stay small where
        # the points are dense; far neighbours are found by the exact search instead.
        m = min(self._stats.margin_m, 0.25 * float(extent[axis]))
        kids = []
        for side in (0, 1):
            lo, hi, elo, ehi = leaf.lo.copy(), leaf.hi.copy(), leaf.elo.copy(), leaf.ehi.copy()
            if side == 0:
                hi[axis] = mid
                ehi[axis] = min(mid + m, leaf.ehi[axis])
            else:
                lo[axis] = mid
                elo[axis] = max(mid - m, leaf.elo[axis])
            kid = _Leaf(self._next_id, lo, hi, elo, ehi)
            self._next_id += 1
            kids.append(kid)
        self._stats.tiles_split += 1
        own_path, pay_path = self._path(leaf, "xyz"), self._path(leaf, "pay")
        row = self._dtype.itemsize
        for a in range(0, leaf.count, _IO_ROWS):
            b = min(a + _IO_ROWS, leaf.count)
            xyz = np.fromfile(own_path, np.float64, count=3 * (b - a), offset=24 * a).reshape(-1, 3)
            rec = np.fromfile(pay_path, self._dtype, count=b - a, offset=row * a)
            upper = xyz[:, axis] >= mid
            for side, kid in enumerate(kids):
                mine = upper if side else ~upper
                if mine.any():
                    _append(self._path(kid, "xyz"), xyz[mine])
                    _append(self._path(kid, "pay"), rec[mine])
                    kid.count += int(mine.sum())
                    kid.dlo = np.minimum(kid.dlo, xyz[mine].min(axis=0))
                    kid.dhi = np.maximum(kid.dhi, xyz[mine].max(axis=0))
                other = xyz[~mine]
                near = other[_in_box(other, kid.elo, kid.ehi)]
                if near.size:
                    _append(self._path(kid, "halo"), near)
                    kid.halo_count += near.shape[0]
        for block in _blocks(self._path(leaf, "halo"), leaf.halo_count):
            for kid in kids:
                near = block[_in_box(block, kid.elo, kid.ehi)]
                if near.size:
                    _append(self._path(kid, "halo"), near)
                    kid.halo_count += near.shape[0]
        self._unlink(leaf)
        self._note_spill()
        out = []
        for kid in kids:
            if kid.count:
                out += self._split(kid)
            else:
                self._unlink(kid)
        return out

    # -- pass 1: neighbours ------------------------------------------------------------------

    def _search(
        self, pos: int, leaf: _Leaf, done: int, total: int, progress: ProgressFn | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """mu_p, sigma_p of the tile's points from its region, and which of them are exact.

        The others are queued for :meth:`_exact_search` with their region's (k+1)-th distance.
        """
        st, k = self._stats, self.neighbors
        own = self._read_xyz(leaf)
        halo = self._read_xyz(leaf, "halo")
        region = np.concatenate([own, halo]) if halo.size else own
        del halo
        st.max_region_points = max(st.max_region_points, region.shape[0])
        index = _KnnIndex(region, self.engine)
        del region
        self._note_rss()
        # A point whose k-th distance is at most its distance to the region's boundary has its
        # exact neighbours; faces beyond the cloud's bounding box are infinitely far.
        elo = np.where(leaf.elo <= self._gmin, -np.inf, leaf.elo)
        ehi = np.where(leaf.ehi >= self._gmax, np.inf, leaf.ehi)
        n = own.shape[0]
        mean = np.empty(n)
        std = np.empty(n)
        exact = np.empty(n, bool)
        chunk = 65_536  # query buffers ~200 MB
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            q = own[a:b]
            d = index.query(q, k + 1)
            reach = np.minimum((q - elo).min(axis=1), (ehi - q).min(axis=1))
            exact[a:b] = d[:, k] <= reach * (1.0 - 1e-12)  # reach is rounded once (2**-53)
            with np.errstate(invalid="ignore"):  # rows with inf are redone
                mean[a:b], std[a:b] = _stats(d[:, 1:])
            bad = np.flatnonzero(~exact[a:b])
            if bad.size:
                self._redo.add(pos, a + bad, q[bad], d[bad, k])
            self._note_rss()
            if progress:
                progress(done + b, total)
        mean[~exact] = np.nan
        std[~exact] = np.nan
        st.points_recomputed += int(n - exact.sum())
        return mean, std, exact

    def _exact_search(self, moments: _ExactMoments) -> None:
        """The queued points' exact mu_p, sigma_p, written into their tiles' stat files.

        A point's radius r bounds its (k + 1)-th distance counting itself (the region's, or, if
        the region held too few points, one from the tiles' bounds): every point within r lies
        in a tile whose bounds meet the point's cube of half-side r, so the nearest k + 1 among
        those tiles' points inside the cubes are the exact ones. Each such tile is read once per
        batch of 250 000 queued points; their candidates are pooled, in tile order, up to
        ``tile_points`` before a k-d tree is built and the pool's points are searched.
        """
        if self._redo.n == 0:
            return
        queued = self._redo.take()
        for a in range(0, queued[0].size, _REDO_BATCH):  # bounded memory: ~400 bytes a point
            self._exact_batch(moments, *(c[a : a + _REDO_BATCH] for c in queued))

    def _exact_batch(
        self,
        moments: _ExactMoments,
        leaf_pos: np.ndarray,
        rows: np.ndarray,
        pts: np.ndarray,
        radius: np.ndarray,
    ) -> None:
        k1 = self.neighbors + 1
        radius = radius.copy()
        unknown = ~np.isfinite(radius)
        if unknown.any():
            radius[unknown] = self._radius_bound(pts[unknown], k1)
        best = np.full((rows.size, k1), np.inf)
        lo_all, hi_all = self._bounds_lo, self._bounds_hi
        group = max(1, 2_000_000 // lo_all.shape[0])
        wanted: dict[int, list[np.ndarray]] = {}
        for a in range(0, rows.size, group):
            p3, r3 = pts[a : a + group, None, :], radius[a : a + group, None, None]
            meets = np.all((p3 - r3 <= hi_all[None]) & (lo_all[None] <= p3 + r3), axis=2)
            for u in np.flatnonzero(meets.any(axis=0)):
                wanted.setdefault(int(u), []).append(a + np.flatnonzero(meets[:, u]))
        # Tiles' candidates are pooled (in tile order) up to tile_points before a tree is built:
        # with tiles small against the cubes, a point is then searched a few times, not once per
        # tile. The pools are disjoint, so merging their nearest k + 1 gives the overall ones.
        pool: list[np.ndarray] = []
        pooled = 0
        queries: list[np.ndarray] = []
        todo = sorted(wanted.items())
        for step, (u, parts) in enumerate(todo):
            sel = np.concatenate(parts)
            cand = self._read_xyz(self._final[u])
            self._stats.regions_recomputed += 1
            cand = cand[_in_cubes(cand, pts[sel], radius[sel], lo_all[u], hi_all[u])]
            if cand.shape[0]:
                pool.append(cand)
                pooled += cand.shape[0]
                queries.append(sel)
            del cand
            if pool and (pooled >= self.tile_points or step == len(todo) - 1):
                sel = np.unique(np.concatenate(queries))
                d = _KnnIndex(np.concatenate(pool), self.engine).query(pts[sel], k1)
                pool, pooled, queries = [], 0, []
                best[sel] = np.sort(np.concatenate([best[sel], d], axis=1), axis=1)[:, :k1]
                del d
                self._note_rss()
        if not np.all(best[:, -1] <= radius * (1 + 1e-9)):  # cannot happen: the bound held
            raise DataError("tiled outlier filter: the exact neighbour search lost a neighbour")
        mean, std = _stats(best[:, 1:])
        moments.add(mean)
        for pos in np.unique(leaf_pos):
            mine = leaf_pos == pos
            leaf = self._final[int(pos)]
            path = self._path(leaf, "stat")
            stat = np.fromfile(path, np.float64).reshape(-1, 2)
            stat[rows[mine], 0] = mean[mine]
            stat[rows[mine], 1] = std[mine]
            stat.tofile(path)

    def _radius_bound(self, pts: np.ndarray, k1: int) -> np.ndarray:
        """An upper bound of each point's k1-th distance: tiles' farthest corners, nearest first."""
        out = np.empty(pts.shape[0])
        lo, hi, counts = self._bounds_lo, self._bounds_hi, self._counts
        for a in range(0, pts.shape[0], 256):
            p = pts[a : a + 256, None, :]
            far = np.sqrt((np.maximum(np.abs(p - lo[None]), np.abs(p - hi[None])) ** 2).sum(axis=2))
            order = np.argsort(far, axis=1)
            cum = np.cumsum(counts[order], axis=1)
            first = np.argmax(cum >= k1, axis=1)
            out[a : a + 256] = far[np.arange(far.shape[0]), order[np.arange(far.shape[0]), first]]
        return out

    def _note_rss(self) -> None:
        self._stats.peak_rss_bytes = max(self._stats.peak_rss_bytes, _rss_bytes())


_REDO_BATCH = 250_000  # points queued for the exact search before it runs (~100 MB)


class _Redo:
    """Points that failed the margin check, queued across tiles: (tile, row, xyz, radius)."""

    def __init__(self) -> None:
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.n = 0

    def add(self, pos: int, rows: np.ndarray, xyz: np.ndarray, radius: np.ndarray) -> None:
        self.parts.append((np.full(rows.size, pos, np.int64), rows, xyz.copy(), radius.copy()))
        self.n += rows.size

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        cols = [np.concatenate(c) for c in zip(*self.parts, strict=True)]
        self.parts, self.n = [], 0
        return cols[0], cols[1], cols[2], cols[3]


def _groups(ti: np.ndarray, tj: np.ndarray, rows: np.ndarray):
    """(i, j) and the rows of each tile, tiles in (i, j) order."""
    if rows.size == 0:
        return
    i0, j0 = int(ti.min()), int(tj.min())
    span = int(tj.max()) - j0 + 1
    key = (ti - i0) * span + (tj - j0)
    order = np.argsort(key, kind="stable")
    key = key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], key.size]
    for s0, s1 in zip(starts, ends, strict=True):
        kk = int(key[s0])
        yield (i0 + kk // span, j0 + kk % span), rows[order[s0:s1]]


def _append(path: Path, array: np.ndarray) -> None:
    with open(path, "ab") as fh:
        np.ascontiguousarray(array).tofile(fh)


def _blocks(path: Path, rows: int) -> Iterator[np.ndarray]:
    for a in range(0, rows, _IO_ROWS):
        b = min(a + _IO_ROWS, rows)
        yield np.fromfile(path, np.float64, count=3 * (b - a), offset=24 * a).reshape(-1, 3)


def _in_box(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((lo <= xyz) & (xyz <= hi), axis=1)


def _in_cubes(
    cand: np.ndarray, centres: np.ndarray, radius: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """A superset of the candidates inside any cube ``|p - centre|_inf <= radius``.

    XY: the cubes mark the cells of a grid over the tile's bounds (one cell wider each side, so
    rounding cannot drop a point); z: the span of all the cubes.
    """
    if cand.shape[0] == 0:
        return np.zeros(0, bool)
    cells = _MARK_CELLS
    size = np.maximum((hi[:2] - lo[:2]) / cells, 1e-300)
    c_lo = np.floor(np.clip((centres[:, :2] - radius[:, None] - lo[:2]) / size, -1, cells)) - 1
    c_hi = np.floor(np.clip((centres[:, :2] + radius[:, None] - lo[:2]) / size, -1, cells)) + 1
    c_lo = np.clip(c_lo, 0, cells - 1).astype(np.int64)
    c_hi = np.clip(c_hi, 0, cells - 1).astype(np.int64)
    diff = np.zeros((cells + 1, cells + 1), np.int64)
    np.add.at(diff, (c_lo[:, 0], c_lo[:, 1]), 1)
    np.add.at(diff, (c_hi[:, 0] + 1, c_lo[:, 1]), -1)
    np.add.at(diff, (c_lo[:, 0], c_hi[:, 1] + 1), -1)
    np.add.at(diff, (c_hi[:, 0] + 1, c_hi[:, 1] + 1), 1)
    marked = diff.cumsum(axis=0).cumsum(axis=1)[:cells, :cells] > 0
    ci = np.clip(np.floor((cand[:, :2] - lo[:2]) / size), 0, cells - 1).astype(np.int64)
    z_lo = float((centres[:, 2] - radius).min())
    z_hi = float((centres[:, 2] + radius).max())
    return marked[ci[:, 0], ci[:, 1]] & (z_lo <= cand[:, 2]) & (cand[:, 2] <= z_hi)


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm", encoding="ascii") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):  # pragma: no cover - not Linux
        return 0


@dataclass(frozen=True, eq=False)
class TiledOutlierResult(OutlierResult):
    """:class:`OutlierResult` of the tiled filter, with what it did."""

    stats: TiledOutlierStats | None = None


def tiled_statistical_outlier_filter(
    cloud: Cloud,
    *,
    neighbors: int = 50,
    std_multiplier: float = 0.15,
    engine: str = "open3d",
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
        for a in range(0, n, max(1, int(chunk_points))):
            f.add(cloud.select(slice(a, a + chunk_points)))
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
