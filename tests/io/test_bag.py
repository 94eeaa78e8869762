"""ROS1/ROS2 LaserScan bags: round trips, the reading conventions, and every error message.

Test bags are written with rosbags' own writers, the way another tool would, so the reader is
checked against the documented conventions rather than against our own writer.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2

from vilma_opt.config import DeviceConfig, InputConfig
from vilma_opt.errors import InputFileError, OutputError
from vilma_opt.io.bag import read_bag_capture, write_bag_capture
from vilma_opt.model import Capture
from vilma_opt.testing.bag_messages import ROS1, ROS2, SCAN, scan

from ..hypothesis_profiles import examples

DEVICE = DeviceConfig()
OPTIONS = InputConfig()

# Laser x to the zenith Z, laser y to -X: laser angles grow toward -X, so beam angle = -phi.
TOWARD_MINUS_X = ((0.0, -1.0, 0.0), (0.0, 0.0, -1.0), (1.0, 0.0, 0.0))
# Laser x points down (-Z), laser y to X: beam angle = pi - phi.
LASER_X_DOWN = ((0.0, 1.0, 0.0), (0.0, 0.0, -1.0), (-1.0, 0.0, 0.0))
# Laser plane is the sensor's X-Y plane: not a valid mounting.
FLAT = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def make_capture(n_profiles=6, n_beams=40, *, t0_s=100.0, seed=0) -> Capture:
    rng = np.random.default_rng(seed)
    angles = np.linspace(-2.5, 2.5, n_beams)
    valid = rng.random((n_profiles, n_beams)) > 0.2
    return Capture(
        profile_t_s=t0_s + np.arange(n_profiles) / 95.0 + rng.uniform(0, 1e-4, n_profiles),
        angle_rad=np.broadcast_to(angles, (n_profiles, n_beams)),
        range_m=np.where(valid, rng.uniform(0.3, 50.0, (n_profiles, n_beams)), np.nan),
        intensity=rng.uniform(0, 1000, (n_profiles, n_beams)).astype(np.float32),
        valid=valid,
        point_dt_s=np.broadcast_to(np.arange(n_beams) * 2.3e-5, (n_profiles, n_beams)),
        source="test",
    )


def write_bag(path: Path, messages: list[tuple[str, object]]) -> Path:
    """Write (topic, message) pairs in list order with rosbags' writers: ROS1 for .bag."""
    ros1 = path.suffix == ".bag"
    store = ROS1 if ros1 else ROS2
    writer = Writer1(path) if ros1 else Writer2(path, version=9)
    with writer:
        connections = {}
        for k, (topic, msg) in enumerate(messages):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=store)
            data = (store.serialize_ros1 if ros1 else store.serialize_cdr)(msg, msg.__msgtype__)
            writer.write(connections[topic], 1_000_000_000 + k, data)  # keeps list order
    return path


def scans(store, n_messages, n_rays=20, **fields) -> list[tuple[str, object]]:
    rng = np.random.default_rng(1)
    return [
        ("/scan", scan(store, 5_000_000_000 + k * 10_000_000, rng.uniform(1, 10, n_rays), **fields))
        for k in range(n_messages)
    ]


def read(path, device=DEVICE, **options) -> Capture:
    return read_bag_capture(path, device, InputConfig(**options))


def assert_same_capture(out: Capture, cap: Capture, *, angle_atol=2e-6):
    assert out.range_m.shape == cap.range_m.shape
    assert_array_equal(out.valid, cap.valid)
    v = cap.valid
    assert_array_equal(out.range_m[v], cap.range_m[v].astype(np.float32))
    assert_allclose(wrap(out.angle_rad[v] - cap.angle_rad[v]), 0, atol=angle_atol)
    assert_allclose(out.absolute_profile_t_s(), cap.absolute_profile_t_s(), rtol=0, atol=1e-9)
    assert out.profile_t_s[0] == 0.0  # relative inside (vilma_opt.model, Time)
    assert_allclose(out.point_dt_s, cap.point_dt_s, rtol=0, atol=1e-9)
    assert_array_equal(out.intensity, cap.intensity)


# --- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["cap.bag", "cap", "cap.db3", "cap.mcap"])
def test_round_trip_preserves_values(tmp_path, name):
    cap = make_capture()
    write_bag_capture(tmp_path / name, cap)
    stored = tmp_path / name if name.endswith(".bag") else tmp_path / "cap"
    out = read(stored)
    assert_same_capture(out, cap)
    assert out.source == str(stored)
    assert out.meta["topic"] == "/scan" and out.meta["frame_id"] == "laser"
    assert sorted(p.name for p in tmp_path.iterdir()) == [stored.name]  # no staging left behind


@pytest.mark.parametrize("storage", ["db3", "mcap"])
def test_storage_file_is_read_through_its_folder(tmp_path, storage):
    cap = make_capture()
    write_bag_capture(tmp_path / f"cap.{storage}", cap)
    assert_same_capture(read(tmp_path / "cap" / f"cap.{storage}"), cap)


def test_bare_db3_without_metadata_is_read_on_its_own(tmp_path):
    cap = make_capture()
    write_bag_capture(tmp_path / "cap", cap)
    bare = tmp_path / "bare.db3"
    shutil.move(tmp_path / "cap" / "cap.db3", bare)
    assert_same_capture(read(bare), cap)


@pytest.mark.parametrize("rotation", [TOWARD_MINUS_X, LASER_X_DOWN])
def test_round_trip_with_a_mounting_rotation(tmp_path, rotation):
    cap = make_capture()
    write_bag_capture(tmp_path / "cap.bag", cap, rotation=rotation)
    assert_same_capture(read(tmp_path / "cap.bag", laser_to_sensor_rotation=rotation), cap)


def test_writer_default_mounting_stores_beam_angles_as_laser_angles(tmp_path):
    cap = make_capture()
    write_bag_capture(tmp_path / "cap.bag", cap, topic="/lidar", frame_id="vilma")
    with AnyReader([tmp_path / "cap.bag"]) as reader:
        (conn,) = reader.connections
        msgs = [reader.deserialize(raw, conn.msgtype) for conn, _, raw in reader.messages()]
    assert conn.topic == "/lidar" and conn.msgtype == SCAN and len(msgs) == cap.n_profiles
    first = msgs[0]
    assert first.header.frame_id == "vilma"
    assert first.angle_min == pytest.approx(-2.5, abs=1e-6)
    assert first.angle_increment == pytest.approx(5.0 / 39, rel=1e-6)
    assert first.time_increment == pytest.approx(2.3e-5, rel=1e-6)
    assert_array_equal(np.isnan(first.ranges), ~cap.valid[0])  # invalid beams are NaN (REP 117)
    assert_array_equal(first.intensities, cap.intensity[0])


@settings(
    max_examples=examples(15), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    n_profiles=st.integers(1, 5),
    n_beams=st.integers(2, 30),
    seed=st.integers(0, 1000),
    rotation=st.sampled_from([None, TOWARD_MINUS_X, LASER_X_DOWN]),
    suffix=st.sampled_from([".bag", ""]),
)
def test_round_trip_property(n_profiles, n_beams, seed, rotation, suffix):
    cap = make_capture(n_profiles, n_beams, seed=seed)
    if np.count_nonzero(cap.valid.any(axis=0)) < 2:
        return  # a LaserScan's angle increment needs valid beams in two columns
    options = {} if rotation is None else {"laser_to_sensor_rotation": rotation}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"cap{suffix}"
        write_bag_capture(path, cap, rotation=rotation)
        assert_same_capture(read(path, **options), cap, angle_atol=2e-6)


@pytest.mark.parametrize("valid_columns", [[0, 1, 3], [0, 3], [1, 3]])
def test_round_trip_across_missing_columns_wider_than_pi(tmp_path, valid_columns):
    # 4 beams 1.67 rad apart: a missing column makes a 3.3 rad change between known ones, which
    # np.unwrap took for a wrap (found by the randomized hypothesis profile).
    cap = make_capture(2, 4)
    valid = np.zeros((2, 4), bool)
    valid[:, valid_columns] = True
    cap = dataclasses.replace(cap, valid=valid, range_m=np.where(valid, 5.0, np.nan))
    write_bag_capture(tmp_path / "cap.bag", cap)
    assert_same_capture(read(tmp_path / "cap.bag"), cap)


# --- reading conventions, on bags written by rosbags directly -------------------------------


@pytest.mark.parametrize(
    "rotation, beam_angle",
    [
        (TOWARD_MINUS_X, lambda phi: -phi),
        (LASER_X_DOWN, lambda phi: wrap(math.pi - phi)),
    ],
)
def test_mounting_rotation_gives_beam_angles(tmp_path, rotation, beam_angle):
    bag = write_bag(tmp_path / "r.bag", scans(ROS1, 3, angle_min=-1.2, angle_increment=0.1))
    phi = np.float32(-1.2) + np.arange(20) * np.float64(np.float32(0.1))
    out = read(bag, laser_to_sensor_rotation=rotation)
    assert_allclose(out.angle_rad, np.broadcast_to(beam_angle(phi), (3, 20)), atol=1e-9)
    assert_allclose(read(bag).angle_rad[0], phi, atol=1e-12)  # default: beam angle = phi


def test_stamps_and_time_increment(tmp_path):
    msgs = [
        (
            "/scan",
            scan(ROS2, 1_700_000_000_123_456_789 + k * 10_526_316, np.ones(5), time_increment=2e-5),
        )
        for k in range(3)
    ]
    out = read(write_bag(tmp_path / "t", msgs))
    # Epoch stamps: the first kept exactly as the origin, the others relative to it, to the ns
    # (as float64 seconds since 1970 they would keep only 0.24 us).
    assert out.time_origin_ns == 1_700_000_000_123_456_789
    assert_array_equal(out.profile_t_s, np.arange(3) * 10_526_316 / 1e9)
    assert_allclose(out.point_dt_s[1], np.arange(5) * np.float32(2e-5), rtol=1e-6)


def test_zero_time_increment_falls_back_to_scan_time(tmp_path):
    bag = write_bag(
        tmp_path / "s.bag",
        scans(ROS1, 2, n_rays=50, time_increment=0.0, scan_time=0.02, angle_increment=-0.01),
    )
    step = float(np.float32(0.02)) * float(np.float32(0.01)) / (2 * math.pi)
    assert_allclose(read(bag).point_dt_s, np.broadcast_to(np.arange(50) * step, (2, 50)), rtol=1e-6)


def test_zero_time_increment_and_scan_time_fall_back_to_device_model(tmp_path):
    msgs = scans(ROS1, 2, n_rays=50, time_increment=0.0, scan_time=0.0)
    msgs.append(("/scan", scan(ROS1, 9_000_000_000, np.ones(40), time_increment=0.0)))
    device = DeviceConfig(profile_rate_hz=50.0, field_of_view_deg=270.0)
    out = read(write_bag(tmp_path / "d.bag", msgs), device)
    assert_allclose(out.point_dt_s[0], np.arange(50) * 0.75 / (50.0 * 50), rtol=1e-6)
    assert_allclose(out.point_dt_s[2, :40], np.arange(40) * 0.75 / (50.0 * 40), rtol=1e-6)


def test_invalid_ranges(tmp_path):
    ranges = [np.nan, np.inf, -np.inf, 0.02, 60.0, 0.07, 1.0, 45.0, 0.05, 0.0]
    # nan, +inf, -inf; below range_min; above the device's max; valid; valid; above the device's
    # max; on range_min (inclusive); zero.
    expected = [False, False, False, False, False, True, True, False, True, False]
    msg = scan(ROS1, 10**9, ranges, range_min=0.05, range_max=np.inf)
    msg2 = scan(ROS1, 2 * 10**9, ranges, range_min=0.0, range_max=50.0)
    device = DeviceConfig(min_range_m=0.01, max_range_m=40.0)
    device_min = DeviceConfig(min_range_m=0.1, max_range_m=40.0)
    bag = write_bag(tmp_path / "v.bag", [("/scan", msg), ("/scan", msg2)])
    out = read(bag, device)
    assert_array_equal(out.valid[0], expected)
    assert_array_equal(
        out.valid[1], [False, False, False, True, False, True, True, False, True, False]
    )
    assert_array_equal(read(bag, device_min).valid[1], [False] * 6 + [True] + [False] * 3)


def test_messages_of_differing_length_are_padded(tmp_path):
    msgs = [
        (
            "/scan",
            scan(
                ROS2,
                (k + 1) * 10**9,
                np.full(n, 2.0),
                angle_min=-0.5 + 0.1 * k,
                intensities=np.arange(n),
            ),
        )
        for k, n in enumerate([4, 6, 3])
    ]
    out = read(write_bag(tmp_path / "p", msgs))
    assert out.range_m.shape == (3, 6)
    real = np.arange(6)[None, :] < np.array([4, 6, 3])[:, None]
    assert_array_equal(out.valid, real)
    assert np.all(np.isnan(out.angle_rad[~real])) and np.all(np.isnan(out.intensity[~real]))
    phi1 = np.float32(-0.4) + np.arange(6) * np.float64(np.float32(0.01))
    assert_allclose(out.angle_rad[1], phi1, atol=1e-9)
    assert_array_equal(out.intensity[2, :3], [0, 1, 2])
    assert np.all(np.isfinite(out.point_dt_s)) and np.all(out.point_dt_s >= 0)


def test_topic_selection(tmp_path):
    a = [("/scan_a", scan(ROS1, (k + 1) * 10**9, np.full(5, 1.0))) for k in range(2)]
    b = [("/scan_b", scan(ROS1, (k + 1) * 10**9 + 5, np.full(7, 3.0))) for k in range(3)]
    other = [("/chatter", ROS1.types["std_msgs/msg/String"](data="hi"))]
    bag = write_bag(tmp_path / "two.bag", [x for pair in zip(a, b) for x in pair] + b[2:] + other)
    with pytest.raises(InputFileError) as err:
        read(bag)
    assert str(bag) in str(err.value)
    assert "several LaserScan topics (/scan_a, /scan_b)" in str(err.value)
    assert "input.bag_topic" in str(err.value)
    out = read(bag, bag_topic="/scan_b")
    assert out.range_m.shape == (3, 7) and np.all(out.range_m == 3.0)
    assert out.meta["topic"] == "/scan_b"
    with pytest.raises(
        InputFileError, match="'/chatter' .*not found; LaserScan topics present: /scan_a, /scan_b"
    ):
        read(bag, bag_topic="/chatter")
    only = write_bag(tmp_path / "one.bag", a + other)
    assert read(only).meta["topic"] == "/scan_a"


# --- error messages -------------------------------------------------------------------------


def assert_input_error(path, phrase, **options):
    with pytest.raises(InputFileError) as err:
        read(path, **options)
    message = str(err.value)
    assert str(path) in message and phrase in message, message
    assert "\n" not in message
    return message


def test_missing_file(tmp_path):
    assert_input_error(tmp_path / "nope.bag", "file not found")


def test_folder_without_metadata(tmp_path):
    (tmp_path / "empty").mkdir()
    assert_input_error(tmp_path / "empty", "no metadata.yaml")


def test_truncated_ros1_bag(tmp_path):
    bag = tmp_path / "cap.bag"
    write_bag_capture(bag, make_capture(n_profiles=50, n_beams=200))
    data = bag.read_bytes()
    bag.write_bytes(data[: len(data) // 2])
    assert_input_error(bag, "corrupt or truncated")


def test_truncated_ros2_storage(tmp_path):
    write_bag_capture(tmp_path / "cap", make_capture(n_profiles=50, n_beams=200))
    db = tmp_path / "cap" / "cap.db3"
    db.write_bytes(db.read_bytes()[:3000])
    assert_input_error(tmp_path / "cap", "corrupt or truncated")


def test_garbage_bag(tmp_path):
    bag = tmp_path / "junk.bag"
    bag.write_bytes(b"not a bag at all" * 100)
    assert_input_error(bag, "corrupt or truncated")


def test_bag_without_laserscan(tmp_path):
    string = ROS1.types["std_msgs/msg/String"]
    bag = write_bag(tmp_path / "s.bag", [("/chatter", string(data="hello"))])
    assert_input_error(
        bag, "no sensor_msgs/LaserScan messages; the bag holds /chatter (std_msgs/msg/String)"
    )


def test_all_ranges_nan(tmp_path):
    bag = write_bag(tmp_path / "n.bag", scans(ROS1, 3, range_min=np.nan))
    bag2 = write_bag(tmp_path / "n2", [("/scan", scan(ROS2, 10**9, np.full(5, np.nan)))])
    assert_input_error(bag, "no valid ranges at all in 3 messages on /scan")
    assert_input_error(bag2, "no valid ranges at all")


@pytest.mark.parametrize("stamps", [[3, 5, 4], [3, 5, 5]])
def test_out_of_order_stamps(tmp_path, stamps):
    msgs = [("/scan", scan(ROS1, s * 10**9 + 7, np.ones(4))) for s in stamps]
    message = assert_input_error(write_bag(tmp_path / "o.bag", msgs), "not in time order")
    assert f"message 2 (counting from 0) has header stamp {stamps[2]}.000000007 s" in message
    assert "message 1 has 5.000000007 s" in message


def test_bad_mounting(tmp_path):
    bag = write_bag(tmp_path / "m.bag", scans(ROS1, 2))
    assert_input_error(bag, "does not put the scan plane on X-Z", laser_to_sensor_rotation=FLAT)


def test_laserscan_topic_without_messages(tmp_path):
    with Writer2(tmp_path / "e", version=9) as writer:
        writer.add_connection("/scan", SCAN, typestore=ROS2)
    assert_input_error(tmp_path / "e", "no LaserScan messages on topic /scan")


def test_garbage_bare_storage_file(tmp_path):
    bare = tmp_path / "junk.db3"
    bare.write_bytes(b"x" * 1000)
    assert_input_error(bare, "read as a bare storage file: no metadata.yaml beside it")


def test_negative_time_increment(tmp_path):
    bag = write_bag(tmp_path / "neg.bag", scans(ROS1, 2, time_increment=-1e-5))
    assert_input_error(bag, "message 0 has time_increment")


# --- writer errors and atomicity ------------------------------------------------------------


def test_writer_refuses_unequal_angles(tmp_path):
    cap = make_capture()
    angles = np.array(cap.angle_rad)
    angles[2, 7] += 1e-5
    ranges, valid = np.array(cap.range_m), np.array(cap.valid)
    ranges[2, 7], valid[2, 7] = 5.0, True
    bent = Capture(cap.profile_t_s, angles, ranges, cap.intensity, valid, cap.point_dt_s)
    with pytest.raises(OutputError, match="beam angles are not equally spaced .profile 2, beam 7"):
        write_bag_capture(tmp_path / "x.bag", bent)
    assert not any(tmp_path.iterdir())


def test_writer_accepts_angles_within_tolerance(tmp_path):
    cap = make_capture()
    angles = np.array(cap.angle_rad)
    angles[cap.valid] += np.random.default_rng(3).uniform(-3e-7, 3e-7, cap.n_valid)
    jittered = Capture(
        cap.profile_t_s, angles, cap.range_m, cap.intensity, cap.valid, cap.point_dt_s
    )
    write_bag_capture(tmp_path / "x.bag", jittered)
    assert_allclose(read(tmp_path / "x.bag").angle_rad, cap.angle_rad, atol=1e-6)


def test_writer_refuses_unequal_beam_times(tmp_path):
    cap = make_capture()
    dt = np.array(cap.point_dt_s)
    dt[1, 5] += 1e-4
    bent = Capture(cap.profile_t_s, cap.angle_rad, cap.range_m, cap.intensity, cap.valid, dt)
    with pytest.raises(OutputError, match="beam times are not equally spaced in profile 1"):
        write_bag_capture(tmp_path / "x", bent)


def test_writer_does_not_overwrite_a_bag_folder(tmp_path):
    write_bag_capture(tmp_path / "cap", make_capture())
    with pytest.raises(OutputError, match="exists already"):
        write_bag_capture(tmp_path / "cap", make_capture())


@pytest.mark.parametrize("name", ["cap.bag", "cap", "cap.mcap"])
def test_failed_write_leaves_nothing(tmp_path, monkeypatch, name):
    import rosbags.rosbag1
    import rosbags.rosbag2

    calls = []

    def fail_on_third(self, connection, timestamp, data):
        calls.append(timestamp)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return original(self, connection, timestamp, data)

    cls = rosbags.rosbag1.Writer if name.endswith(".bag") else rosbags.rosbag2.Writer
    original = cls.write
    monkeypatch.setattr(cls, "write", fail_on_third)
    with pytest.raises(OutputError, match="cannot write the bag .OSError"):
        write_bag_capture(tmp_path / name, make_capture())
    assert list(tmp_path.iterdir()) == []


# --- speed ----------------------------------------------------------------------------------


def test_read_speed_3000_scans_of_1000_beams(tmp_path):
    n_profiles, n_beams = 3000, 1000
    cap = make_capture(n_profiles, n_beams)
    write_bag_capture(tmp_path / "big.bag", cap)
    start = time.perf_counter()
    out = read(tmp_path / "big.bag")
    rate = n_profiles / (time.perf_counter() - start)
    print(f"\nread {rate:.0f} LaserScan messages/s ({n_beams} beams each)")
    assert out.range_m.shape == (n_profiles, n_beams)
    assert_array_equal(out.valid, cap.valid)
    assert rate > 500  # measured ~9000/s; only catches a pathological slowdown
