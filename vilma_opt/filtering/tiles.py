"""The tiles of the out-of-core outlier filter: a tile and its spill files, the points queued
for the exact search, the boxes and bounds that search uses, and what the filter returns
(a tile's decisions, the filter's statistics)."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import OutlierMethod
from ..model import Cloud

PAYLOAD = np.dtype(
    [("t_s", "<f8"), ("profile_index", "<i8"), ("intensity", "<f4"), ("beam_index", "<i4")]
)
PAYLOAD_INDEXED = np.dtype(PAYLOAD.descr + [("index", "<i8")])
IO_ROWS = 1 << 21  # rows per block when a spill file is streamed
_MARK_CELLS = 32  # XY cells over a tile when selecting the candidates of the exact search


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
    engine: str = "octree"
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
class Leaf:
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


REDO_BATCH = 250_000  # points queued for the exact search before it runs (~100 MB)


class RedoQueue:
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


def group_by_tile(ti: np.ndarray, tj: np.ndarray, rows: np.ndarray):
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


def append_rows(path: Path, array: np.ndarray) -> None:
    with open(path, "ab") as fh:
        np.ascontiguousarray(array).tofile(fh)


def read_blocks(path: Path, rows: int) -> Iterator[np.ndarray]:
    for a in range(0, rows, IO_ROWS):
        b = min(a + IO_ROWS, rows)
        yield np.fromfile(path, np.float64, count=3 * (b - a), offset=24 * a).reshape(-1, 3)


def in_box(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((lo <= xyz) & (xyz <= hi), axis=1)


def in_cubes(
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


def rss_bytes() -> int:
    try:
        with open("/proc/self/statm", encoding="ascii") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):  # pragma: no cover - not Linux
        return 0


def radius_bound(
    pts: np.ndarray, k1: int, lo: np.ndarray, hi: np.ndarray, counts: np.ndarray
) -> np.ndarray:
    """An upper bound of each point's k1-th distance: tiles' farthest corners, nearest first.

    ``lo``, ``hi``: (T, 3) the tiles' point bounds; ``counts``: (T,) their points.
    """
    out = np.empty(pts.shape[0])
    for a in range(0, pts.shape[0], 256):
        p = pts[a : a + 256, None, :]
        far = np.sqrt((np.maximum(np.abs(p - lo[None]), np.abs(p - hi[None])) ** 2).sum(axis=2))
        order = np.argsort(far, axis=1)
        cum = np.cumsum(counts[order], axis=1)
        first = np.argmax(cum >= k1, axis=1)
        out[a : a + 256] = far[np.arange(far.shape[0]), order[np.arange(far.shape[0]), first]]
    return out
