"""Exact k-nearest-neighbour statistics of a point set's own points, from an implicit octree.

The points are sorted once by the Morton (Z curve) key of a fine grid (2**21 cells an axis over
the set's bounding cube). A cell at level s (side ``h * 2**s``) is then a contiguous run of the
sorted points, found by binary search, so every level of an octree comes from the one sort.

1. **Leaves**, top down: a cell whose 3 x 3 x 3 block of cells (itself and its 26 neighbours)
   holds more than :data:`LEAF_CANDIDATES` points is split into its occupied children. The
   density sets the level, so a wall at 0.5 m and one at 30 m each get cells of their own size.
2. **Block search**: each point is ranked against its leaf's block only (the queries of a cell
   share it). The result is exact when the (k+1)-th distance is below the point's distance to
   the block's boundary, as every point outside is at least that far. The previous query's
   (k+1)-th distance plus the step between the two bounds this one's (triangle inequality), so
   only the candidates within it are ranked: a bucket select, then an insertion sort.
3. A point not proven exact is searched in its parent cell's block (twice as wide) if that holds
   at most :data:`PARENT_CANDIDATES` points, and otherwise by a **best-first walk** of the octree
   (nodes in order of their distance to the point, those beyond the current (k+1)-th distance
   pruned), exact by construction whatever the density around (isolated outliers included).

The numbers are those of :class:`~vilma_opt.filtering.knn.KnnIndex` and
:func:`~vilma_opt.filtering.knn.distance_stats` bit for bit: distances ``sqrt((dx^2 + dy^2) +
dz^2)`` in float64 from the original coordinates, sorted, and their mean and population std
summed in numpy's own order (its pairwise summation, tested against numpy), so the paper's rule
decides exactly as with the k-d trees. Boundary and pruning tests allow for the rounding of the
grid's cell bounds (:data:`_MARGIN_RTOL` of the extent). Compiled with numba, parallel over cells
(block searches) and points (best-first walks); every kernel is loaded by
:func:`vilma_opt.run.kernels.warm_up`.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import DataError
from ..numerics import ProgressFn

BITS = 21  # Morton bits an axis (63 in all)
LEAF_CANDIDATES = 512  # a leaf's block holds at most this many points (unless at level 0)
PARENT_CANDIDATES = 4 * LEAF_CANDIDATES  # the second search's largest block
PROGRESS_POINTS = 1_000_000  # points searched between progress reports
_MARGIN_RTOL = 1e-12  # the boundary distance's rounding, relative to the cloud's extent


def morton_keys(
    points: np.ndarray, *, finite_only: bool = True
) -> tuple[np.ndarray, np.ndarray, float]:
    """Morton keys (uint64) of (N >= 1, 3) points on the 2**21 grid over their bounding cube.

    Returns the keys, the grid's origin (3,) and its cell side h (m). A coordinate that is not
    finite: DataError, unless ``finite_only=False`` (its key is then arbitrary).
    """
    lo, hi, finite = _bounds(points)
    if finite_only and not finite:
        raise DataError("the k-nearest-neighbour search needs finite coordinates")
    extent = float((hi - lo).max())
    h = extent / (2**BITS - 1) if extent > 0 else 1.0
    return _keys(points, lo, h), lo, h


def knn_self_stats(
    points: np.ndarray,
    neighbors: int,
    n_queries: int | None = None,
    *,
    progress: ProgressFn | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std of the distances to each point's ``neighbors`` nearest others, and its
    (neighbors + 1)-th distance counting itself, for the first ``n_queries`` points (all).

    Equal bit for bit to ``distance_stats(d[:, 1:])`` and ``d[:, -1]`` with ``d =
    KnnIndex(points).query(points[:n_queries], neighbors + 1)``. ``progress(done, total)`` is
    called as the queries are searched. Fewer than neighbors + 1 points, or a coordinate that is
    not finite: DataError.
    """
    pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    n = pts.shape[0]
    nq = n if n_queries is None else int(n_queries)
    kq = int(neighbors) + 1
    if neighbors < 1 or not 0 <= nq <= n:
        raise ValueError(f"need neighbors >= 1 and 0 <= n_queries <= {n}, not {neighbors}, {nq}")
    if n < kq:
        raise DataError(f"the k-nearest-neighbour search needs {kq} points, the set has {n}")
    key, lo, h = morton_keys(pts)  # DataError for a coordinate that is not finite
    order = np.argsort(key)
    key, sorted_pts = _gather(key, pts, order)
    top = BITS
    levels, starts, ends = _leaves(key, top, LEAF_CANDIDATES)
    tol = _MARGIN_RTOL * (2**BITS) * h
    # The results go straight to the points' input order (order[i] for sorted point i); a few
    # arrays the size of the cloud, each written once (a fresh page costs ~us on a VM).
    mean = np.empty(nq)
    std = np.empty(nq)
    kth = np.empty(nq)
    want = _wants(levels, starts, ends, order, nq)  # the level to search a point at, -1: none
    failed = np.zeros(n, bool)
    # The leaves in groups of ~PROGRESS_POINTS points, for progress (parallel within a group).
    cuts = np.searchsorted(ends, np.arange(PROGRESS_POINTS, n, PROGRESS_POINTS)).tolist()
    for a, b in zip([0, *cuts], [*cuts, levels.size]):
        if b > a:
            failed |= _search_cells(
                sorted_pts, key, lo, h, tol, levels[a:b], starts[a:b], ends[a:b], want, kq, top,
                n, order, mean, std, kth,
            )
        if progress and b > 0:
            progress(int(np.count_nonzero(order[: ends[b - 1]] < nq)), nq)
    if failed.any():
        want = np.where(failed, want + np.int8(1), np.int8(-1))
        levels, starts, ends = _cells_of(key, want, top)
        failed = _search_cells(
            sorted_pts, key, lo, h, tol, levels, starts, ends, want, kq, top,
            PARENT_CANDIDATES, order, mean, std, kth,
        )
    walk = np.flatnonzero(failed)
    _best_first(sorted_pts, key, lo, h, tol, walk, kq, top, order, mean, std, kth)
    return mean, std, kth


class OctreeIndex:
    """Exact sorted float64 distances from any query points to their ``kq`` nearest points of a
    set (:class:`~vilma_opt.filtering.knn.KnnIndex`'s numbers), by best-first walks of the
    implicit octree: for few queries, or queries not in the set (the tiled filter's recomputed
    points); a set's own points all at once are :func:`knn_self_stats`' job."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        self.n = int(pts.shape[0])
        if self.n:
            key, self._lo, self._h = morton_keys(pts)
            self._key, self._pts = _gather(key, pts, np.argsort(key))
            self._tol = _MARGIN_RTOL * (2**BITS) * self._h

    def query(self, queries: np.ndarray, kq: int) -> np.ndarray:
        q = np.ascontiguousarray(queries, np.float64).reshape(-1, 3)
        if self.n == 0 or q.shape[0] == 0:
            return np.full((q.shape[0], kq), np.inf)
        if not np.isfinite(q).all():
            raise DataError("the k-nearest-neighbour search needs finite query coordinates")
        return _walk_rows(self._pts, self._key, self._lo, self._h, self._tol, q, kq, BITS)


@njit(cache=True, parallel=True)
def _wants(levels, starts, ends, order, nq):
    """Each sorted point's leaf level if it is a query (order < nq), else -1 (int8)."""
    want = np.empty(order.size, np.int8)
    for c in prange(levels.size):
        for i in range(starts[c], ends[c]):
            want[i] = levels[c] if order[i] < nq else -1
    return want


def _cells_of(
    key: np.ndarray, want: np.ndarray, top: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distinct cells (level, start, end) holding the points to search (want >= 0)."""
    idx = np.flatnonzero(want >= 0)
    levels, starts, ends = [], [], []
    for level in np.unique(want[idx]).tolist():
        shift = np.uint64(3 * level)
        prefix = key[idx[want[idx] == level]] >> shift  # sorted, as the keys are
        prefix = prefix[np.concatenate(([True], prefix[1:] != prefix[:-1]))]
        starts.append(np.searchsorted(key, prefix << shift, side="left"))
        if level >= top:
            ends.append(np.full(prefix.size, key.size))
        else:
            ends.append(np.searchsorted(key, (prefix + np.uint64(1)) << shift, side="left"))
        levels.append(np.full(prefix.size, level, np.int64))
    return np.concatenate(levels), np.concatenate(starts), np.concatenate(ends)


@njit(cache=True)
def _spread1(v):
    v = np.uint64(v) & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


@njit(cache=True)
def _compact1(v):
    v = v & np.uint64(0x1249249249249249)
    v = (v | (v >> np.uint64(2))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v >> np.uint64(4))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v >> np.uint64(8))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v >> np.uint64(16))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v >> np.uint64(32))) & np.uint64(0x1FFFFF)
    return np.int64(v)


@njit(cache=True)
def _lower_bound(key, value):
    return _lower_bound_in(key, value, 0, key.size)


@njit(cache=True)
def _lower_bound_from(key, value, start):
    """The first index >= start whose key is >= value, by galloping from start (a cell's end,
    searched from its start: ~log2 of the cell's size steps instead of the array's)."""
    n = key.size
    step = 1
    hi = start
    while hi < n and key[hi] < value:
        start = hi + 1
        hi = start + step
        step *= 2
    return _lower_bound_in(key, value, start, min(hi, n))


@njit(cache=True)
def _lower_bound_in(key, value, lo, hi):
    while lo < hi:
        mid = (lo + hi) >> 1
        if key[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def _bounds(points):
    """The bounding box's corners, and whether every coordinate is finite."""
    lo = points[0].copy()
    hi = points[0].copy()
    finite = True
    for i in range(points.shape[0]):
        for a in range(3):
            v = points[i, a]
            finite &= np.isfinite(v)
            lo[a] = min(lo[a], v)
            hi[a] = max(hi[a], v)
    return lo, hi, finite


@njit(cache=True, parallel=True)
def _gather(key, points, order):
    n = order.size
    out_key = np.empty(n, np.uint64)
    out = np.empty((n, 3))
    for i in prange(n):
        j = order[i]
        out_key[i] = key[j]
        out[i, 0] = points[j, 0]
        out[i, 1] = points[j, 1]
        out[i, 2] = points[j, 2]
    return out_key, out


@njit(cache=True, parallel=True)
def _keys(points, lo, h):
    n = points.shape[0]
    out = np.empty(n, np.uint64)
    top = (1 << BITS) - 1
    for i in prange(n):
        c0 = min(max(np.int64(np.floor((points[i, 0] - lo[0]) / h)), 0), top)
        c1 = min(max(np.int64(np.floor((points[i, 1] - lo[1]) / h)), 0), top)
        c2 = min(max(np.int64(np.floor((points[i, 2] - lo[2]) / h)), 0), top)
        out[i] = _spread1(c0) | (_spread1(c1) << np.uint64(1)) | (_spread1(c2) << np.uint64(2))
    return out


@njit(cache=True)
def _block_runs(key, prefix, level, top, run_a, run_b):
    """The runs of sorted points [run_a, run_b) of the 3 x 3 x 3 block of level-``level`` cells
    around the cell ``prefix`` (at most 27, the occupied ones); returns (runs, points)."""
    n = key.size
    shift = np.uint64(3 * level)
    cx = _compact1(prefix)
    cy = _compact1(prefix >> np.uint64(1))
    cz = _compact1(prefix >> np.uint64(2))
    side = 1 << (top - level)
    runs = 0
    total = 0
    for dx in range(-1, 2):
        x = cx + dx
        if x < 0 or x >= side:
            continue
        for dy in range(-1, 2):
            y = cy + dy
            if y < 0 or y >= side:
                continue
            for dz in range(-1, 2):
                z = cz + dz
                if z < 0 or z >= side:
                    continue
                nb = _spread1(x) | (_spread1(y) << np.uint64(1)) | (_spread1(z) << np.uint64(2))
                a = _lower_bound(key, nb << shift)
                b = n if level >= top else _lower_bound_from(key, (nb + np.uint64(1)) << shift, a)
                if b > a:
                    run_a[runs] = a
                    run_b[runs] = b
                    runs += 1
                    total += b - a
    return runs, total


@njit(cache=True)
def _block_count(key, prefix, level, top):
    """Points in the 3 x 3 x 3 block of level-``level`` cells around the cell ``prefix``."""
    runs = np.empty(27, np.int64)
    return _block_runs(key, prefix, level, top, runs, runs.copy())[1]


@njit(cache=True, parallel=True)
def _leaves(key, top, limit):
    """(level, start, end) of the octree's leaves sorted by start, top-down: a cell whose block
    holds more than ``limit`` points is split into its occupied children, down to level 0."""
    n = key.size
    out_level = np.empty(n, np.int64)
    out_start = np.empty(n, np.int64)
    out_end = np.empty(n, np.int64)
    found = 0
    start = np.zeros(1, np.int64)
    end = np.full(1, n, np.int64)
    for level in range(top, -1, -1):
        m = start.size
        split = np.zeros(m, np.bool_)
        shift = np.uint64(3 * level)
        for c in prange(m):
            if level > 0:
                split[c] = _block_count(key, key[start[c]] >> shift, level, top) > limit
        kids = 0
        for c in range(m):
            if split[c]:
                kids += 8
            else:
                out_level[found] = level
                out_start[found] = start[c]
                out_end[found] = end[c]
                found += 1
        if kids == 0:
            break
        # Each split cell's 8 children's starts (searched within the cell), in parallel.
        bound = np.empty((m, 9), np.int64)
        cshift = np.uint64(3 * (level - 1))
        for c in prange(m):
            if not split[c]:
                continue
            prefix = key[start[c]] >> shift
            bound[c, 0] = start[c]
            bound[c, 8] = end[c]
            for q in range(1, 8):
                v = ((prefix << np.uint64(3)) | np.uint64(q)) << cshift
                bound[c, q] = _lower_bound_in(key, v, bound[c, q - 1], end[c])
        child_start = np.empty(kids, np.int64)
        child_end = np.empty(kids, np.int64)
        j = 0
        for c in range(m):
            if not split[c]:
                continue
            for q in range(8):
                if bound[c, q + 1] > bound[c, q]:
                    child_start[j] = bound[c, q]
                    child_end[j] = bound[c, q + 1]
                    j += 1
        start = child_start[:j]
        end = child_end[:j]
    order = np.argsort(out_start[:found])
    return out_level[:found][order], out_start[:found][order], out_end[:found][order]


@njit(cache=True)
def _block_sum(x, a, n):
    """numpy's pairwise sum of x[a:a+n] for n <= 128: a plain loop below 8 values, otherwise
    eight accumulators (numpy/_core/src/umath/loops_utils.h.src)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += x[a + i]
        return res
    r0, r1, r2, r3 = x[a], x[a + 1], x[a + 2], x[a + 3]
    r4, r5, r6, r7 = x[a + 4], x[a + 5], x[a + 6], x[a + 7]
    i = 8
    while i < n - (n % 8):
        r0 += x[a + i]
        r1 += x[a + i + 1]
        r2 += x[a + i + 2]
        r3 += x[a + i + 3]
        r4 += x[a + i + 4]
        r5 += x[a + i + 5]
        r6 += x[a + i + 6]
        r7 += x[a + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += x[a + i]
        i += 1
    return res


@njit(cache=True)
def _pairwise_sum(x, a, n):
    """numpy's pairwise sum of x[a:a+n]: above 128 values, the sum of the two halves' (split on
    a multiple of 8), each summed the same way. numpy recurses; this walks the same tree with a
    stack (numba's cache does not reload recursive functions safely: a segmentation fault)."""
    if n <= 128:
        return _block_sum(x, a, n)
    seg_a = np.empty(64, np.int64)
    seg_n = np.empty(64, np.int64)
    left = np.empty(64)  # a frame's left half's sum, once known
    stage = np.empty(64, np.int64)  # 0: the left half next, 1: the right half next
    top = 0
    seg_a[0], seg_n[0], stage[0] = a, n, 0
    while True:
        half = seg_n[top] // 2
        half -= half % 8
        if stage[top] == 0:
            ca, cn = seg_a[top], half
        else:
            ca, cn = seg_a[top] + half, seg_n[top] - half
        if cn > 128:
            top += 1
            seg_a[top], seg_n[top], stage[top] = ca, cn, 0
            continue
        value = _block_sum(x, ca, cn)
        while True:  # hand the sum to its frame; a frame with both halves hands on its own
            if stage[top] == 0:
                left[top] = value
                stage[top] = 1
                break
            value = left[top] + value
            top -= 1
            if top < 0:
                return value


@njit(cache=True)
def _row_stats(d, kq):
    """numpy's d[1:kq].mean() and .std() (population), summed in numpy's order."""
    n = kq - 1
    mean = _pairwise_sum(d, 1, n) / n
    sq = d[kq:]  # scratch after the row
    for i in range(n):
        e = d[1 + i] - mean
        sq[i] = e * e
    return mean, np.sqrt(_pairwise_sum(sq, 0, n) / n)


@njit(cache=True)
def _smallest_sorted(a, n, k, hi, out, counts):
    """The k smallest of a[:n] (non-negative, at most ``hi``, n >= k), sorted, into out[:k].

    A bucket select: the values are counted into ``counts.size`` buckets over [0, hi], the
    buckets up to the one where the count reaches k are scattered in bucket order into ``out``
    and that nearly sorted run is insertion-sorted (squared distances to a surface's points are
    near uniform, so a bucket holds ~1 value and the sort is ~linear).
    """
    buckets = counts.size
    scale = (buckets - 1) / hi if hi > 0.0 else 0.0
    if not scale < 1e300:  # hi subnormal: one bucket
        scale = 0.0
    counts[:] = 0
    for i in range(n):
        counts[np.int64(a[i] * scale)] += 1
    reach = 0
    last = 0
    while reach + counts[last] < k:
        reach += counts[last]
        last += 1
    total = 0
    for b in range(last + 1):
        c = counts[b]
        counts[b] = total
        total += c
    for i in range(n):
        b = np.int64(a[i] * scale)
        if b <= last:
            out[counts[b]] = a[i]
            counts[b] += 1
    _insertion_sort(out, total)


@njit(cache=True)
def _insertion_sort(a, n):
    for i in range(1, n):
        v = a[i]
        j = i - 1
        while j >= 0 and a[j] > v:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = v


@njit(cache=True)
def _search_cell(
    pts, key, lo, h, margin_tol, level, s, e, want, kq, top, cap, order, mean, std, kth, failed
):
    """The block search of one cell (a function of its own, not the body of the prange loop:
    numba's parallel loop bodies are kept to a call, as a walk's growing heap inside one once
    gave wrong neighbours)."""
    n = pts.shape[0]
    any_todo = False
    for i in range(s, e):
        if want[i] == level:
            any_todo = True
            break
    if not any_todo:
        return
    shift = np.uint64(3 * level)
    prefix = key[s] >> shift
    cx = _compact1(prefix)
    cy = _compact1(prefix >> np.uint64(1))
    cz = _compact1(prefix >> np.uint64(2))
    side = 1 << (top - level)
    # The block's runs of sorted points (at most 27) and its total size.
    run_a = np.empty(27, np.int64)
    run_b = np.empty(27, np.int64)
    runs, total = _block_runs(key, prefix, level, top, run_a, run_b)
    if total > cap:
        for i in range(s, e):
            if want[i] == level:
                failed[i] = True
        return
    cx_ = np.empty(total)
    cy_ = np.empty(total)
    cz_ = np.empty(total)
    m = 0
    for r in range(runs):
        for j in range(run_a[r], run_b[r]):
            cx_[m] = pts[j, 0]
            cy_[m] = pts[j, 1]
            cz_[m] = pts[j, 2]
            m += 1
    everything = total == n
    # The block's boundary (faces beyond the grid are infinitely far).
    size = h * (1 << level)
    x_lo = lo[0] + (cx - 1) * size if cx > 0 else -np.inf
    x_hi = lo[0] + (cx + 2) * size if cx + 1 < side else np.inf
    y_lo = lo[1] + (cy - 1) * size if cy > 0 else -np.inf
    y_hi = lo[1] + (cy + 2) * size if cy + 1 < side else np.inf
    z_lo = lo[2] + (cz - 1) * size if cz > 0 else -np.inf
    z_hi = lo[2] + (cz + 2) * size if cz + 1 < side else np.inf
    d2 = np.empty(total)
    near = np.empty(total)
    row = np.empty(2 * kq)
    out = np.empty(total)
    counts = np.empty(_BUCKETS, np.int64)
    prev = -1
    for i in range(s, e):
        if want[i] != level:
            continue
        if total < kq:
            failed[i] = True
            continue
        qx, qy, qz = pts[i, 0], pts[i, 1], pts[i, 2]
        if not everything:
            gx = min(qx - x_lo, x_hi - qx)
            gy = min(qy - y_lo, y_hi - qy)
            gz = min(qz - z_lo, z_hi - qz)
            margin = min(gx, min(gy, gz)) - margin_tol
        else:
            margin = np.inf
        # Any bound with k + 1 candidates within it holds the k + 1 nearest, and the margin
        # proves them exact. The previous query's (k+1)-th distance plus the step between
        # the two is such a bound (triangle inequality; 1e-9 for the rounding) and is
        # tighter: only the candidates within both are ranked.
        bound = margin
        if prev >= 0:
            fx, fy, fz = qx - pts[prev, 0], qy - pts[prev, 1], qz - pts[prev, 2]
            step = np.sqrt(fx * fx + fy * fy + fz * fz)
            bound = min(bound, (kth[order[prev]] + step) * (1.0 + 1e-9))
        bound2 = bound * bound
        for j in range(total):  # a loop of its own, so that it vectorises
            ex = cx_[j] - qx
            ey = cy_[j] - qy
            ez = cz_[j] - qz
            d2[j] = (ex * ex + ey * ey) + ez * ez
        got = 0
        for j in range(total):
            near[got] = d2[j]
            got += d2[j] <= bound2
        if got < kq:
            if bound == margin:
                failed[i] = True  # fewer than k + 1 points within the margin
                continue
            got = 0
            bound2 = margin * margin
            for j in range(total):
                near[got] = d2[j]
                got += d2[j] <= bound2
            if got < kq:
                failed[i] = True
                continue
        hi = bound2  # the buckets' range
        if not hi < np.inf:
            hi = 0.0
            for j in range(got):
                hi = max(hi, near[j])
        _smallest_sorted(near, got, kq, hi, out, counts)
        for j in range(kq):
            row[j] = np.sqrt(out[j])
        o = order[i]
        mean[o], std[o] = _row_stats(row, kq)
        kth[o] = row[kq - 1]
        prev = i


@njit(cache=True, parallel=True)
def _search_cells(
    pts, key, lo, h, margin_tol, levels, starts, ends, want, kq, top, cap, order, mean, std, kth
):
    """Search each cell's points to be searched at its level (``want``) among the cell's 3 x 3 x 3
    block; returns the points whose result is not proven exact, or whose block holds more than
    ``cap`` points (to search otherwise)."""
    n = pts.shape[0]
    failed = np.zeros(n, np.bool_)
    for c in prange(starts.size):
        _search_cell(
            pts, key, lo, h, margin_tol, levels[c], starts[c], ends[c], want, kq, top, cap,
            order, mean, std, kth, failed,
        )
    return failed


@njit(cache=True)
def _heap_push(hd, hl, hp, size, d, level, prefix):
    """Push onto the min-heap (hd: box distance, hl: level, hp: prefix) of ``size`` nodes."""
    i = size
    while i > 0:
        parent = (i - 1) >> 1
        if hd[parent] <= d:
            break
        hd[i], hl[i], hp[i] = hd[parent], hl[parent], hp[parent]
        i = parent
    hd[i], hl[i], hp[i] = d, level, prefix


@njit(cache=True)
def _heap_pop(hd, hl, hp, size):
    """Remove the heap's root (the caller read it first); returns the new size."""
    size -= 1
    d, level, prefix = hd[size], hl[size], hp[size]
    i = 0
    while True:
        c = 2 * i + 1
        if c >= size:
            break
        if c + 1 < size and hd[c + 1] < hd[c]:
            c += 1
        if hd[c] >= d:
            break
        hd[i], hl[i], hp[i] = hd[c], hl[c], hp[c]
        i = c
    hd[i], hl[i], hp[i] = d, level, prefix
    return size


@njit(cache=True)
def _max_heap_replace(a, k, v):
    """Replace the root of the max-heap a[:k] by v (smaller) and sift it down."""
    i = 0
    while True:
        c = 2 * i + 1
        if c >= k:
            break
        if c + 1 < k and a[c + 1] > a[c]:
            c += 1
        if a[c] <= v:
            break
        a[i] = a[c]
        i = c
    a[i] = v


@njit(cache=True)
def _max_heap_push(a, k, v):
    i = k
    while i > 0:
        parent = (i - 1) >> 1
        if a[parent] >= v:
            break
        a[i] = a[parent]
        i = parent
    a[i] = v


@njit(cache=True)
def _box_distance(q0, q1, q2, lo, size, cx, cy, cz):
    """Distance from the point to the cell (cx, cy, cz) of side ``size`` (0 inside)."""
    total = 0.0
    for axis in range(3):
        c = cx if axis == 0 else (cy if axis == 1 else cz)
        v = q0 if axis == 0 else (q1 if axis == 1 else q2)
        a = lo[axis] + c * size
        b = a + size
        g = a - v if v < a else (v - b if v > b else 0.0)
        total += g * g
    return np.sqrt(total)


_BUCKETS = 128  # of the bucket select
_SCAN_POINTS = 24  # a node of at most this many points is scanned rather than split


@njit(cache=True)
def _walk(pts, key, lo, h, margin_tol, q0, q1, q2, kq, top, best):
    """The squared distances from (q0, q1, q2) to its kq nearest points of the set, as a max-heap
    in best[:count] (count = min(kq, n), returned), by a best-first walk of the implicit octree:
    nodes in order of their distance to the query, a node farther than the current kq-th distance
    (less the rounding) pruned, small nodes (and level 0) scanned. Any query point, in the set or
    not."""
    n = pts.shape[0]
    cap = 256
    hd = np.empty(cap)
    hl = np.empty(cap, np.int64)
    hp = np.empty(cap, np.uint64)
    count = 0
    _heap_push(hd, hl, hp, 0, 0.0, top, np.uint64(0))
    size = 1
    while size > 0:
        d, level, prefix = hd[0], hl[0], hp[0]
        size = _heap_pop(hd, hl, hp, size)
        if count == kq and d - margin_tol > np.sqrt(best[0]):
            break  # every remaining node is at least this far
        shift = np.uint64(3 * level)
        a = _lower_bound(key, prefix << shift)
        b = n if level >= top else _lower_bound_from(key, (prefix + np.uint64(1)) << shift, a)
        if b - a <= _SCAN_POINTS or level == 0:
            for j in range(a, b):
                ex = pts[j, 0] - q0
                ey = pts[j, 1] - q1
                ez = pts[j, 2] - q2
                d2 = (ex * ex + ey * ey) + ez * ez
                if count < kq:
                    _max_heap_push(best, count, d2)
                    count += 1
                elif d2 < best[0]:
                    _max_heap_replace(best, kq, d2)
            continue
        child_size = h * (1 << (level - 1))
        cshift = np.uint64(3 * (level - 1))
        ca = a
        for c in range(8):
            child = (prefix << np.uint64(3)) | np.uint64(c)
            cb = b if c == 7 else _lower_bound_in(key, (child + np.uint64(1)) << cshift, ca, b)
            if cb > ca:
                x = _compact1(child)
                y = _compact1(child >> np.uint64(1))
                z = _compact1(child >> np.uint64(2))
                cd = _box_distance(q0, q1, q2, lo, child_size, x, y, z)
                if not (count == kq and cd - margin_tol > np.sqrt(best[0])):
                    if size == cap:
                        cap *= 2
                        hd2 = np.empty(cap)
                        hl2 = np.empty(cap, np.int64)
                        hp2 = np.empty(cap, np.uint64)
                        hd2[:size] = hd[:size]
                        hl2[:size] = hl[:size]
                        hp2[:size] = hp[:size]
                        hd, hl, hp = hd2, hl2, hp2
                    _heap_push(hd, hl, hp, size, cd, level - 1, child)
                    size += 1
            ca = cb
    return count


@njit(cache=True, parallel=True)
def _best_first(pts, key, lo, h, margin_tol, queries, kq, top, order, mean, std, kth):
    """Exact statistics of each query (a sorted point index) by a walk of the octree."""
    for t in prange(queries.size):
        i = queries[t]
        best = np.empty(kq)
        row = np.empty(2 * kq)
        _walk(pts, key, lo, h, margin_tol, pts[i, 0], pts[i, 1], pts[i, 2], kq, top, best)
        _insertion_sort(best, kq)
        for j in range(kq):
            row[j] = np.sqrt(best[j])
        o = order[i]
        mean[o], std[o] = _row_stats(row, kq)
        kth[o] = row[kq - 1]


@njit(cache=True, parallel=True)
def _walk_rows(pts, key, lo, h, margin_tol, queries, kq, top):
    """(m, kq) sorted distances from each query point (any point) to its kq nearest, inf-padded
    when the set has fewer."""
    out = np.full((queries.shape[0], kq), np.inf)
    for t in prange(queries.shape[0]):
        best = np.empty(kq)
        count = _walk(
            pts, key, lo, h, margin_tol, queries[t, 0], queries[t, 1], queries[t, 2], kq, top, best
        )
        _insertion_sort(best, count)
        for j in range(count):
            out[t, j] = np.sqrt(best[j])
    return out
