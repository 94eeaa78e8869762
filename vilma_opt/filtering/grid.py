"""The scan-grid neighbour search of ``OutlierMethod.PAPER_GRID`` (approximate).

The points of a profile are a polyline ordered by beam, so many of a point's nearest
neighbours are among the nearest few dozen points of its own profile and the closest beams of
the neighbouring profiles. Those candidates are searched exactly; where a profile has too few
points, the point falls back to the k-d tree. The candidates are a subset, so the search is
approximate, and in this geometry not near-exact: profiles pile up near the wheel's contact point
(the instant centre of rotation) and profile lines from other parts of a turn, and from other
turns, cross on the walls, so a point's nearest neighbours are often in far-away profiles.
Measured at 9 M points (``benchmarks/bench_filter.py``): 81 % of its decisions equal the exact
ones and it is slower than the k-d tree, so it is not the default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError
from ..model import Cloud
from ..numerics import ProgressFn
from .knn import distance_stats, knn_distance_stats_kdtree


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
        mean[a:b], std[a:b] = distance_stats(best)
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
