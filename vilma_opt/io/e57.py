"""E57 (ASTM E2807) captures and clouds, through pye57's low-level libE57 bindings.

**Captures** are one data3D scan in the sensor frame (see :mod:`vilma_opt.model`): X the wheel
axis, Z the zenith, the scan plane X-Z, beam angle ``atan2(X, Z)``, in-plane range
``hypot(X, Z)``. A structured scan's ``columnIndex`` is the profile (time order) and its
``rowIndex`` the beam within it; grid cells without a point are ``valid=False``. The scan's pose
is not applied: the points are read in the scan's own frame. Times are the file's ``timeStamp``
values as they are; without them profile k (counted from ``columnMinimum``) starts at k / rate
and its beams are spread uniformly, in row order, over the recorded share (field of view / 360)
of the profile period. A scan without row/column indices is split into profiles where the beam
angle jumps back against the sweep (see :func:`split_profiles`).

**Clouds** are every data3D scan with its pose applied and invalid points dropped. Our own cloud
files are marked ``description = "vilma-opt cloud"`` and keep each point's profile and beam index
in two extension fields (``vilma:profileIndex``, ``vilma:beamIndex``, declared under their own
namespace as E57 allows), which other E57 readers ignore.

Only each beam's first return (``returnIndex`` 0) enters a capture; a zero in-plane range counts
as no return. Reading verifies every page checksum: it costs about half the decoding time, but a
flipped bit is reported instead of read as a wrong range.

Why the low-level API: pye57 0.4.19's ``E57.read_scan``/``read_scan_raw`` read rowIndex and
columnIndex into uint16 buffers (a file with more than 65,535 profiles, 11.5 minutes at 95 Hz,
fails with ErrorValueNotRepresentable) and never read timeStamp; its ``write_scan_raw`` wraps
indices above 65,535 to 0 silently, stores float32 coordinates, drops spherical fields and
refuses timeStamp. Integer buffers must be numpy ``longlong`` (buffer format 'q'): on Linux
numpy's int64 reports format 'l', which the binding hands to libE57 as an int32 pointer (the
values come back as garbage), and int32 ('i') is refused.
"""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pye57 import libe57

from ..config import DeviceConfig, InputConfig
from ..errors import DataError, InputFileError, OutputError
from ..model import Capture, Cloud
from .atomic import atomic_path

CAPTURE_DESCRIPTION = "vilma-opt capture"
CLOUD_DESCRIPTION = "vilma-opt cloud"
VILMA_PREFIX = "vilma"
VILMA_URI = "urn:x-vilma-opt:e57:1"
PROFILE_INDEX_FIELD = f"{VILMA_PREFIX}:profileIndex"
BEAM_INDEX_FIELD = f"{VILMA_PREFIX}:beamIndex"

CHUNK_POINTS = 1 << 20  # 1 M points: ~60 MB of buffers; larger chunks read no faster
# A grid this much larger than the point count means corrupt indices, not missing beams.
MAX_CELLS_PER_POINT = 16

_INT = np.longlong  # the one 64-bit integer buffer the binding handles right (module docstring)
_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
_DTYPES = {
    "rowIndex": _INT,
    "columnIndex": _INT,
    "cartesianInvalidState": _INT,
    "sphericalInvalidState": _INT,
    "isIntensityInvalid": _INT,
    "isTimeStampInvalid": _INT,
    "returnIndex": _INT,
    "intensity": np.float32,
    PROFILE_INDEX_FIELD: _INT,
    BEAM_INDEX_FIELD: _INT,
}


# ----------------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class _Scan:
    """One data3D scan's header: what its points hold."""

    index: int
    node: libe57.StructureNode
    points: libe57.CompressedVectorNode
    fields: frozenset[str]
    n_points: int
    coords: tuple[str, str, str]
    state_field: str | None

    @property
    def spherical(self) -> bool:
        return self.coords == _SPHERICAL

    @property
    def structured(self) -> bool:
        return {"rowIndex", "columnIndex"} <= self.fields

    def string(self, name: str) -> str:
        return str(self.node[name].value()) if self.node.isDefined(name) else ""


def _short(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return (lines[0] if lines else type(exc).__name__)[:160]


@contextlib.contextmanager
def _reading(path: Path) -> Iterator[libe57.ImageFile]:
    """Open ``path`` for reading; any libE57 failure inside the block becomes InputFileError."""
    if not path.exists():
        raise InputFileError(path, "file not found")
    if path.is_dir():
        raise InputFileError(path, "is a folder, not an E57 file")
    imf = None
    try:
        imf = libe57.ImageFile(str(path), "r")
        with np.errstate(all="ignore"):
            yield imf
    except (libe57.E57Exception, RuntimeError, IndexError) as exc:
        raise InputFileError(
            path, f"not a readable E57 file (truncated or corrupt?): {_short(exc)}"
        ) from None
    finally:
        if imf is not None:
            with contextlib.suppress(Exception):
                imf.close()


def _scan_nodes(path: Path, imf: libe57.ImageFile) -> list[libe57.StructureNode]:
    root = imf.root()
    if not root.isDefined("data3D") or root["data3D"].childCount() == 0:
        raise InputFileError(path, "the E57 file holds no data3D scans (no point data)")
    data3d = root["data3D"]
    return [data3d[i] for i in range(data3d.childCount())]


def _open_scan(path: Path, node: libe57.StructureNode, index: int) -> _Scan:
    if not node.isDefined("points") or not isinstance(node["points"], libe57.CompressedVectorNode):
        raise InputFileError(path, f"data3D scan {index} has no points")
    points = node["points"]
    proto = libe57.StructureNode(points.prototype())
    fields = frozenset(proto.get(i).elementName() for i in range(proto.childCount()))
    if set(_CARTESIAN) <= fields:
        coords, state = _CARTESIAN, "cartesianInvalidState"
    elif set(_SPHERICAL) <= fields:
        coords, state = _SPHERICAL, "sphericalInvalidState"
    else:
        raise InputFileError(
            path,
            f"data3D scan {index} has neither cartesianX/Y/Z nor sphericalRange/Azimuth/Elevation "
            f"fields (it has: {', '.join(sorted(fields)) or 'none'})",
        )
    if state not in fields:  # a file may flag validity in the other system's field
        other = ({"cartesianInvalidState", "sphericalInvalidState"} - {state}).pop()
        state = other if other in fields else None
    n_points = int(points.childCount())
    _check_record_count(path, index, n_points, _record_bits(proto))
    return _Scan(index, node, points, fields, n_points, coords, state)


def _record_bits(proto: libe57.StructureNode) -> int:
    """Fewest bits one record of the prototype takes in the file (bitpack codec)."""
    bits = 0
    for i in range(proto.childCount()):
        child = proto.get(i)
        kind = child.type()
        if kind == libe57.NodeType.E57_FLOAT:
            single = libe57.FloatNode(child).precision() == libe57.E57_SINGLE
            bits += 32 if single else 64
        elif kind in (libe57.NodeType.E57_INTEGER, libe57.NodeType.E57_SCALED_INTEGER):
            cast = libe57.IntegerNode if kind == libe57.NodeType.E57_INTEGER else libe57.ScaledIntegerNode
            node = cast(child)
            bits += max(int(node.maximum()) - int(node.minimum()), 0).bit_length()
    return bits


def _check_record_count(path: Path, index: int, n_points: int, bits: int) -> None:
    """A damaged recordCount must not size the buffers: it cannot exceed what the file holds."""
    size = path.stat().st_size
    if n_points < 0 or n_points * max(bits, 1) > 8 * size:
        raise InputFileError(
            path,
            f"data3D scan {index} claims {n_points} points, more than the file's {size} bytes can "
            "hold (corrupt recordCount?)",
        )


@contextlib.contextmanager
def _chunks(
    path: Path, imf: libe57.ImageFile, scan: _Scan, names: list[str]
) -> Iterator[Iterator[dict]]:
    """The named fields CHUNK_POINTS at a time (views of reused buffers: consume them).

    A context manager so the libE57 reader is closed even when the caller stops early.
    """
    with contextlib.closing(_chunk_iter(path, imf, scan, names)) as chunks:
        yield chunks


def _chunk_iter(
    path: Path, imf: libe57.ImageFile, scan: _Scan, names: list[str]
) -> Iterator[dict]:
    capacity = max(1, min(CHUNK_POINTS, scan.n_points))
    arrays = {name: np.empty(capacity, _DTYPES.get(name, np.float64)) for name in names}
    buffers = libe57.VectorSourceDestBuffer()
    for name, array in arrays.items():
        buffers.append(libe57.SourceDestBuffer(imf, name, array, capacity, True, True))
    reader = scan.points.reader(buffers)
    try:
        done = 0
        while done < scan.n_points:
            n = int(reader.read())
            if n == 0:
                raise InputFileError(
                    path,
                    f"not a readable E57 file (truncated or corrupt?): scan {scan.index} ends "
                    f"after {done} of {scan.n_points} points",
                )
            yield {name: array[:n] for name, array in arrays.items()}
            done += n
    finally:
        with contextlib.suppress(Exception):
            reader.close()


@dataclass
class _Points:
    """One chunk in the scan's local frame."""

    xyz: tuple[np.ndarray, np.ndarray, np.ndarray]
    direction: tuple[np.ndarray, np.ndarray, np.ndarray]  # xyz, or the unit vector if spherical
    state: np.ndarray  # 0 valid, 1 direction only, 2 (or anything else) invalid
    intensity: np.ndarray  # float32, NaN where unknown
    t_s: np.ndarray | None  # float64, NaN where unknown


def _point_fields(scan: _Scan, *extra: str) -> list[str]:
    optional = (scan.state_field, "intensity", "isIntensityInvalid", "timeStamp",
                "isTimeStampInvalid", *extra)
    return [*scan.coords, *(n for n in optional if n is not None and n in scan.fields)]


def _first_returns(chunk: dict) -> dict:
    """Drop later returns of a multi-echo scan: they would share the first return's grid cell."""
    if "returnIndex" not in chunk:
        return chunk
    first = chunk["returnIndex"] == 0
    return chunk if first.all() else {name: values[first] for name, values in chunk.items()}


def _local_points(chunk: dict, scan: _Scan) -> _Points:
    if scan.spherical:
        r, az, el = (chunk[n] for n in _SPHERICAL)
        cos_el = np.cos(el)
        # A direction-only point (state 1) has no usable range: its angle comes from az/el alone.
        direction = (cos_el * np.cos(az), cos_el * np.sin(az), np.sin(el))
        # E57 ranges are >= 0; a negative one would put the point behind the scanner: not a
        # usable coordinate (reported like NaN for a point marked valid).
        r = np.where(r < 0, np.nan, r)
        xyz = (direction[0] * r, direction[1] * r, direction[2] * r)
    else:
        xyz = direction = tuple(chunk[n] for n in _CARTESIAN)
    n = xyz[0].size
    state = chunk[scan.state_field] if scan.state_field else np.zeros(n, _INT)
    intensity = np.full(n, np.nan, np.float32)
    if "intensity" in chunk:
        intensity = chunk["intensity"].copy()
        if "isIntensityInvalid" in chunk:
            intensity[chunk["isIntensityInvalid"] != 0] = np.nan
    t_s = None
    if "timeStamp" in chunk:
        t_s = chunk["timeStamp"].copy()
        if "isTimeStampInvalid" in chunk:
            t_s[chunk["isTimeStampInvalid"] != 0] = np.nan
        t_s[~np.isfinite(t_s)] = np.nan
    return _Points(xyz, direction, state, intensity, t_s)


@dataclass
class _Beams:
    """One chunk as capture beams."""

    angle_rad: np.ndarray
    range_m: np.ndarray
    valid: np.ndarray
    bad: np.ndarray  # marked valid but with NaN or infinite coordinates
    abs_y_sample: np.ndarray
    intensity: np.ndarray
    t_s: np.ndarray | None


def _beams(points: _Points) -> _Beams:
    x, y, z = points.xyz
    dx, _, dz = points.direction
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    marked = points.state == 0
    range_m = np.hypot(x, z)
    # A zero in-plane range is the usual "no return" placeholder, not a point on the axis.
    valid = marked & finite & (range_m > 0)
    angle = np.arctan2(dx, dz)
    angle[~(valid | (points.state == 1)) | ~np.isfinite(angle) | ((dx == 0) & (dz == 0))] = np.nan
    range_m[~valid] = np.nan
    abs_y = np.abs(y[valid])
    step = max(1, abs_y.size // 100_000)  # a strided sample bounds memory; its median is enough
    bad = marked & ~finite
    return _Beams(angle, range_m, valid, bad, abs_y[::step], points.intensity, points.t_s)


class _BeamSink:
    """Collects beams into preallocated arrays at given flat positions."""

    def __init__(self, n_cells: int, with_time: bool):
        self.angle_rad = np.full(n_cells, np.nan)
        self.range_m = np.full(n_cells, np.nan)
        self.intensity = np.full(n_cells, np.nan, np.float32)
        self.valid = np.zeros(n_cells, bool)
        self.t_s = np.full(n_cells, np.nan) if with_time else None
        self.abs_y: list[np.ndarray] = []
        self.n_bad = 0
        self.first_bad = -1  # flat position of the earliest bad point

    def put(self, where: np.ndarray | slice, beams: _Beams) -> None:
        self.angle_rad[where] = beams.angle_rad
        self.range_m[where] = beams.range_m
        self.intensity[where] = beams.intensity
        self.valid[where] = beams.valid
        if self.t_s is not None and beams.t_s is not None:
            self.t_s[where] = beams.t_s
        self.abs_y.append(beams.abs_y_sample)
        if beams.bad.any():
            bad_at = np.arange(self.valid.size)[where][beams.bad]
            self.n_bad += int(bad_at.size)
            low = int(bad_at.min())
            self.first_bad = low if self.first_bad < 0 else min(self.first_bad, low)

    def median_abs_y(self) -> float:
        sample = np.concatenate(self.abs_y) if self.abs_y else np.empty(0)
        return float(np.median(sample)) if sample.size else 0.0


@dataclass(frozen=True)
class _Grid:
    """Capture grid extents: profiles from columns, beams from rows."""

    col_min: int
    n_profiles: int
    row_min: int
    n_beams: int

    @property
    def cells(self) -> int:
        return self.n_profiles * self.n_beams


class _OutsideBounds(Exception):
    """A point's index lies outside the scan's declared indexBounds."""


def _declared_grid(scan: _Scan) -> _Grid | None:
    names = ("columnMinimum", "columnMaximum", "rowMinimum", "rowMaximum")
    if not all(scan.node.isDefined(f"indexBounds/{n}") for n in names):
        return None
    c0, c1, r0, r1 = (int(scan.node["indexBounds"][n].value()) for n in names)
    if c1 < c0 or r1 < r0:
        return None
    return _Grid(c0, c1 - c0 + 1, r0, r1 - r0 + 1)


def _grid_from_data(path: Path, imf: libe57.ImageFile, scan: _Scan) -> _Grid:
    lo = [np.iinfo(np.int64).max] * 2
    hi = [np.iinfo(np.int64).min] * 2
    with _chunks(path, imf, scan, ["columnIndex", "rowIndex"]) as chunks:
        for chunk in chunks:
            for k, name in enumerate(("columnIndex", "rowIndex")):
                lo[k] = min(lo[k], int(chunk[name].min()))
                hi[k] = max(hi[k], int(chunk[name].max()))
    return _Grid(lo[0], hi[0] - lo[0] + 1, lo[1], hi[1] - lo[1] + 1)


def _plausible(grid: _Grid, n_points: int) -> bool:
    return grid.cells <= MAX_CELLS_PER_POINT * n_points + (1 << 20)


def _read_structured(
    path: Path, imf: libe57.ImageFile, scan: _Scan, with_time: bool
) -> tuple[_BeamSink, _Grid]:
    """Grid from indexBounds when they hold every point, else from the indices themselves."""
    grid = _declared_grid(scan)
    if grid is not None and _plausible(grid, scan.n_points):
        try:
            return _fill_grid(path, imf, scan, grid, with_time), grid
        except _OutsideBounds:
            pass
    grid = _grid_from_data(path, imf, scan)
    if not _plausible(grid, scan.n_points):
        raise InputFileError(
            path,
            f"rowIndex/columnIndex span {grid.n_profiles} profiles x {grid.n_beams} beams, far "
            f"too large a grid for {scan.n_points} points (corrupt indices?)",
        )
    return _fill_grid(path, imf, scan, grid, with_time), grid


def _fill_grid(
    path: Path, imf: libe57.ImageFile, scan: _Scan, grid: _Grid, with_time: bool
) -> _BeamSink:
    sink = _BeamSink(grid.cells, with_time)
    names = ["columnIndex", "rowIndex", *_point_fields(scan, "returnIndex")]
    with _chunks(path, imf, scan, names) as chunks:
        for chunk in map(_first_returns, chunks):
            profile = chunk["columnIndex"] - grid.col_min
            beam = chunk["rowIndex"] - grid.row_min
            if (profile.min() < 0 or profile.max() >= grid.n_profiles or beam.min() < 0
                    or beam.max() >= grid.n_beams):
                raise _OutsideBounds
            sink.put(profile * grid.n_beams + beam, _beams(_local_points(chunk, scan)))
    return sink


def split_profiles(angle_rad: np.ndarray) -> np.ndarray:
    """Indices where a new profile starts in beams listed in recording order (always has 0).

    Within one sweep consecutive beam angles move one beam step in the sweep direction (further
    when beams without a direction are left out, but always forwards); moves backwards are only
    quantisation jitter, far below a degree. Between sweeps the angle jumps back by nearly the
    whole angular span of the scan. The sweep direction is the sign of the median step, so both
    directions work. A profile starts where the angle moves back by more than a tenth of the
    observed span, and at least 20 median steps (but never more than half the span): that
    ignores jitter yet still splits sweeps that lost up to 90 % of their extent at their ends.
    Beams without an angle (NaN) stay with the profile before them.
    """
    angle = np.asarray(angle_rad, dtype=np.float64)
    known = np.flatnonzero(np.isfinite(angle))
    starts = np.zeros(1, np.int64)
    if known.size < 3:
        return starts
    a = angle[known]
    step = np.diff(a)
    direction = np.sign(np.median(step))
    span = float(a.max() - a.min())
    if direction == 0 or span <= 0:
        return starts
    threshold = min(span / 2, max(span / 10, 20 * float(np.median(np.abs(step)))))
    jumps = known[1:][direction * step < -threshold]
    return np.concatenate([starts, jumps]).astype(np.int64)


def _read_unstructured(
    path: Path, imf: libe57.ImageFile, scan: _Scan, with_time: bool
) -> tuple[_BeamSink, _Grid]:
    sink = _BeamSink(scan.n_points, with_time)
    n = 0
    with _chunks(path, imf, scan, _point_fields(scan, "returnIndex")) as chunks:
        for chunk in map(_first_returns, chunks):
            beams = _beams(_local_points(chunk, scan))
            sink.put(slice(n, n + beams.valid.size), beams)
            n += beams.valid.size
    starts = split_profiles(sink.angle_rad[:n])
    if starts.size < 2:
        raise InputFileError(
            path,
            f"data3D scan {scan.index} has no rowIndex/columnIndex and its beam angles never wrap, "
            "so profiles cannot be told apart (write rowIndex = beam, columnIndex = profile)",
        )
    lengths = np.diff(np.append(starts, n))
    grid = _Grid(0, int(starts.size), 0, int(lengths.max()))
    if not _plausible(grid, n):
        raise InputFileError(
            path,
            f"splitting the unstructured scan {scan.index} at its angle wraps gives "
            f"{grid.n_profiles} profiles of up to {grid.n_beams} beams, far too sparse a grid "
            f"for {n} points",
        )
    flat = np.repeat(np.arange(starts.size) * grid.n_beams - starts, lengths) + np.arange(n)
    padded = _BeamSink(grid.cells, with_time)
    padded.angle_rad[flat] = sink.angle_rad[:n]
    padded.range_m[flat] = sink.range_m[:n]
    padded.intensity[flat] = sink.intensity[:n]
    padded.valid[flat] = sink.valid[:n]
    if with_time:
        padded.t_s[flat] = sink.t_s[:n]
    padded.abs_y, padded.n_bad = sink.abs_y, sink.n_bad
    padded.first_bad = int(flat[sink.first_bad]) if sink.first_bad >= 0 else -1
    return padded, grid


def _nominal_times(grid: _Grid, device: DeviceConfig) -> tuple[np.ndarray, np.ndarray]:
    rate = device.profile_rate_hz
    share = device.field_of_view_deg / 360.0
    profile_t_s = np.arange(grid.n_profiles) / rate
    dt_row = np.arange(grid.n_beams) * share / (rate * grid.n_beams)
    return profile_t_s, np.tile(dt_row.astype(np.float32), (grid.n_profiles, 1))


def _fill_profile_times(t0: np.ndarray, known: np.ndarray, period_s: float) -> np.ndarray:
    """Profiles without any timestamp: linear between known neighbours, extrapolated at the ends."""
    k = np.arange(t0.size)
    kk, tk = k[known], t0[known]
    if kk.size >= 2:
        period_s = float(np.median(np.diff(tk) / np.diff(kk)))
    filled = np.interp(k, kk, tk)
    filled[k < kk[0]] = tk[0] + (k[k < kk[0]] - kk[0]) * period_s
    filled[k > kk[-1]] = tk[-1] + (k[k > kk[-1]] - kk[-1]) * period_s
    return filled


def _fill_beam_offsets(dt: np.ndarray, nominal_row: np.ndarray) -> None:
    """Cells without a timestamp, in place: linear in beam index within their profile."""
    holes = np.isnan(dt)
    for p in np.flatnonzero(holes.any(axis=1)):
        have = ~holes[p]
        if have.any():
            b = np.flatnonzero(have)
            dt[p] = np.interp(np.arange(dt.shape[1]), b, dt[p, b])
        else:
            dt[p] = nominal_row


def _check_increasing(path: Path, profile_t_s: np.ndarray, grid: _Grid, structured: bool) -> None:
    steps = np.diff(profile_t_s)
    if steps.size and not np.all(steps > 0):
        k = int(np.argmax(~(steps > 0))) + 1
        where = f" (columnIndex {grid.col_min + k})" if structured else ""
        raise InputFileError(
            path,
            f"profile {k}{where} starts at {profile_t_s[k]:.9f} s, not after profile {k - 1} at "
            f"{profile_t_s[k - 1]:.9f} s: profile times (timeStamp) must increase strictly",
        )


def _stamped_times(
    path: Path, t_s: np.ndarray, grid: _Grid, device: DeviceConfig, structured: bool
) -> tuple[np.ndarray, np.ndarray]:
    """profile_t_s and point_dt_s from per-point timestamps; ``t_s`` (P, B) is used up."""
    t0 = np.fmin.reduce(t_s, axis=1)  # fmin skips NaN without numpy's all-NaN warning
    known = np.isfinite(t0)
    if not known.any():
        return _nominal_times(grid, device)
    if not known.all():
        t0 = _fill_profile_times(t0, known, 1.0 / device.profile_rate_hz)
    _check_increasing(path, t0, grid, structured)
    np.subtract(t_s, t0[:, None], out=t_s)
    dt = t_s.astype(np.float32)
    if not known.all() or np.isnan(dt).any():
        _fill_beam_offsets(dt, _nominal_times(_Grid(0, 1, 0, grid.n_beams), device)[1][0])
    return t0, dt


def _check_beams(
    path: Path, sink: _BeamSink, grid: _Grid, options: InputConfig, scan: _Scan
) -> None:
    if sink.n_bad:
        raise InputFileError(
            path,
            f"{sink.n_bad} points marked valid have NaN or infinite coordinates (first in profile "
            f"{sink.first_bad // grid.n_beams})"
            + ("; a sphericalRange must be finite and >= 0" if scan.spherical else ""),
        )
    if not sink.valid.any():
        raise InputFileError(path, f"data3D scan {scan.index} holds no valid points")
    off_plane = sink.median_abs_y()
    if off_plane > options.e57_max_out_of_plane_m:
        raise InputFileError(
            path,
            f"the points lie off the X-Z scan plane (median |Y| = {off_plane:.4g} m > "
            f"input.e57_max_out_of_plane_m = {options.e57_max_out_of_plane_m} m); a capture must "
            "be in the sensor frame: X the rotation axis, Z the zenith, the scan plane X-Z",
        )


def _pose(path: Path, scan: _Scan) -> tuple[np.ndarray, np.ndarray]:
    """(3, 3) rotation and (3,) translation of the scan's pose (identity where absent)."""
    q = np.array([1.0, 0.0, 0.0, 0.0])
    t = np.zeros(3)
    node = scan.node
    if all(node.isDefined(f"pose/rotation/{c}") for c in "wxyz"):
        q = np.array([float(node["pose"]["rotation"][c].value()) for c in "wxyz"])
    if all(node.isDefined(f"pose/translation/{c}") for c in "xyz"):
        t = np.array([float(node["pose"]["translation"][c].value()) for c in "xyz"])
    norm = float(np.linalg.norm(q))
    if not (np.isfinite(norm) and norm > 0 and np.isfinite(t).all()):
        raise InputFileError(path, f"data3D scan {scan.index} has an unusable pose {q}, {t}")
    return _quat_wxyz_to_matrix(q / norm), t


def _quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_e57_capture(path: Path, device: DeviceConfig, options: InputConfig) -> Capture:
    """Read data3D scan ``options.e57_scan_index`` of an E57 file as a capture.

    See the module docstring for the conventions. Raises InputFileError naming the file for
    every problem (unreadable file, no scan or points, NaN coordinates, off-plane points,
    unstructured scans that cannot be split, profile times that do not increase).
    """
    path = Path(path)
    with _reading(path) as imf:
        nodes = _scan_nodes(path, imf)
        index = options.e57_scan_index
        if index >= len(nodes):
            raise InputFileError(
                path,
                f"scan index {index} (input.e57_scan_index) is out of range: the file has "
                f"{len(nodes)} data3D scan{'s' if len(nodes) != 1 else ''}",
            )
        scan = _open_scan(path, nodes[index], index)
        if scan.n_points == 0:
            raise InputFileError(path, f"data3D scan {index} holds no points")
        with_time = "timeStamp" in scan.fields
        if scan.structured:
            sink, grid = _read_structured(path, imf, scan, with_time)
        else:
            sink, grid = _read_unstructured(path, imf, scan, with_time)
        _check_beams(path, sink, grid, options, scan)
        meta = {
            "format": "e57",
            "e57_scan_index": index,
            "e57_scan_name": scan.string("name"),
            "e57_description": scan.string("description"),
            "e57_structured": scan.structured,
            "e57_timestamps": with_time,
        }
    return _assemble_capture(path, sink, grid, device, meta)


def _assemble_capture(
    path: Path, sink: _BeamSink, grid: _Grid, device: DeviceConfig, meta: dict
) -> Capture:
    shape = (grid.n_profiles, grid.n_beams)
    with np.errstate(all="ignore"):
        if sink.t_s is not None:
            t_s, sink.t_s = sink.t_s.reshape(shape), None
            profile_t_s, dt = _stamped_times(path, t_s, grid, device, meta["e57_structured"])
            del t_s
        else:
            profile_t_s, dt = _nominal_times(grid, device)
    try:
        return Capture(
            profile_t_s=profile_t_s,
            angle_rad=sink.angle_rad.reshape(shape),
            range_m=sink.range_m.reshape(shape),
            intensity=sink.intensity.reshape(shape),
            valid=sink.valid.reshape(shape),
            point_dt_s=dt,
            source=str(path),
            meta=meta,
        )
    except DataError as exc:
        raise InputFileError(path, str(exc)) from None


def read_e57_cloud(path: Path) -> Cloud:
    """Read every data3D scan of an E57 file as one cloud, each scan's pose applied.

    Points not marked valid are dropped; intensity and timeStamp are taken when present (NaN
    intensity and 0 s time when absent, NaN where a point flags them invalid). Profile and beam
    indices are read back from our own cloud files and are -1 for any other file.
    """
    path = Path(path)
    with _reading(path) as imf:
        scans = [_open_scan(path, node, i) for i, node in enumerate(_scan_nodes(path, imf))]
        n_total = sum(scan.n_points for scan in scans)
        if n_total == 0:
            raise InputFileError(path, "the E57 file's scans hold no points")
        sink = _CloudSink(n_total)
        for scan in scans:
            if scan.n_points:
                _read_cloud_scan(path, imf, scan, sink)
    if sink.n == 0:
        raise InputFileError(path, "the E57 file holds no valid points")
    return sink.cloud()


class _CloudSink:
    """Preallocated cloud arrays for every point of the file, trimmed to the valid ones."""

    def __init__(self, capacity: int):
        self.n = 0
        self.xyz = np.empty((capacity, 3))
        self.t_s = np.zeros(capacity)
        self.intensity = np.full(capacity, np.nan, np.float32)
        self.profile_index = np.full(capacity, -1, np.int64)
        self.beam_index = np.full(capacity, -1, np.int32)

    def cloud(self) -> Cloud:
        n = self.n
        return Cloud(self.xyz[:n], self.t_s[:n], self.intensity[:n], self.profile_index[:n],
                     self.beam_index[:n])


def _read_cloud_scan(path: Path, imf: libe57.ImageFile, scan: _Scan, sink: _CloudSink) -> None:
    ours = scan.string("description") == CLOUD_DESCRIPTION and {
        PROFILE_INDEX_FIELD, BEAM_INDEX_FIELD
    } <= scan.fields
    names = _point_fields(scan) + ([PROFILE_INDEX_FIELD, BEAM_INDEX_FIELD] if ours else [])
    rotation, translation = _pose(path, scan)
    identity = np.array_equal(rotation, np.eye(3)) and not translation.any()
    with _chunks(path, imf, scan, names) as chunks:
        for chunk in chunks:
            pts = _local_points(chunk, scan)
            keep = pts.state == 0
            lo, hi = sink.n, sink.n + int(np.count_nonzero(keep))
            xyz = sink.xyz[lo:hi]
            for k in range(3):
                xyz[:, k] = pts.xyz[k][keep]
            bad = ~np.isfinite(xyz).all(axis=1)
            if bad.any():
                raise InputFileError(
                    path,
                    f"{int(bad.sum())} points marked valid in data3D scan {scan.index} have NaN or "
                    "infinite coordinates" + (" or a negative sphericalRange" if scan.spherical else ""),
                )
            if not identity:
                xyz[:] = xyz @ rotation.T + translation
            if pts.t_s is not None:
                sink.t_s[lo:hi] = pts.t_s[keep]
            sink.intensity[lo:hi] = pts.intensity[keep]
            if ours:
                sink.profile_index[lo:hi] = chunk[PROFILE_INDEX_FIELD][keep]
                sink.beam_index[lo:hi] = chunk[BEAM_INDEX_FIELD][keep]
            sink.n = hi


def e57_holds_cloud(path: Path) -> bool:
    """True only for an E57 file our cloud writer marked; reads the XML header only.

    Anything else, unreadable files included, is False so the capture reader reports it.
    """
    try:
        imf = libe57.ImageFile(str(path), "r", libe57.CHECKSUM_POLICY_NONE)
    except Exception:  # noqa: BLE001 - any failure means "not our cloud"
        return False
    try:
        root = imf.root()
        if not root.isDefined("data3D/0/description"):
            return False
        return str(root["data3D"][0]["description"].value()) == CLOUD_DESCRIPTION
    except Exception:  # noqa: BLE001
        return False
    finally:
        with contextlib.suppress(Exception):
            imf.close()


# ----------------------------------------------------------------------------------- writing


@contextlib.contextmanager
def _writing(path: Path) -> Iterator[libe57.ImageFile]:
    """A new E57 file with the standard root header, written atomically to ``path``."""
    with atomic_path(path) as tmp:
        imf = None
        try:
            imf = libe57.ImageFile(str(tmp), "w")
            _write_root(imf)
            with np.errstate(all="ignore"):
                yield imf
            imf.close()
        except (libe57.E57Exception, RuntimeError, ValueError) as exc:
            if imf is not None:
                with contextlib.suppress(Exception):
                    imf.cancel()
            raise OutputError(f"{path}: cannot write the E57 file ({_short(exc)})") from None
        except BaseException:
            if imf is not None:
                with contextlib.suppress(Exception):
                    imf.cancel()
            raise


def _write_root(imf: libe57.ImageFile) -> None:
    root = imf.root()
    imf.extensionsAdd("", libe57.E57_V1_0_URI)
    root.set("formatName", libe57.StringNode(imf, "ASTM E57 3D Imaging Data File"))
    root.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
    root.set("versionMajor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MAJOR))
    root.set("versionMinor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MINOR))
    root.set("e57LibraryVersion", libe57.StringNode(imf, libe57.E57_LIBRARY_ID))
    root.set("coordinateMetadata", libe57.StringNode(imf, ""))
    created = libe57.StructureNode(imf)
    created.set("dateTimeValue", libe57.FloatNode(imf, 0.0))
    created.set("isAtomicClockReferenced", libe57.IntegerNode(imf, 0))
    root.set("creationDateTime", created)
    root.set("data3D", libe57.VectorNode(imf, True))
    root.set("images2D", libe57.VectorNode(imf, True))


@dataclass(frozen=True)
class _Field:
    """One point field to write: its prototype node and a buffer dtype."""

    name: str
    kind: str  # "double", "single" or "int"
    minimum: float = 0.0
    maximum: float = 0.0


def _prototype_node(imf: libe57.ImageFile, field: _Field):
    if field.kind == "int":
        return libe57.IntegerNode(imf, int(field.minimum), int(field.minimum), int(field.maximum))
    if field.kind == "single":
        lo, hi = float(field.minimum), float(field.maximum)
        return libe57.FloatNode(imf, lo, libe57.E57_SINGLE, lo, hi)
    return libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE)


def _new_scan(imf: libe57.ImageFile, name: str, description: str, fields: list[_Field]):
    """Append a data3D scan with an identity pose; return it and its points node."""
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
    scan.set("name", libe57.StringNode(imf, name))
    scan.set("description", libe57.StringNode(imf, description))
    pose = libe57.StructureNode(imf)
    rotation = libe57.StructureNode(imf)
    for c, v in zip("wxyz", (1.0, 0.0, 0.0, 0.0)):
        rotation.set(c, libe57.FloatNode(imf, v))
    translation = libe57.StructureNode(imf)
    for c in "xyz":
        translation.set(c, libe57.FloatNode(imf, 0.0))
    pose.set("rotation", rotation)
    pose.set("translation", translation)
    scan.set("pose", pose)
    prototype = libe57.StructureNode(imf)
    for field in fields:
        prototype.set(field.name, _prototype_node(imf, field))
    points = libe57.CompressedVectorNode(imf, prototype, libe57.VectorNode(imf, True))
    scan.set("points", points)
    imf.root()["data3D"].append(scan)
    return scan, points


def _write_points(imf, points, fields: list[_Field], n_points: int, fill) -> None:
    """Write ``n_points`` records in chunks; ``fill(start, stop, arrays)`` fills ``arrays[:n]``."""
    capacity = max(1, min(CHUNK_POINTS, n_points))
    kinds = {"double": np.float64, "single": np.float32, "int": _INT}
    arrays = {f.name: np.zeros(capacity, kinds[f.kind]) for f in fields}
    buffers = libe57.VectorSourceDestBuffer()
    for name, array in arrays.items():
        buffers.append(libe57.SourceDestBuffer(imf, name, array, capacity, True, True))
    writer = points.writer(buffers)
    for start in range(0, n_points, capacity):
        stop = min(n_points, start + capacity)
        fill(start, stop, {name: a[: stop - start] for name, a in arrays.items()})
        writer.write(stop - start)
    writer.close()


def _set_bounds(imf, scan, prefix: str, names: tuple[str, ...], lo, hi) -> None:
    node = libe57.StructureNode(imf)
    for name, a, b in zip(names, lo, hi):
        node.set(f"{name}Minimum", libe57.FloatNode(imf, float(a)))
        node.set(f"{name}Maximum", libe57.FloatNode(imf, float(b)))
    scan.set(prefix, node)


def _limits(values: np.ndarray, ok: np.ndarray) -> tuple[float, float, bool]:
    """min, max of the values where ok (0 included when some are not ok), and whether all are."""
    every = bool(ok.all())
    finite = values[ok]
    lo = float(finite.min()) if finite.size else 0.0
    hi = float(finite.max()) if finite.size else 0.0
    if not every:
        lo, hi = min(lo, 0.0), max(hi, 0.0)
    return lo, hi, every


class _Extent:
    """Running min/max of x, y, z over what each chunk wrote."""

    def __init__(self):
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)

    def add(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> None:
        if x.size:
            self.lo = np.minimum(self.lo, [x.min(), y.min(), z.min()])
            self.hi = np.maximum(self.hi, [x.max(), y.max(), z.max()])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if not np.isfinite(self.lo).all():
            return np.zeros(3), np.zeros(3)
        return self.lo, self.hi


def write_e57_capture(path: Path, capture: Capture) -> None:
    """Write a capture as one structured E57 scan (atomically), readable by read_e57_capture.

    Every grid cell becomes a point: rowIndex = beam, columnIndex = profile, cartesianX/Y/Z as
    doubles (X = r sin a, Y = 0, Z = r cos a), timeStamp = profile_t_s + point_dt_s, and
    cartesianInvalidState 0 for valid beams, 1 (a unit direction) for invalid beams with an
    angle and 2 for the rest. Ranges of invalid beams are not kept.
    """
    path = Path(path)
    n_profiles, n_beams = capture.range_m.shape
    intensity = capture.intensity.ravel()
    int_lo, int_hi, int_all = _limits(intensity, np.isfinite(intensity))
    fields = [
        _Field("cartesianX", "double"),
        _Field("cartesianY", "double"),
        _Field("cartesianZ", "double"),
        _Field("cartesianInvalidState", "int", 0, 2),
        _Field("rowIndex", "int", 0, n_beams - 1),
        _Field("columnIndex", "int", 0, n_profiles - 1),
        _Field("timeStamp", "double"),
    ]
    if np.isfinite(intensity).any():
        fields.append(_Field("intensity", "single", int_lo, int_hi))
        if not int_all:
            fields.append(_Field("isIntensityInvalid", "int", 0, 1))
    names = {f.name for f in fields}
    angle, range_m = capture.angle_rad.ravel(), capture.range_m.ravel()
    valid, dt = capture.valid.ravel(), capture.point_dt_s.ravel()
    extent = _Extent()

    def fill(start: int, stop: int, out: dict) -> None:
        cells = np.arange(start, stop)
        profile, beam = np.divmod(cells, n_beams)
        a, v = angle[start:stop], valid[start:stop]
        direction = ~v & np.isfinite(a)
        r = np.where(v, range_m[start:stop], np.where(direction, 1.0, 0.0))
        a = np.where(v | direction, a, 0.0)
        out["cartesianX"][:] = r * np.sin(a)
        out["cartesianY"][:] = 0.0
        out["cartesianZ"][:] = r * np.cos(a)
        out["cartesianInvalidState"][:] = np.where(v, 0, np.where(direction, 1, 2))
        out["rowIndex"][:] = beam
        out["columnIndex"][:] = profile
        out["timeStamp"][:] = capture.profile_t_s[profile] + dt[start:stop].astype(np.float64)
        if "intensity" in names:
            i = intensity[start:stop]
            ok = np.isfinite(i)
            out["intensity"][:] = np.where(ok, i, 0.0)
            if "isIntensityInvalid" in names:
                out["isIntensityInvalid"][:] = ~ok
        extent.add(out["cartesianX"][v], out["cartesianY"][v], out["cartesianZ"][v])

    with _writing(path) as imf:
        name = Path(capture.source).name if capture.source else "capture"
        scan, points = _new_scan(imf, name, CAPTURE_DESCRIPTION, fields)
        bounds = libe57.StructureNode(imf)
        for key, value in (("row", n_beams - 1), ("column", n_profiles - 1), ("return", 0)):
            bounds.set(f"{key}Minimum", libe57.IntegerNode(imf, 0))
            bounds.set(f"{key}Maximum", libe57.IntegerNode(imf, int(value)))
        scan.set("indexBounds", bounds)
        if "intensity" in names:
            _set_bounds(imf, scan, "intensityLimits", ("intensity",), [int_lo], [int_hi])
        _write_points(imf, points, fields, n_profiles * n_beams, fill)
        _set_bounds(imf, scan, "cartesianBounds", ("x", "y", "z"), *extent.bounds())


def write_e57_cloud(path: Path, cloud: Cloud) -> None:
    """Write a cloud as one E57 scan (atomically), marked ``description = "vilma-opt cloud"``.

    cartesianX/Y/Z as doubles, intensity (float, isIntensityInvalid where NaN), timeStamp =
    ``cloud.t_s`` (isTimeStampInvalid where not finite), and the profile and beam index in the
    extension fields ``vilma:profileIndex`` and ``vilma:beamIndex`` (namespace ``VILMA_URI``).
    """
    path = Path(path)
    n = len(cloud)
    i_lo, i_hi, i_all = _limits(cloud.intensity, np.isfinite(cloud.intensity))
    t_ok = np.isfinite(cloud.t_s)
    fields = [
        _Field("cartesianX", "double"),
        _Field("cartesianY", "double"),
        _Field("cartesianZ", "double"),
        _Field("intensity", "single", i_lo, i_hi),
        _Field("timeStamp", "double"),
        _Field(PROFILE_INDEX_FIELD, "int", *_int_limits(cloud.profile_index)),
        _Field(BEAM_INDEX_FIELD, "int", *_int_limits(cloud.beam_index)),
    ]
    if not i_all:
        fields.append(_Field("isIntensityInvalid", "int", 0, 1))
    if not t_ok.all():
        fields.append(_Field("isTimeStampInvalid", "int", 0, 1))
    names = {f.name for f in fields}

    def fill(start: int, stop: int, out: dict) -> None:
        xyz = cloud.points_xyz[start:stop]
        for k, axis in enumerate("XYZ"):
            out[f"cartesian{axis}"][:] = xyz[:, k]
        i = cloud.intensity[start:stop]
        out["intensity"][:] = np.where(np.isfinite(i), i, 0.0)
        out["timeStamp"][:] = np.where(t_ok[start:stop], cloud.t_s[start:stop], 0.0)
        out[PROFILE_INDEX_FIELD][:] = cloud.profile_index[start:stop]
        out[BEAM_INDEX_FIELD][:] = cloud.beam_index[start:stop]
        if "isIntensityInvalid" in names:
            out["isIntensityInvalid"][:] = ~np.isfinite(i)
        if "isTimeStampInvalid" in names:
            out["isTimeStampInvalid"][:] = ~t_ok[start:stop]

    with _writing(path) as imf:
        imf.extensionsAdd(VILMA_PREFIX, VILMA_URI)
        scan, points = _new_scan(imf, path.stem, CLOUD_DESCRIPTION, fields)
        _set_bounds(imf, scan, "intensityLimits", ("intensity",), [i_lo], [i_hi])
        if n:
            lo, hi = cloud.points_xyz.min(axis=0), cloud.points_xyz.max(axis=0)
            _set_bounds(imf, scan, "cartesianBounds", ("x", "y", "z"), lo, hi)
        _write_points(imf, points, fields, n, fill)


def _int_limits(values: np.ndarray) -> tuple[int, int]:
    if values.size == 0:
        return -1, 0
    return int(min(values.min(), -1)), int(max(values.max(), 0))


__all__ = [
    "CAPTURE_DESCRIPTION",
    "CLOUD_DESCRIPTION",
    "e57_holds_cloud",
    "read_e57_capture",
    "read_e57_cloud",
    "split_profiles",
    "write_e57_capture",
    "write_e57_cloud",
]
