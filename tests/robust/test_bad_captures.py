"""Captures whose values break the data model's rules, written as other tools would write them.

NaN, negative, zero and huge ranges; duplicated and out-of-order profile and beam times;
profiles of differing length; empty captures. Each is written as a native ``.npz`` (raw arrays,
bypassing the model), an E57 file (libE57 directly) and a ROS bag (rosbags' writers), read by the
library and by ``vilma-opt info``. Each case states its outcome: an error naming the file and
the problem, or the capture the documented conventions give.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from vilma_opt.config import VilmaConfig
from vilma_opt.errors import DataError, InputFileError
from vilma_opt.io import read_capture
from vilma_opt.model import Capture
from vilma_opt.testing.bag_messages import ROS1, ROS2, scan
from vilma_opt.testing.e57_raw import grid_indices, planar_xyz, write_raw_e57

from .conftest import assert_one_line_error, invoke
from .corpus import sample_capture

P, B = 6, 10


def raw_npz(path: Path, **changes) -> Path:
    """A native capture file with arrays as given, never passed through the model."""
    cap = sample_capture(P, B)
    arrays = {
        name: np.array(getattr(cap, name))
        for name in ("profile_t_s", "angle_rad", "range_m", "intensity", "valid", "point_dt_s")
    }
    for name, edit in changes.items():
        arrays[name] = edit(arrays[name]) if callable(edit) else edit
    header = json.dumps({"format": "vilma-opt-capture", "version": 1, "source": "raw", "meta": {}})
    with open(path, "wb") as fh:
        np.savez(fh, header=np.array(header), **arrays)
    return path


def _set(index, value):
    def edit(a):
        a = np.array(a)
        a[index] = value
        return a

    return edit


def raw_e57(path: Path, *, range_m=None, t=None, spherical=False, state=None) -> Path:
    """A structured E57 capture of P x B points written through libE57 directly."""
    angle = np.tile(np.linspace(-2.5, 2.5, B), P)
    r = np.full(angle.size, 2.0) if range_m is None else np.asarray(range_m, float)
    if t is None:
        t = np.repeat(np.arange(P) / 95.0, B) + np.tile(np.arange(B) * 1e-5, P)
    if spherical:  # the scan plane X-Z: azimuth 0 (X) or pi, elevation = pi/2 - |angle|
        fields = {
            "sphericalRange": r,
            "sphericalAzimuth": np.where(angle >= 0, 0.0, np.pi),
            "sphericalElevation": np.pi / 2 - np.abs(angle),
        }
    else:
        fields = planar_xyz(angle, r)
    if state is not None:
        fields["cartesianInvalidState" if not spherical else "sphericalInvalidState"] = state
    write_raw_e57(path, [{**fields, **grid_indices(P, B), "timeStamp": np.asarray(t, float)}])
    return path


def laser_bag(path: Path, ranges: list, stamps_s=None, **fields) -> Path:
    """LaserScan messages written by rosbags: ROS1 for ``.bag``, else a rosbag2 folder (sqlite3,
    or MCAP when the name ends in ``.mcap``); returns what to read."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    ros1 = path.suffix == ".bag"
    store = ROS1 if ros1 else ROS2
    stamps_s = stamps_s if stamps_s is not None else [1.0 + k / 95.0 for k in range(len(ranges))]
    if ros1:
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if path.suffix == ".mcap" else StoragePlugin.SQLITE3
        path = path.with_suffix("")
        writer = Writer2(path, version=9, storage_plugin=plugin)
    with writer:
        conn = writer.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=store)
        for k, (s, r) in enumerate(zip(stamps_s, ranges)):
            msg = scan(store, int(round(s * 1e9)), r, **fields)
            data = (store.serialize_ros1 if ros1 else store.serialize_cdr)(msg, msg.__msgtype__)
            writer.write(conn, 1_000_000_000 + k, data)
    return path


def read(path: Path) -> Capture:
    return read_capture(path, VilmaConfig())


def assert_error(path: Path, *phrases: str) -> str:
    """The library and the CLI both refuse the file with one message naming it."""
    with pytest.raises(InputFileError) as excinfo:
        read(path)
    text = str(excinfo.value)
    assert str(path) in text
    for phrase in phrases:
        assert phrase in text, text
    # The CLI may read through another path (native files stream chunk by chunk): its one line
    # must name the file; the wording of the problem is the library's above.
    assert_one_line_error(invoke("info", path), path)
    return text


def assert_info_ok(path: Path) -> None:
    result = invoke("info", path)
    assert result.exit_code == 0, result.output


BAD_RANGES = {"nan": np.nan, "negative": -1.5, "zero": 0.0, "huge": 1e9}


# ------------------------------------------------------------------------------- ranges


@pytest.mark.parametrize("kind", ["nan", "negative", "zero"])
def test_native_bad_range_on_valid_beam_is_refused(tmp_path, kind):
    path = raw_npz(
        tmp_path / f"{kind}.npz", range_m=_set((2, 3), BAD_RANGES[kind]), valid=_set((2, 3), True)
    )
    assert_error(path, "valid beams must have finite, positive ranges")


def test_native_huge_range_is_kept(tmp_path):
    path = raw_npz(tmp_path / "huge.npz", range_m=_set((2, 3), 1e9), valid=_set((2, 3), True))
    cap = read(path)
    assert cap.range_m[2, 3] == 1e9 and cap.valid[2, 3]
    assert_info_ok(path)


@pytest.mark.parametrize("spherical", [False, True])
def test_e57_nan_range_marked_valid_is_refused(tmp_path, spherical):
    r = np.full(P * B, 2.0)
    r[[13, 27]] = np.nan
    path = raw_e57(tmp_path / "nan.e57", range_m=r, spherical=spherical)
    assert_error(path, "2 points marked valid have NaN or infinite coordinates", "profile 1")


def test_e57_negative_spherical_range_is_refused(tmp_path):
    r = np.full(P * B, 2.0)
    r[25] = -2.0  # would put the point behind the scanner
    path = raw_e57(tmp_path / "neg.e57", range_m=r, spherical=True)
    assert_error(path, "1 points marked valid", "sphericalRange must be finite and >= 0")


def test_e57_zero_range_is_no_return(tmp_path):
    r = np.full(P * B, 2.0)
    r[[4, 33]] = 0.0
    cap = read(raw_e57(tmp_path / "zero.e57", range_m=r))
    assert cap.n_valid == P * B - 2
    assert not cap.valid[0, 4] and not cap.valid[3, 3]


def test_e57_huge_range_is_kept(tmp_path):
    r = np.full(P * B, 2.0)
    r[7] = 1e9
    cap = read(raw_e57(tmp_path / "huge.e57", range_m=r))
    assert_allclose(cap.range_m[0, 7], 1e9, rtol=1e-12)
    assert cap.n_valid == P * B


@pytest.mark.parametrize("suffix", [".bag", ".db3", ".mcap"])
def test_bag_bad_ranges_are_invalid_beams(tmp_path, suffix):
    ranges = [np.full(8, 3.0) for _ in range(4)]
    for k, value in enumerate(BAD_RANGES.values()):
        ranges[k][k + 2] = value
    read_path = laser_bag(tmp_path / f"bad{suffix}", ranges)
    cap = read(read_path)
    assert cap.range_m.shape == (4, 8)
    expected = np.ones((4, 8), bool)
    for k in range(4):
        expected[k, k + 2] = False
    assert_array_equal(cap.valid, expected)
    assert_array_equal(cap.range_m[cap.valid], 3.0)
    assert_info_ok(read_path)


# ------------------------------------------------------------------------------- times


@pytest.mark.parametrize(
    "times",
    [[0.0, 0.01, 0.01, 0.03, 0.04, 0.05], [0.0, 0.01, 0.03, 0.02, 0.04, 0.05]],
    ids=["duplicated", "out-of-order"],
)
def test_native_profile_times_must_increase(tmp_path, times):
    path = raw_npz(tmp_path / "t.npz", profile_t_s=np.array(times))
    assert_error(path, "profile times must increase strictly")


def test_native_nan_profile_time(tmp_path):
    path = raw_npz(tmp_path / "t.npz", profile_t_s=_set(3, np.nan))
    assert_error(path, "profile times contain NaN")


@pytest.mark.parametrize(
    "profile_times", [[0, 1, 1, 3, 4, 5], [0, 1, 3, 2, 4, 5]], ids=["duplicated", "out-of-order"]
)
def test_e57_profile_times_must_increase(tmp_path, profile_times):
    t = np.repeat(np.array(profile_times) / 95.0, B) + np.tile(np.arange(B) * 1e-5, P)
    assert_error(
        raw_e57(tmp_path / "t.e57", t=t), "profile times (timeStamp) must increase strictly"
    )


@pytest.mark.parametrize(
    "stamps", [[1.0, 1.01, 1.01, 1.03], [1.0, 1.02, 1.01, 1.03]], ids=["duplicated", "out-of-order"]
)
@pytest.mark.parametrize("suffix", [".bag", ".mcap"])
def test_bag_stamps_must_increase(tmp_path, stamps, suffix):
    path = laser_bag(tmp_path / f"s{suffix}", [np.full(5, 2.0)] * 4, stamps_s=stamps)
    assert_error(path, "not in time order")


def test_beam_times_duplicated_or_out_of_order_are_kept(tmp_path):
    """Beam times are what the file says: equal ones and ones against the beam order alike."""
    dt = np.tile(np.arange(B, dtype=np.float32) * 1e-4, (P, 1))
    dt[1] = 0.0  # every beam of profile 1 at one instant
    dt[2] = dt[2][::-1]  # profile 2 recorded against the beam order
    cap = read(raw_npz(tmp_path / "dt.npz", point_dt_s=dt))
    assert_array_equal(cap.point_dt_s, dt)
    t = np.repeat(np.arange(P) / 95.0, B) + dt.ravel().astype(np.float64)
    e57 = read(raw_e57(tmp_path / "dt.e57", t=t))
    assert_allclose(e57.profile_t_s, np.arange(P) / 95.0, atol=1e-9)
    assert_allclose(e57.point_dt_s, dt, atol=1e-9)


def test_native_negative_beam_time_is_refused(tmp_path):
    path = raw_npz(tmp_path / "dt.npz", point_dt_s=_set((1, 4), -1e-4))
    assert_error(path, "point_dt_s must be finite and >= 0")


def test_bag_zero_time_increment_uses_the_device_model(tmp_path):
    path = laser_bag(tmp_path / "z.bag", [np.full(6, 2.0)] * 3, time_increment=0.0)
    cap = read(path)
    share = 300.0 / 360.0
    assert_allclose(cap.point_dt_s[0], np.arange(6) * share / (95.0 * 6), rtol=1e-6)


# ------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("suffix", [".bag", ".db3", ".mcap"])
def test_bag_profiles_of_differing_length_are_padded(tmp_path, suffix):
    lengths = [8, 5, 11, 3]
    read_path = laser_bag(tmp_path / f"ragged{suffix}", [np.full(n, 2.5) for n in lengths])
    cap = read(read_path)
    assert cap.range_m.shape == (4, 11)
    real = np.arange(11)[None, :] < np.array(lengths)[:, None]
    assert_array_equal(cap.valid, real)
    assert np.all(np.isnan(cap.angle_rad[~real]))
    assert np.all(np.isfinite(cap.point_dt_s))
    assert_info_ok(read_path)


def test_native_arrays_of_differing_shape_are_refused(tmp_path):
    path = raw_npz(tmp_path / "shape.npz", intensity=np.zeros((P, B + 1), np.float32))
    assert_error(path, "intensity has shape")


def test_native_wrong_dtype_is_refused(tmp_path):
    path = raw_npz(tmp_path / "dtype.npz", range_m=np.full((P, B), "x"))
    assert_error(path, "could not convert")


# ------------------------------------------------------------------------------- empty


def test_native_without_profiles(tmp_path):
    empty = {
        name: np.zeros((0, B), dtype)
        for name, dtype in (
            ("angle_rad", float),
            ("range_m", float),
            ("intensity", np.float32),
            ("valid", bool),
            ("point_dt_s", np.float32),
        )
    }
    path = raw_npz(tmp_path / "empty.npz", profile_t_s=np.zeros(0), **empty)
    assert_error(path, "capture holds no profiles")


def test_native_without_valid_beams(tmp_path):
    path = raw_npz(tmp_path / "novalid.npz", valid=np.zeros((P, B), bool))
    with pytest.raises(InputFileError, match="hold no valid beams"):
        read(path)
    out = tmp_path / "out"
    assert_one_line_error(invoke("refine", path, "--out", out), path)
    assert not out.exists() or list(out.iterdir()) == []


def test_e57_without_points_or_valid_points(tmp_path):
    path = tmp_path / "nopoints.e57"
    write_raw_e57(
        path, [{"cartesianX": np.zeros(0), "cartesianY": np.zeros(0), "cartesianZ": np.zeros(0)}]
    )
    assert_error(path, "holds no points")
    state = np.full(P * B, 2)
    assert_error(raw_e57(tmp_path / "novalid.e57", state=state), "holds no valid points")


def test_bag_without_messages_or_valid_ranges(tmp_path):
    from rosbags.rosbag2 import Writer

    with Writer(tmp_path / "nomsg", version=9) as writer:
        writer.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ROS2)
    assert_error(tmp_path / "nomsg", "no LaserScan messages")
    path = laser_bag(tmp_path / "nan.bag", [np.full(5, np.nan)] * 3)
    assert_error(path, "no valid ranges at all")


def test_model_rejects_what_the_readers_refuse():
    cap = sample_capture(P, B)
    base = {
        n: np.array(getattr(cap, n))
        for n in ("profile_t_s", "angle_rad", "range_m", "intensity", "valid", "point_dt_s")
    }
    for name, edit in (
        ("profile_t_s", _set(0, math.inf)),
        ("range_m", _set((0, 0), -1.0)),
        ("point_dt_s", _set((0, 0), np.nan)),
    ):
        values = dict(base)
        values["valid"] = np.ones((P, B), bool) if name == "range_m" else base["valid"]
        values["range_m"] = (
            np.where(values["valid"], 1.0, np.nan) if name == "range_m" else base["range_m"]
        )
        values[name] = edit(values[name])
        with pytest.raises(DataError):
            Capture(**values)
