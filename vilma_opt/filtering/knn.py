"""Exact k nearest neighbour distances: an index whose sorted float64 distances depend only on
the point set and the query point (not on the tree, the engine or the tile the set was cut
from), and the mean and std of each point's distances to its nearest others."""

from __future__ import annotations

import numpy as np

from ..errors import DataError
from ..numerics import ProgressFn
from .octree import OctreeIndex, knn_self_stats, morton_keys

ENGINES = ("octree", "open3d", "scipy")  # octree: the default (:mod:`.octree`), ~7x open3d
_O3D_EXTRA = 4  # candidates beyond the kq needed (at 3 M points 0.05 % of queries then retry)
_F32_SLACK = 2.0**-21  # |float32 distance - true distance| <= slack * (R + d), R = largest |coord|
_QUERY_ELEMENTS = 2_000_000  # open3d: queries x candidates per knn_search call (~60 MB)
_O3D_MIN_POINTS = 20_000  # smaller sets use scipy's tree: the same distances, less overhead


class KnnIndex:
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
    ``octree``: best-first walks of an implicit octree over Morton-sorted points
    (:class:`~vilma_opt.filtering.octree.OctreeIndex`, compiled, the same numbers; the engine for
    few queries; a set's own points all at once: :func:`knn_distance_stats_kdtree`).
    """

    def __init__(self, points: np.ndarray, engine: str = "octree") -> None:
        self.points = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        self.n = int(self.points.shape[0])
        check_engine(engine)
        self.engine = engine if self.n >= _O3D_MIN_POINTS or engine == "octree" else "scipy"
        if self.engine == "octree":
            self._octree = OctreeIndex(self.points)
        elif self.engine == "scipy":
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points)
        else:
            from .._deps import import_open3d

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
        if self.engine == "octree":
            return self._octree.query(q, kq)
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


def check_engine(engine: str) -> None:
    """ValueError unless ``engine`` is one of :data:`ENGINES`."""
    if engine not in ENGINES:
        raise ValueError(f"unknown nearest-neighbour engine {engine!r} ({', '.join(ENGINES)})")


def _morton_order(points: np.ndarray) -> np.ndarray:
    """A permutation putting (N, 3) points in Z-curve order (the octree's 21-bit Morton keys)."""
    if points.shape[0] < 2:
        return np.arange(points.shape[0])
    return np.argsort(morton_keys(points, finite_only=False)[0])


def distance_stats(distances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row: the mean and the (population) std of the distances, in float64."""
    d = distances.astype(np.float64)
    return d.mean(axis=1), d.std(axis=1)


def knn_distance_stats_kdtree(
    points_xyz: np.ndarray,
    neighbors: int,
    *,
    queries: np.ndarray | None = None,
    engine: str = "octree",
    chunk: int = 65_536,
    progress: ProgressFn | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the distances to each point's ``neighbors`` nearest others.

    For every point, or only for the indices ``queries``. Every engine gives the exact float64
    distances and the same numbers bit for bit: ``"octree"`` (default,
    :func:`~vilma_opt.filtering.octree.knn_self_stats`: an implicit octree over Morton-sorted
    points, compiled, ~7x faster than open3d's path at 3.5 M points); ``"open3d"``: candidates
    from Open3D's nanoflann k-d tree in float32 about the centroid, their distances recomputed in
    float64 (:class:`KnnIndex`); ``"scipy"``: scipy's cKDTree in float64, the reference.
    """
    check_engine(engine)
    pts = np.asarray(points_xyz, np.float64)
    if engine == "octree":
        return _octree_stats(pts, neighbors, queries, progress)
    q_idx = np.arange(pts.shape[0]) if queries is None else np.asarray(queries)
    mean = np.empty(q_idx.size)
    std = np.empty(q_idx.size)
    index = KnnIndex(pts, engine)
    for a in range(0, q_idx.size, chunk):
        b = min(a + chunk, q_idx.size)
        d = index.query(pts[q_idx[a:b]], neighbors + 1)
        mean[a:b], std[a:b] = distance_stats(d[:, 1:])  # column 0 is the point itself
        if progress:
            progress(b, q_idx.size)
    return mean, std


def _octree_stats(
    pts: np.ndarray, neighbors: int, queries: np.ndarray | None, progress: ProgressFn | None
) -> tuple[np.ndarray, np.ndarray]:
    """knn_self_stats for all points or the indices ``queries`` (put first in the set)."""
    n = pts.shape[0]
    if n <= neighbors:  # as KnnIndex: the rows end in inf (mean inf, std nan)
        m = n if queries is None else np.size(queries)
        return np.full(m, np.inf), np.full(m, np.nan)
    if queries is None:
        mean, std, _ = knn_self_stats(pts, neighbors, progress=progress)
        return mean, std
    unique, inverse = np.unique(np.asarray(queries, np.int64), return_inverse=True)
    rest = np.ones(n, bool)
    rest[unique] = False
    reordered = np.concatenate([pts[unique], pts[rest]])
    mean, std, _ = knn_self_stats(reordered, neighbors, unique.size, progress=progress)
    return mean[inverse], std[inverse]
