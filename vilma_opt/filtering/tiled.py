"""The out-of-core statistical outlier filter (Sec. 3.3's rule, exact decisions, bounded memory)."""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
import weakref
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Self

import numpy as np

from ..config import FilterConfig, OutlierMethod
from ..errors import ConfigError, DataError
from ..model import Cloud
from ..numerics import ProgressFn
from .knn import KnnIndex, check_engine, distance_stats
from .octree import knn_self_stats
from .moments import ExactMoments
from .tiles import (
    IO_ROWS,
    PAYLOAD,
    PAYLOAD_INDEXED,
    REDO_BATCH,
    Leaf,
    RedoQueue,
    TiledOutlierStats,
    TiledTile,
    append_rows,
    group_by_tile,
    in_box,
    in_cubes,
    radius_bound,
    read_blocks,
    rss_bytes,
)

_MAX_RINGS = 16  # a margin wider than this many tiles is refused (the tile is far too small)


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
    (:class:`ExactMoments`), the same float64 numbers as the untiled filter's, bit for bit.

    Exactness: both engines give the exact float64 distances (:class:`KnnIndex`), so a point's
    sorted 51 distances, hence mu_p, sigma_p (same numpy reductions), the threshold and every
    decision equal the untiled :func:`statistical_outlier_filter`'s, for any tiling and any
    order of the chunks (tested, and measured at 9 M points in ``benchmarks/results/filter.md``).

    **Pass 2** thresholds each tile (``mu_p + sigma_p > mu + m_sd * sigma`` is rejected) and
    yields its kept points, tile by tile, then deletes its files. **The output order is tile by
    tile** (within a tile, the order of arrival), not the input order.

    Memory: one tile and its region with the k-d tree (56 bytes a region point, 104 while the tree
    is built; measured), ~200 MB of query buffers, the queue of recomputed points (48 bytes each)
    and one chunk in ``add``; not the cloud. Disk: 48-56 bytes a point plus 24 a halo copy (the halo
    adds ~4 margins / tile side of the points) plus 16 a point for the stats. The folder is removed
    when ``finish`` ends (also when its iteration stops early or raises), by :meth:`close`, or at
    garbage collection. ``stats()`` reports what was done (:class:`TiledOutlierStats`).

    ``engine="octree"`` (default, :mod:`.octree`), ``"open3d"`` or ``"scipy"``: the same numbers;
    the octree takes ~1/7 of open3d's time at 3.5 M points (``benchmarks/results/sor.md``),
    open3d ~10 % less CPU than scipy at 9 M points, scipy's tree less memory. The octree ranks a
    tile's own points in its region at once (:func:`knn_self_stats`) and walks its tree for the
    margin sample and the recomputed points (:class:`KnnIndex`). ``track_index=True`` keeps each
    point's position in the order of ``add`` for :meth:`finish_tiles`, which yields every tile's
    points with mu_p, sigma_p and the keep mask.
    Fewer than ``neighbors + 1`` points in all: nothing is removed (as :func:`filter_cloud`).
    """

    def __init__(
        self,
        workdir: str | os.PathLike[str],
        config: FilterConfig | None = None,
        *,
        neighbors: int | None = None,
        std_multiplier: float | None = None,
        engine: str = "octree",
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
        check_engine(engine)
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
        self._dtype = PAYLOAD_INDEXED if self.track_index else PAYLOAD
        Path(workdir).mkdir(parents=True, exist_ok=True)
        self.folder = Path(tempfile.mkdtemp(prefix="outlier-tiles-", dir=workdir))
        self._finalizer = weakref.finalize(self, shutil.rmtree, str(self.folder), True)
        self._leaves: dict[tuple[int, int], Leaf] = {}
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
                d = KnnIndex(near, self.engine).query(near[pick], self.neighbors + 1)[:, -1]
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

    def _leaf_for(self, i: int, j: int) -> Leaf:
        leaf = self._leaves.get((i, j))
        if leaf is None:
            s, m = self._stats.tile_m, self._stats.margin_m
            lo = np.array([np.float64(i) * s, np.float64(j) * s, -np.inf])
            hi = np.array([np.float64(i + 1) * s, np.float64(j + 1) * s, np.inf])
            leaf = Leaf(self._next_id, lo, hi, lo - m, hi + m)
            self._next_id += 1
            self._leaves[(i, j)] = leaf
        return leaf

    def _path(self, leaf: Leaf, kind: str) -> Path:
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
        for (i, j), rows in group_by_tile(ti, tj, np.arange(n)):
            leaf = self._leaf_for(i, j)
            append_rows(self._path(leaf, "xyz"), xyz[rows])
            append_rows(self._path(leaf, "pay"), rec[rows])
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
        for (i, j), sub in group_by_tile(np.concatenate(to_i), np.concatenate(to_j), src):
            leaf = self._leaf_for(i, j)  # one write per tile and chunk
            append_rows(self._path(leaf, "halo"), xyz[sub])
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
        final: list[Leaf] = []
        for leaf in leaves:
            final += self._split(leaf)
        st.seconds_split = time.perf_counter() - t0
        st.tiles = len(final)
        self._final = final
        self._bounds_lo = np.array([lf.dlo for lf in final])
        self._bounds_hi = np.array([lf.dhi for lf in final])
        self._counts = np.array([lf.count for lf in final], np.int64)

        t0 = time.perf_counter()
        moments = ExactMoments()
        self._redo = RedoQueue()
        done = 0
        for pos, leaf in enumerate(final):
            mean, std, exact = self._search(pos, leaf, done, total, progress)
            moments.add(mean[exact])
            np.stack([mean, std], axis=1).tofile(self._path(leaf, "stat"))
            done += leaf.count
            if self._redo.n >= REDO_BATCH:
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

    def _read_own(self, leaf: Leaf) -> tuple[np.ndarray, np.ndarray]:
        xyz = np.fromfile(self._path(leaf, "xyz"), np.float64).reshape(-1, 3)
        rec = np.fromfile(self._path(leaf, "pay"), self._dtype)
        return xyz, rec

    def _read_xyz(self, leaf: Leaf, kind: str = "xyz") -> np.ndarray:
        path = self._path(leaf, kind)
        if not path.exists():
            return np.empty((0, 3))
        return np.fromfile(path, np.float64).reshape(-1, 3)

    def _unlink(self, leaf: Leaf) -> None:
        for kind in ("xyz", "pay", "halo", "stat"):
            try:
                os.unlink(self.folder / f"{leaf.id}.{kind}")
            except FileNotFoundError:
                pass

    # -- splitting over-full tiles -----------------------------------------------------------

    def _split(self, leaf: Leaf) -> list[Leaf]:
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
            kid = Leaf(self._next_id, lo, hi, elo, ehi)
            self._next_id += 1
            kids.append(kid)
        self._stats.tiles_split += 1
        own_path, pay_path = self._path(leaf, "xyz"), self._path(leaf, "pay")
        row = self._dtype.itemsize
        for a in range(0, leaf.count, IO_ROWS):
            b = min(a + IO_ROWS, leaf.count)
            xyz = np.fromfile(own_path, np.float64, count=3 * (b - a), offset=24 * a).reshape(-1, 3)
            rec = np.fromfile(pay_path, self._dtype, count=b - a, offset=row * a)
            upper = xyz[:, axis] >= mid
            for side, kid in enumerate(kids):
                mine = upper if side else ~upper
                if mine.any():
                    append_rows(self._path(kid, "xyz"), xyz[mine])
                    append_rows(self._path(kid, "pay"), rec[mine])
                    kid.count += int(mine.sum())
                    kid.dlo = np.minimum(kid.dlo, xyz[mine].min(axis=0))
                    kid.dhi = np.maximum(kid.dhi, xyz[mine].max(axis=0))
                other = xyz[~mine]
                near = other[in_box(other, kid.elo, kid.ehi)]
                if near.size:
                    append_rows(self._path(kid, "halo"), near)
                    kid.halo_count += near.shape[0]
        for block in read_blocks(self._path(leaf, "halo"), leaf.halo_count):
            for kid in kids:
                near = block[in_box(block, kid.elo, kid.ehi)]
                if near.size:
                    append_rows(self._path(kid, "halo"), near)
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
        self, pos: int, leaf: Leaf, done: int, total: int, progress: ProgressFn | None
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
        n = own.shape[0]
        if self.engine == "octree" and region.shape[0] > k:
            mean, std, kth = knn_self_stats(region, k, n)  # the own points come first
            if progress:
                progress(done + n, total)
        else:
            mean, std, kth = self._tree_search(region, own, done, total, progress)
        del region
        self._note_rss()
        # A point whose k-th distance is at most its distance to the region's boundary has its
        # exact neighbours; faces beyond the cloud's bounding box are infinitely far.
        elo = np.where(leaf.elo <= self._gmin, -np.inf, leaf.elo)
        ehi = np.where(leaf.ehi >= self._gmax, np.inf, leaf.ehi)
        reach = np.minimum((own - elo).min(axis=1), (ehi - own).min(axis=1))
        exact = kth <= reach * (1.0 - 1e-12)  # reach is rounded once (2**-53); inf rows fail
        bad = np.flatnonzero(~exact)
        if bad.size:
            self._redo.add(pos, bad, own[bad], kth[bad])
        mean[~exact] = np.nan
        std[~exact] = np.nan
        st.points_recomputed += int(n - exact.sum())
        return mean, std, exact

    def _tree_search(
        self,
        region: np.ndarray,
        own: np.ndarray,
        done: int,
        total: int,
        progress: ProgressFn | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """mu_p, sigma_p and the (k+1)-th distance of the own points from a k-d tree on the
        region, queried in chunks (rows of a region with too few points end in inf)."""
        k = self.neighbors
        index = KnnIndex(region, self.engine)
        n = own.shape[0]
        mean = np.empty(n)
        std = np.empty(n)
        kth = np.empty(n)
        chunk = 65_536  # query buffers ~200 MB
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            d = index.query(own[a:b], k + 1)
            kth[a:b] = d[:, k]
            with np.errstate(invalid="ignore"):  # rows with inf are redone
                mean[a:b], std[a:b] = distance_stats(d[:, 1:])
            self._note_rss()
            if progress:
                progress(done + b, total)
        return mean, std, kth

    def _exact_search(self, moments: ExactMoments) -> None:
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
        for a in range(0, queued[0].size, REDO_BATCH):  # bounded memory: ~400 bytes a point
            self._exact_batch(moments, *(c[a : a + REDO_BATCH] for c in queued))

    def _exact_batch(
        self,
        moments: ExactMoments,
        leaf_pos: np.ndarray,
        rows: np.ndarray,
        pts: np.ndarray,
        radius: np.ndarray,
    ) -> None:
        k1 = self.neighbors + 1
        radius = radius.copy()
        unknown = ~np.isfinite(radius)
        if unknown.any():
            radius[unknown] = radius_bound(
                pts[unknown], k1, self._bounds_lo, self._bounds_hi, self._counts
            )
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
            cand = cand[in_cubes(cand, pts[sel], radius[sel], lo_all[u], hi_all[u])]
            if cand.shape[0]:
                pool.append(cand)
                pooled += cand.shape[0]
                queries.append(sel)
            del cand
            if pool and (pooled >= self.tile_points or step == len(todo) - 1):
                sel = np.unique(np.concatenate(queries))
                d = KnnIndex(np.concatenate(pool), self.engine).query(pts[sel], k1)
                pool, pooled, queries = [], 0, []
                best[sel] = np.sort(np.concatenate([best[sel], d], axis=1), axis=1)[:, :k1]
                del d
                self._note_rss()
        if not np.all(best[:, -1] <= radius * (1 + 1e-9)):  # cannot happen: the bound held
            raise DataError("tiled outlier filter: the exact neighbour search lost a neighbour")
        mean, std = distance_stats(best[:, 1:])
        moments.add(mean)
        for pos in np.unique(leaf_pos):
            mine = leaf_pos == pos
            leaf = self._final[int(pos)]
            path = self._path(leaf, "stat")
            stat = np.fromfile(path, np.float64).reshape(-1, 2)
            stat[rows[mine], 0] = mean[mine]
            stat[rows[mine], 1] = std[mine]
            stat.tofile(path)

    def _note_rss(self) -> None:
        self._stats.peak_rss_bytes = max(self._stats.peak_rss_bytes, rss_bytes())
