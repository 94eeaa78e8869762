"""ROS1 and ROS2 bags of ``sensor_msgs/LaserScan``, through rosbags (no ROS installation needed).

One LaserScan message is one profile. The rules, shared with every tool that writes bags for us:

* Ray ``i`` of a message is at laser angle ``phi_i = angle_min + i * angle_increment`` and time
  ``header.stamp + i * time_increment``. Its direction in the sensor frame is
  ``R @ (cos phi_i, sin phi_i, 0)`` with ``R = input.laser_to_sensor_rotation``; the beam angle is
  ``atan2(X, Z)`` of that direction and the range is unchanged. The default ``R`` makes the beam
  angle equal ``phi``. A mounting that tilts any ray more than 1e-3 (unit-vector Y component) out
  of the sensor's X-Z plane is refused.
* A range is valid only if it is finite (REP 117: ``+inf`` no return, ``-inf`` too close, NaN
  erroneous; all are invalid), inside the message's ``[range_min, range_max]`` and inside the
  device's ``[min_range_m, max_range_m]``.
* ``profile_t_s`` is the header stamp in seconds on the bag's own clock, and ``point_dt_s`` is
  ``i * time_increment``. Messages must come with strictly increasing stamps; they are never
  re-sorted.
* Messages shorter than the longest are padded with invalid beams whose angle is NaN.

The writer inverts these rules; see :func:`write_bag_capture`.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import DeviceConfig, InputConfig
from ..errors import DataError, InputFileError, OutputError
from ..model import Capture, seconds_to_ns
from .atomic import atomic_path

LASERSCAN = "sensor_msgs/msg/LaserScan"
OUT_OF_PLANE_LIMIT = 1e-3
"""Largest |Y| of a unit ray direction that still counts as lying in the X-Z scan plane."""
SPACING_TOLERANCE_RAD = 1e-6
"""Largest departure of a capture's beam angles from equal spacing that a LaserScan may absorb."""
TIMING_TOLERANCE_S = 1e-6
"""Largest departure of a capture's beam times from equal steps that a LaserScan may absorb."""


# ---------------------------------------------------------------------------------------------
# Reading


def read_bag_capture(path: Path, device: DeviceConfig, options: InputConfig) -> Capture:
    """Read the LaserScan messages of a ROS1 or ROS2 bag as a capture.

    Parameters
    ----------
    path : Path
        A ROS1 ``.bag`` file, a rosbag2 folder (with ``metadata.yaml``), or a ``.db3``/``.mcap``
        file of one. A storage file whose folder has ``metadata.yaml`` is read as that whole
        folder (all its storage files); a bare storage file without one is read on its own.
    device : DeviceConfig
        Range limits (``min_range_m``, ``max_range_m``) and, for messages that give no timing at
        all, ``profile_rate_hz`` and ``field_of_view_deg``.
    options : InputConfig
        ``bag_topic`` (empty: the bag's only LaserScan topic) and ``laser_to_sensor_rotation``.

    Notes
    -----
    A message whose ``time_increment`` is 0 gets its beam step from, in this order:

    1. ``scan_time > 0``: ``scan_time * |angle_increment| / (2 pi)``, i.e. the mirror turns once
       per ``scan_time`` (the period between scans) at a constant rate, so a beam step takes the
       matching share of the period. This equals ``scan_time * |span| / (2 pi) / (n - 1)``.
    2. otherwise the device model: the ``n`` beams share ``field_of_view_deg / 360`` of the
       profile period ``1 / profile_rate_hz``, so ``point_dt_s[i] = i * share / (rate * n)``.

    Raises
    ------
    InputFileError
        Naming ``path`` and the problem, for every failure (rosbags errors included).
    """
    path = Path(path)
    rotation = np.asarray(options.laser_to_sensor_rotation, dtype=np.float64)
    with _open_bag(path) as reader:
        connections = _scan_connections(path, reader, options.bag_topic)
        scans = _read_scans(path, reader, connections)
    return _scans_to_capture(path, scans, device, rotation)


def _bag_paths(path: Path) -> list[Path]:
    """What to hand to AnyReader: the .bag file, or the rosbag2 folder (or bare storage file)."""
    if not path.exists():
        raise InputFileError(path, "file not found")
    if path.is_dir():
        if not (path / "metadata.yaml").exists():
            raise InputFileError(path, "folder is not a rosbag2 bag (it has no metadata.yaml)")
        return [path]
    suffix = path.suffix.lower()
    if suffix == ".bag":
        return [path]
    if suffix in {".db3", ".mcap"}:
        # The folder's metadata lists every storage file and the message types.
        return [path.parent] if (path.parent / "metadata.yaml").exists() else [path]
    raise InputFileError(path, f"not a bag ({suffix or 'no suffix'}); use .bag, .db3, .mcap")


@contextlib.contextmanager
def _open_bag(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    paths = _bag_paths(path)
    ros1 = paths[0].suffix.lower() == ".bag"
    bare = paths[0].is_file() and not ros1
    try:
        # ROS1 bags always embed their definitions; old ROS2 bags may hold none.
        store = None if ros1 else get_typestore(Stores.ROS2_HUMBLE)
        reader = AnyReader(paths, default_typestore=store)
        reader.open()
    except Exception as exc:  # rosbags raises many kinds (struct, sqlite, yaml, ...) on bad files
        hint = " (read as a bare storage file: no metadata.yaml beside it)" if bare else ""
        raise InputFileError(
            path, f"cannot open the bag, corrupt or truncated{hint}: {_describe(exc)}"
        ) from None
    try:
        yield reader
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _scan_connections(path: Path, reader, wanted: str) -> list:
    """The connections of the one LaserScan topic to read."""
    scans = [c for c in reader.connections if c.msgtype == LASERSCAN]
    scan_topics = sorted({c.topic for c in scans})
    if not scan_topics:
        present = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
        held = ", ".join(present) if present else "no topics at all"
        raise InputFileError(path, f"no sensor_msgs/LaserScan messages; the bag holds {held}")
    if wanted:
        if wanted not in scan_topics:
            raise InputFileError(
                path,
                f"LaserScan topic {wanted!r} (input.bag_topic) not found; LaserScan topics "
                f"present: {', '.join(scan_topics)}",
            )
        topic = wanted
    elif len(scan_topics) > 1:
        raise InputFileError(
            path,
            f"several LaserScan topics ({', '.join(scan_topics)}); set input.bag_topic to the "
            "one to read",
        )
    else:
        topic = scan_topics[0]
    return [c for c in scans if c.topic == topic]


@dataclass
class _Scans:
    """The LaserScan fields of a topic, one row per message."""

    topic: str
    frame_id: str
    stamp_ns: np.ndarray  # (P,) int64
    fields: np.ndarray  # (P, 7) float64: angle_min, angle_increment, time_increment,
    #                     scan_time, range_min, range_max, n_rays
    ranges: np.ndarray  # (P, B) float64, NaN beyond a message's rays
    intensities: np.ndarray  # (P, B) float32, NaN where not given


class _Grid:
    """Row-by-row storage of ragged messages: preallocated, grown only if the bag's counts lie."""

    def __init__(self, rows: int, cols: int):
        self.ranges = np.full((max(rows, 1), max(cols, 1)), np.nan)
        self.intensities = np.full(self.ranges.shape, np.nan, np.float32)

    def fit(self, row: int, cols: int) -> None:
        rows_now, cols_now = self.ranges.shape
        if row < rows_now and cols <= cols_now:
            return
        shape = (rows_now if row < rows_now else max(2 * rows_now, row + 1), max(cols_now, cols))
        for name, dtype in (("ranges", np.float64), ("intensities", np.float32)):
            old = getattr(self, name)
            new = np.full(shape, np.nan, dtype)
            new[: old.shape[0], : old.shape[1]] = old
            setattr(self, name, new)


def _read_scans(path: Path, reader, connections: list) -> _Scans:
    expected = sum(c.msgcount for c in connections)
    grid: _Grid | None = None
    stamps: list[int] = []
    fields: list[tuple[float, ...]] = []
    frame_id = ""
    for k, msg in enumerate(_messages(path, reader, connections)):
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        if stamps and stamp <= stamps[-1]:
            raise InputFileError(
                path,
                f"scan messages are not in time order: message {k} (counting from 0) has header "
                f"stamp {_format_stamp(stamp)} s, message {k - 1} has {_format_stamp(stamps[-1])} "
                "s; stamps must increase strictly (vilma-opt does not re-sort them)",
            )
        n = len(msg.ranges)
        if grid is None:
            grid, frame_id = _Grid(expected, n), msg.header.frame_id
        grid.fit(k, n)
        grid.ranges[k, :n] = msg.ranges
        m = min(n, len(msg.intensities))
        grid.intensities[k, :m] = msg.intensities[:m]
        stamps.append(stamp)
        fields.append(
            (
                msg.angle_min,
                msg.angle_increment,
                msg.time_increment,
                msg.scan_time,
                msg.range_min,
                msg.range_max,
                n,
            )
        )
    if grid is None:
        raise InputFileError(path, f"no LaserScan messages on topic {connections[0].topic}")
    table = np.array(fields, dtype=np.float64)
    width = max(int(table[:, 6].max()), 1)
    return _Scans(
        topic=connections[0].topic,
        frame_id=frame_id,
        stamp_ns=np.array(stamps, dtype=np.int64),
        fields=table,
        ranges=grid.ranges[: len(stamps), :width],
        intensities=grid.intensities[: len(stamps), :width],
    )


def _messages(path: Path, reader, connections: list):
    """Deserialized messages in bag order; any rosbags failure becomes an InputFileError."""
    deserialize = reader.deserialize
    if LASERSCAN not in reader.typestore.fielddefs:
        # A ROS2 bag with definitions for other types only: LaserScan is the same in every distro.
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_HUMBLE)
        deserialize = store.deserialize_cdr
    try:
        for connection, _, raw in reader.messages(connections=connections):
            yield deserialize(raw, connection.msgtype)
    except Exception as exc:  # rosbags raises many kinds on damaged data; none may leak
        raise InputFileError(path, f"corrupt or truncated bag: {_describe(exc)}") from None


def _format_stamp(stamp_ns: int) -> str:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return f"{sec}.{nsec:09d}"


def _scans_to_capture(
    path: Path, scans: _Scans, device: DeviceConfig, rotation: np.ndarray
) -> Capture:
    n_rays = scans.fields[:, 6].astype(np.int64)
    angle = _beam_angles(path, scans.fields, n_rays, scans.ranges.shape[1], rotation)
    point_dt = _beam_times(path, scans.fields, n_rays, scans.ranges.shape[1], device)
    valid = _valid_ranges(scans, device)
    if not valid.any():
        raise InputFileError(
            path,
            f"no valid ranges at all in {len(scans.stamp_ns)} messages on {scans.topic}: every "
            "range is NaN/inf or outside the message's [range_min, range_max] or the device's "
            f"[{device.min_range_m}, {device.max_range_m}] m",
        )
    stamp = scans.stamp_ns
    origin_ns = int(stamp[0])
    try:
        return Capture(
            # Relative to the first stamp in integers: epoch stamps as float64 keep 0.24 us.
            profile_t_s=(stamp - origin_ns).astype(np.float64) / 1e9,
            angle_rad=angle,
            range_m=scans.ranges,
            intensity=scans.intensities,
            valid=valid,
            point_dt_s=point_dt,
            source=str(path),
            meta={"format": "rosbag", "topic": scans.topic, "frame_id": scans.frame_id},
            time_origin_ns=origin_ns,
        )
    except DataError as exc:
        raise InputFileError(path, str(exc)) from None


def _laser_to_sensor(phi: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Beam angle atan2(X, Z) and out-of-plane component Y of R @ (cos phi, sin phi, 0)."""
    c, s = np.cos(phi), np.sin(phi)
    x = rotation[0, 0] * c + rotation[0, 1] * s
    y = rotation[1, 0] * c + rotation[1, 1] * s
    z = rotation[2, 0] * c + rotation[2, 1] * s
    return np.arctan2(x, z), y


def _beam_angles(
    path: Path, fields: np.ndarray, n_rays: np.ndarray, width: int, rotation: np.ndarray
) -> np.ndarray:
    angle_min, step = fields[:, 0], fields[:, 1]
    if not (np.all(np.isfinite(angle_min)) and np.all(np.isfinite(step))):
        k = int(np.argmin(np.isfinite(angle_min) & np.isfinite(step)))
        raise InputFileError(path, f"message {k} has a non-finite angle_min or angle_increment")
    beam = np.arange(width)
    same = bool(np.all(angle_min == angle_min[0]) and np.all(step == step[0]))
    same = same and bool(np.all(n_rays == width))
    if same:  # the usual case: one row of angles shared by every profile, no (P, B) copy
        phi = (angle_min[0] + step[0] * beam)[None, :]
        rays = np.ones(phi.shape, dtype=bool)
    else:
        phi = angle_min[:, None] + step[:, None] * beam[None, :]
        rays = beam[None, :] < n_rays[:, None]
    angle, y = _laser_to_sensor(phi, rotation)
    tilt = np.where(rays, np.abs(y), 0.0)
    if tilt.max() > OUT_OF_PLANE_LIMIT:
        k, i = np.unravel_index(int(np.argmax(tilt)), tilt.shape)
        raise InputFileError(
            path,
            "the mounting (input.laser_to_sensor_rotation) does not put the scan plane on X-Z: "
            f"the ray at laser angle {phi[k, i]:.4f} rad points {y[k, i]:+.4f} along the sensor's "
            f"Y axis (limit {OUT_OF_PLANE_LIMIT})",
        )
    if same:
        return np.broadcast_to(angle, (len(n_rays), width))
    return np.where(rays, angle, np.nan)


def _time_steps(path: Path, fields: np.ndarray, n_rays: np.ndarray, device: DeviceConfig):
    """Seconds between consecutive rays of each message (fallbacks: see read_bag_capture)."""
    step_s, scan_time_s = fields[:, 2], fields[:, 3]
    if not np.all(np.isfinite(step_s)) or np.any(step_s < 0):
        k = int(np.argmax(~np.isfinite(step_s) | (step_s < 0)))
        raise InputFileError(
            path, f"message {k} has time_increment {step_s[k]}; it must be finite and >= 0"
        )
    from_scan_time = scan_time_s * np.abs(fields[:, 1]) / (2.0 * math.pi)
    share = device.field_of_view_deg / 360.0
    from_device = share / (device.profile_rate_hz * np.maximum(n_rays, 1))
    fallback = np.where(scan_time_s > 0, from_scan_time, from_device)
    return np.where(step_s != 0, step_s, fallback)


def _beam_times(
    path: Path, fields: np.ndarray, n_rays: np.ndarray, width: int, device: DeviceConfig
) -> np.ndarray:
    step_s = _time_steps(path, fields, n_rays, device)
    beam = np.arange(width, dtype=np.float64)
    if np.all(step_s == step_s[0]):
        return np.broadcast_to((beam * step_s[0]).astype(np.float32), (len(step_s), width))
    # Padded cells continue the message's own step, so times stay finite and monotone.
    return (step_s[:, None] * beam[None, :]).astype(np.float32)


def _valid_ranges(scans: _Scans, device: DeviceConfig) -> np.ndarray:
    r = scans.ranges
    low = np.maximum(scans.fields[:, 4], device.min_range_m)[:, None]
    high = np.minimum(scans.fields[:, 5], device.max_range_m)[:, None]
    with np.errstate(invalid="ignore"):
        return np.isfinite(r) & (r > 0) & (r >= low) & (r <= high)


# ---------------------------------------------------------------------------------------------
# Writing


@dataclass
class _ScanRows:
    """A capture in LaserScan terms: shared angles, per-message stamps and time steps."""

    stamp_ns: np.ndarray  # (P,) int64
    angle_min: float
    angle_increment: float
    time_increment: np.ndarray  # (P,) float64
    scan_time: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # (P, B) float32, NaN where invalid
    intensities: np.ndarray | None  # (P, B) float32, or None when the capture has none


def write_bag_capture(
    path: Path,
    capture: Capture,
    *,
    topic: str = "/scan",
    frame_id: str = "laser",
    rotation=None,
) -> None:
    """Write a capture as LaserScan messages, one per profile: the reader's rules inverted.

    ``.bag`` writes ROS1; anything else a rosbag2 folder (format version 8): sqlite3 storage,
    or MCAP for a ``.mcap`` suffix. A ``.db3``/``.mcap`` path ``dir/name.db3`` becomes the folder
    ``dir/name`` holding ``name.db3`` and ``metadata.yaml``. An existing bag folder is not
    overwritten; a ``.bag`` file is replaced atomically.

    The laser angles are ``R.T`` applied to the beam directions (``R = rotation``, default
    ``InputConfig().laser_to_sensor_rotation``, under which laser angle = beam angle).
    ``angle_min`` and ``angle_increment`` come from each beam column's median angle over the
    profiles (valid beams only); ``time_increment`` from each profile's beam times; the stamp is
    the time of the profile's column 0. Invalid beams are written as NaN ranges, REP 117's
    "erroneous or missing" value (``+inf`` would claim "no return", which a capture does not
    know). ``range_min``/``range_max`` are the smallest and largest valid ranges.

    Raises
    ------
    OutputError
        If the valid beams' angles depart more than 1e-6 rad from equal spacing, a profile's beam
        times more than 1e-6 s from equal steps (a LaserScan can hold neither), a profile time is
        negative, or the bag cannot be written. A failed write leaves nothing at ``path``.
    """
    path = Path(path)
    matrix = _writer_rotation(path, rotation)
    rows = _capture_to_rows(path, capture, matrix)
    try:
        if path.suffix.lower() == ".bag":
            _write_ros1(path, rows, topic, frame_id)
        else:
            _write_ros2(path, rows, topic, frame_id)
    except OutputError:
        raise
    except Exception as exc:  # rosbags' own writer errors, disk full, ...
        raise OutputError(f"{path}: cannot write the bag ({_describe(exc)})") from None


def _writer_rotation(path: Path, rotation) -> np.ndarray:
    if rotation is None:
        rotation = InputConfig().laser_to_sensor_rotation
    m = np.asarray(rotation, dtype=np.float64)
    if m.shape != (3, 3) or not np.allclose(m @ m.T, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0:
        raise OutputError(f"{path}: rotation must be a proper 3x3 rotation matrix")
    tilt = math.sqrt(max(0.0, 1.0 - m[1, 2] ** 2))  # |Y| bound of every in-plane ray
    if tilt > OUT_OF_PLANE_LIMIT:
        raise OutputError(
            f"{path}: the rotation does not put the laser's scan plane on the sensor's X-Z plane"
        )
    return m


def _capture_to_rows(path: Path, capture: Capture, rotation: np.ndarray) -> _ScanRows:
    angle_min, step = _equal_spacing(path, capture, rotation)
    stamp_ns, time_step = _stamps_and_steps(path, capture)
    ranges = np.where(capture.valid, capture.range_m, np.nan).astype(np.float32)
    good = ranges[capture.valid]
    intensity = capture.intensity
    dt = np.diff(capture.profile_t_s)
    return _ScanRows(
        stamp_ns=stamp_ns,
        angle_min=angle_min,
        angle_increment=step,
        time_increment=time_step,
        scan_time=float(np.median(dt)) if dt.size else 0.0,
        range_min=float(good.min()) if good.size else 0.0,
        range_max=float(good.max()) if good.size else 0.0,
        ranges=ranges,
        intensities=None if np.all(np.isnan(intensity)) else np.asarray(intensity, np.float32),
    )


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _unwrap_columns(median: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Column angles made continuous across gaps of missing columns.

    np.unwrap would take a gap of g columns, whose true change is g steps and may exceed pi, as
    a wrap. The step is first found from neighbouring known columns (unambiguous while below pi;
    without neighbours, from the first pair), then each change is taken nearest g such steps.
    """
    if known.size < 2:
        return median
    gaps = np.diff(known)
    change = _wrap(np.diff(median))
    neighbours = gaps == 1
    step = float(np.median(change[neighbours])) if neighbours.any() else change[0] / gaps[0]
    predicted = step * gaps
    steps = predicted + _wrap(change - predicted)
    return median[0] + np.concatenate(([0.0], np.cumsum(steps)))


def _equal_spacing(path: Path, capture: Capture, rotation: np.ndarray) -> tuple[float, float]:
    """angle_min and angle_increment of the laser angles; OutputError unless equally spaced."""
    a = capture.angle_rad
    valid = capture.valid & np.isfinite(a)
    sa, ca = np.sin(a), np.cos(a)
    # R.T @ (sin a, 0, cos a): the laser-frame direction of a beam.
    laser_x = rotation[0, 0] * sa + rotation[2, 0] * ca
    laser_y = rotation[0, 1] * sa + rotation[2, 1] * ca
    phi = np.arctan2(laser_y, laser_x)
    phi = np.where(valid, phi, np.nan)
    known = np.flatnonzero(valid.any(axis=0))
    n_beams = capture.n_beams
    if known.size == 0:
        return 0.0, 0.0
    if n_beams > 1 and known.size < 2:
        raise OutputError(f"{path}: need valid beams in two columns to find the angle increment")
    # Median around each column's first valid angle, so a column at +-pi does not split.
    ref = phi[np.argmax(valid, axis=0)[known], known]
    median = ref + np.nanmedian(_wrap(phi[:, known] - ref), axis=0)
    median = _unwrap_columns(median, known)
    step = (median[-1] - median[0]) / (known[-1] - known[0]) if known.size > 1 else 0.0
    start = median[0] - step * known[0]
    line = start + step * np.arange(n_beams)
    off = np.where(valid, np.abs(_wrap(phi - line[None, :])), 0.0)
    worst = float(off.max())
    if worst > SPACING_TOLERANCE_RAD:
        p, b = np.unravel_index(int(np.argmax(off)), off.shape)
        raise OutputError(
            f"{path}: beam angles are not equally spaced (profile {p}, beam {b} is {worst:.2e} rad "
            f"from angle_min + i * angle_increment; limit {SPACING_TOLERANCE_RAD} rad); a "
            "LaserScan holds one equally spaced angle set per message, write .npz instead"
        )
    return float(_wrap(np.array(start))), float(step)


def _stamps_and_steps(path: Path, capture: Capture) -> tuple[np.ndarray, np.ndarray]:
    """Header stamps (ns) at each profile's column 0 and each profile's time_increment."""
    dt = capture.point_dt_s.astype(np.float64)
    n_beams = capture.n_beams
    step = (dt[:, -1] - dt[:, 0]) / (n_beams - 1) if n_beams > 1 else np.zeros(capture.n_profiles)
    off = np.abs(dt - dt[:, :1] - step[:, None] * np.arange(n_beams)[None, :])
    if off.max() > TIMING_TOLERANCE_S:
        p, b = np.unravel_index(int(np.argmax(off)), off.shape)
        raise OutputError(
            f"{path}: beam times are not equally spaced in profile {p} (beam {b} is "
            f"{off[p, b]:.2e} s off; limit {TIMING_TOLERANCE_S} s); a LaserScan holds one "
            "time_increment per message, write .npz instead"
        )
    if np.any(step < 0):
        raise OutputError(f"{path}: beam times decrease along a profile; a LaserScan cannot say so")
    t = capture.profile_t_s + dt[:, 0]  # relative to the capture's time origin
    stamp_ns = capture.time_origin_ns + seconds_to_ns(t)
    if stamp_ns.min() < 0:
        raise OutputError(f"{path}: profile times before 0 s cannot be ROS time stamps")
    if np.any(np.diff(stamp_ns) <= 0):
        raise OutputError(f"{path}: profile times collide at nanosecond resolution")
    return stamp_ns, step


def _messages_to_write(rows: _ScanRows, typestore, frame_id: str, ros1: bool):
    types = typestore.types
    scan, header, time = (
        types[LASERSCAN],
        types["std_msgs/msg/Header"],
        types["builtin_interfaces/msg/Time"],
    )
    serialize = typestore.serialize_ros1 if ros1 else typestore.serialize_cdr
    n_beams = rows.ranges.shape[1]
    empty = np.zeros(0, np.float32)
    for p, stamp in enumerate(rows.stamp_ns.tolist()):
        sec, nsec = divmod(stamp, 1_000_000_000)
        head = (
            header(seq=p, stamp=time(sec=sec, nanosec=nsec), frame_id=frame_id)
            if ros1
            else header(stamp=time(sec=sec, nanosec=nsec), frame_id=frame_id)
        )
        msg = scan(
            header=head,
            angle_min=rows.angle_min,
            angle_max=rows.angle_min + (n_beams - 1) * rows.angle_increment,
            angle_increment=rows.angle_increment,
            time_increment=float(rows.time_increment[p]),
            scan_time=rows.scan_time,
            range_min=rows.range_min,
            range_max=rows.range_max,
            ranges=rows.ranges[p],
            intensities=empty if rows.intensities is None else rows.intensities[p],
        )
        yield stamp, serialize(msg, LASERSCAN)


def _write_ros1(path: Path, rows: _ScanRows, topic: str, frame_id: str) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with atomic_path(path) as tmp, Writer(tmp) as writer:
        connection = writer.add_connection(topic, LASERSCAN, typestore=store)
        for stamp, data in _messages_to_write(rows, store, frame_id, ros1=True):
            writer.write(connection, stamp, data)


def _write_ros2(path: Path, rows: _ScanRows, topic: str, frame_id: str) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    mcap = path.suffix.lower() == ".mcap"
    folder = path.with_suffix("") if path.suffix.lower() in {".db3", ".mcap"} else path
    if folder.exists():
        raise OutputError(f"{folder}: exists already; remove it to write a new bag folder")
    # Stage inside a hidden folder so the storage file gets its final name, then move it in.
    stage = folder.parent / f".{folder.name}.{uuid.uuid4().hex[:8]}.partial"
    try:
        stage.mkdir(parents=True)
    except OSError as exc:
        raise OutputError(f"{folder.parent}: cannot create the folder ({exc.strerror})") from None
    store = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
    try:
        with Writer(stage / folder.name, version=8, storage_plugin=plugin) as writer:
            connection = writer.add_connection(topic, LASERSCAN, typestore=store)
            for stamp, data in _messages_to_write(rows, store, frame_id, ros1=False):
                writer.write(connection, stamp, data)
        for item in (stage / folder.name).iterdir():
            with open(item, "rb") as fh:
                os.fsync(fh.fileno())
        os.rename(stage / folder.name, folder)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
