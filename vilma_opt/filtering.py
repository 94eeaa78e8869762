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
nanoflann tree on all cores, float32 coordinates about the centroid; at 9 M points its decisions
equal scipy's float64 cKDTree's to 5 digits and it is 2.4x faster, see the benchmark) or from the
scan grid (``PAPER_GRID``): the points of a profile are a polyline ordered by beam, so many of a
point's nearest neighbours are among the nearest few dozen points of its own profile and the
closest beams of the neighbouring profiles. Those candidates are searched exactly; where a profile
has too few points, the point falls back to the k-d tree. The candidates are a subset, so the
search is approximate, and in this geometry not near-exact: profiles pile up near the wheel's
contact point (the instant centre of rotation) and profile lines from other parts of a turn, and
from other turns, cross on the walls, so a point's nearest neighbours are often in far-away
profiles. Measured at 9 M points (``benchmarks/bench_filter.py``): 81 % of its decisions equal
the exact ones and it is slower than the k-d tree, so it is not the default.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .config import FilterConfig, OutlierMethod, SinScore
from .errors import DataError
from .model import Cloud, ThetaSeries

ProgressFn = Callable[[float, float], None]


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
    limit = float(accept_score)

    def step(total: float, x: float) -> float:
        return (total if total < limit else 0.0) + x

    def clamped_step(total: float, x: float) -> float:
        return max(0.0, (total if total < limit else 0.0) + x)

    # S after adding point i's value, before the reset the acceptance causes.
    fn = clamped_step if score is SinScore.CLAMPED else step
    totals = np.fromiter(itertools.accumulate(s.tolist(), fn), float, count=s.size)
    keep = np.empty(cloud.points_xyz.shape[0], bool)
    keep[order] = totals >= limit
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
) -> OutlierResult:
    """Step two (Sec. 3.3): statistical outlier removal, by default with the paper's rule."""
    method = OutlierMethod(method)
    n = len(cloud)
    if n <= neighbors:
        raise DataError(f"outlier removal needs more than {neighbors} points, the cloud has {n}")
    if method is OutlierMethod.OPEN3D:
        return _open3d_filter(cloud, neighbors, std_multiplier)
    if method is OutlierMethod.PAPER_KDTREE:
        mean, std = knn_distance_stats_kdtree(cloud.points_xyz, neighbors, progress=progress)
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
    """Keep mask and threshold of Sec. 3.3: reject ``mu_p + sigma_p > mu + sigma * m_sd``."""
    threshold = float(mean_distance_m.mean() + std_multiplier * mean_distance_m.std())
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
    chunk: int = 200_000,
    progress: ProgressFn | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the distances to each point's ``neighbors`` nearest others, from a k-d tree.

    For every point, or only for the indices ``queries``. ``engine="open3d"`` (default) uses
    Open3D's nanoflann k-d tree on all cores with float32 coordinates about the centroid (3x faster
    than scipy here; rounding ~1e-6 m at 20 m from the centroid); ``"scipy"`` is scipy's cKDTree in
    float64, the exact reference.
    """
    pts = np.asarray(points_xyz, np.float64)
    q_idx = np.arange(pts.shape[0]) if queries is None else np.asarray(queries)
    mean = np.empty(q_idx.size)
    std = np.empty(q_idx.size)
    if engine == "scipy":
        from scipy.spatial import cKDTree

        tree = cKDTree(pts)

        def search(a: int, b: int) -> np.ndarray:
            return tree.query(pts[q_idx[a:b]], k=neighbors + 1, workers=-1)[0]

    elif engine == "open3d":
        from ._deps import import_open3d

        o3d = import_open3d()
        local = (pts - pts.mean(axis=0)).astype(np.float32)
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(local))
        if not nns.knn_index():
            raise DataError("Open3D could not build its k-d tree")

        def search(a: int, b: int) -> np.ndarray:
            _, d2 = nns.knn_search(o3d.core.Tensor(local[q_idx[a:b]]), neighbors + 1)
            return np.sort(np.sqrt(d2.numpy().astype(np.float64)), axis=1)

    else:
        raise ValueError(f"unknown k-d tree engine {engine!r}")
    for a in range(0, q_idx.size, chunk):
        b = min(a + chunk, q_idx.size)
        mean[a:b], std[a:b] = _stats(search(a, b)[:, 1:])  # column 0 is the point itself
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
