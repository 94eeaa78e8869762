"""Property tests: every writer + reader round trip keeps values within the format's precision,
garbage never escapes as anything but InputFileError, and the geometry keeps its invariants."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from vilma_opt import io
from vilma_opt.config import DeviceConfig, OutputConfig
from vilma_opt.errors import DataError, InputFileError, OutputError
from vilma_opt.estimate import tilt_from_distance
from vilma_opt.io.pcd import PCD_FLOAT32_TOLERANCE_M
from vilma_opt.model import Capture, Cloud, ThetaSeries, Trajectory
from vilma_opt.reconstruct import sensor_to_world

from ..hypothesis_profiles import examples
from .corpus import FORMATS, read_format

FAST = settings(
    max_examples=examples(25), suppress_health_check=[HealthCheck.too_slow], deadline=None
)


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


@st.composite
def captures(draw, equal_steps: bool = False):
    """Random valid captures; ``equal_steps``: what a LaserScan can hold (equal angle and time
    steps, every column with a valid beam, times >= 0)."""
    n_p = draw(st.integers(1, 8))
    n_b = draw(st.integers(2, 12))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    t0 = (
        draw(st.floats(0.0, 2e9, allow_nan=False))
        if equal_steps
        else draw(st.floats(-1e6, 2e9, allow_nan=False))
    )
    period = draw(st.floats(1e-3, 1.0))
    span = draw(st.floats(0.1, 2 * math.pi - 0.1))
    angles = -span / 2 + np.arange(n_b) * span / (n_b - 1)
    # a LaserScan's time_increment 0 means "unknown" (the reader then models it), and its
    # ranges outside the device's [min_range_m, max_range_m] are invalid: stay inside both
    step = draw(st.floats(1e-7, 1e-4) if equal_steps else st.floats(0.0, 1e-4))
    dt = np.broadcast_to(np.arange(n_b) * step, (n_p, n_b)).astype(np.float32)
    valid = rng.random((n_p, n_b)) > 0.3
    valid[0] = True  # every column has a valid beam (the LaserScan writer needs the angles)
    low, high = (0.1, 120.0) if equal_steps else (0.01, 500.0)
    ranges = np.where(valid, rng.uniform(low, high, (n_p, n_b)), np.nan)
    intensity = rng.uniform(0, 5000, (n_p, n_b)).astype(np.float32)
    if not equal_steps:  # beams anywhere within the profile period, the first at its start
        angles = angles + rng.normal(0, 1e-3, n_b)
        dt = np.sort(rng.uniform(0, 0.9 * period, (n_p, n_b)), axis=1)
        dt[:, 0] = 0.0
        dt = dt.astype(np.float32)
        intensity[rng.random((n_p, n_b)) < 0.1] = np.nan
    times = t0 + np.arange(n_p) * period
    if equal_steps:  # profiles must stay apart at nanosecond stamps
        times = np.round(times * 1e6) / 1e6
    return Capture(
        profile_t_s=times,
        angle_rad=np.broadcast_to(angles, (n_p, n_b)),
        range_m=ranges,
        intensity=intensity,
        valid=valid,
        point_dt_s=dt,
        source="hypothesis",
    )


@st.composite
def clouds(draw):
    n = draw(st.integers(1, 200))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = draw(st.sampled_from([1.0, 100.0, 5000.0]))
    return Cloud(
        points_xyz=rng.uniform(-scale, scale, (n, 3)),
        t_s=draw(st.floats(0, 2e9)) + np.sort(rng.uniform(0, 100, n)),
        intensity=rng.uniform(0, 1, n).astype(np.float32),
        profile_index=rng.integers(-1, 10**6, n),
        beam_index=rng.integers(-1, 10**4, n).astype(np.int32),
    )


def _tmp() -> Path:
    return Path(tempfile.mkdtemp(prefix="vilma-prop-"))


# ------------------------------------------------------------------------------- round trips


@FAST
@given(captures())
def test_native_and_e57_capture_round_trip_exact(cap):
    folder = _tmp()
    for name in ("c.npz", "c.e57"):
        back = (
            io.read_capture(folder / name) if io.write_capture(folder / name, cap) is None else None
        )
        assert_array_equal(back.valid, cap.valid)
        v = cap.valid
        assert_allclose(back.range_m[v], cap.range_m[v], rtol=1e-15)
        assert_allclose(_wrap(back.angle_rad[v] - cap.angle_rad[v]), 0, atol=1e-12)
        # Readers put the first profile at t = 0 and keep the rest as the capture's origin
        # (times relative inside, absolute in the files): npz keeps both exactly, E57's float64
        # timeStamp the absolute time to a microsecond.
        if name == "c.npz":
            rel = cap.relative()
            assert_array_equal(back.profile_t_s, rel.profile_t_s)
            assert back.time_origin_ns == rel.time_origin_ns
        else:
            assert_allclose(
                back.absolute_profile_t_s(), cap.absolute_profile_t_s(), rtol=0, atol=1e-6
            )
        assert_allclose(back.point_dt_s, cap.point_dt_s, rtol=0, atol=1e-6)
        assert_array_equal(back.intensity, cap.intensity)


@FAST
@given(captures(equal_steps=True), st.sampled_from(["c.bag", "c.db3", "c.mcap"]))
def test_bag_capture_round_trip_within_float32(cap, name):
    folder = _tmp()
    io.write_capture(folder / name, cap)
    path = folder / name if name.endswith(".bag") else folder / "c"
    back = io.read_capture(path)
    assert_array_equal(back.valid, cap.valid)
    v = cap.valid
    assert_array_equal(back.range_m[v], cap.range_m[v].astype(np.float32))  # ranges are float32
    assert_allclose(_wrap(back.angle_rad[v] - cap.angle_rad[v]), 0, atol=2e-6)
    rel = cap.relative()  # readers: first profile at t = 0, the stamp of it is the origin
    assert abs(back.time_origin_ns - rel.time_origin_ns) <= 1  # integer-ns stamps
    assert_allclose(
        back.profile_t_s, rel.profile_t_s, rtol=0, atol=2e-9 + 1e-15 * abs(cap.profile_t_s).max()
    )
    assert_allclose(back.point_dt_s, cap.point_dt_s, rtol=0, atol=1e-7)


@FAST
@given(clouds(), st.sampled_from([".las", ".laz", ".ply", ".pcd", ".e57"]))
def test_cloud_round_trip_within_precision(cloud, suffix):
    path = _tmp() / f"c{suffix}"
    float32_error = np.abs(cloud.points_xyz.astype(np.float32) - cloud.points_xyz).max()
    if suffix == ".pcd" and float32_error > PCD_FLOAT32_TOLERANCE_M:
        with pytest.raises(OutputError, match="pcd_xyz_type"):  # float32 would round it
            io.write_cloud(path, cloud)
        return
    io.write_cloud(path, cloud)
    back = io.read_cloud(path)
    assert len(back) == len(cloud)
    if suffix in (".las", ".laz"):  # coordinates on a 0.1 mm grid, the rest exact
        atol = OutputConfig().las_scale_m / 2 * (1 + 1e-6) + 1e-9 * np.abs(cloud.points_xyz).max()
        assert_allclose(back.points_xyz, cloud.points_xyz, rtol=0, atol=atol)
    elif suffix == ".pcd":  # x y z as float32, the PCL convention
        assert_array_equal(back.points_xyz, cloud.points_xyz.astype(np.float32))
    else:
        assert_array_equal(back.points_xyz, cloud.points_xyz)
    if suffix in (".las", ".laz"):
        # Unix times are stored as adjusted standard GPS time (a shift by the GPS epoch, the
        # leap seconds and 1e9 s): exact from 2004 on (t >= 2**30 s), else within 2 ulp.
        assert_allclose(back.t_s, cloud.t_s, rtol=0, atol=2 * np.spacing(np.abs(cloud.t_s).max()))
    else:
        assert_array_equal(back.t_s, cloud.t_s)
    assert_array_equal(back.intensity, cloud.intensity)
    assert_array_equal(back.profile_index, cloud.profile_index)
    assert_array_equal(back.beam_index, cloud.beam_index)


@FAST
@given(st.integers(1, 60), st.floats(0, 2e9), st.integers(0, 2**32 - 1))
def test_text_round_trips_within_their_decimals(n, t0, seed):
    rng = np.random.default_rng(seed)
    t = t0 + np.cumsum(rng.uniform(1e-3, 1.0, n))
    theta = ThetaSeries(t_s=t, theta_rad=np.cumsum(rng.uniform(0, 0.2, n)) - 5.0)
    q = rng.normal(size=(n, 4))
    traj = Trajectory(
        t_s=t,
        positions_xyz=rng.uniform(-100, 100, (n, 3)),
        quat_xyzw=q / np.linalg.norm(q, axis=1, keepdims=True),
    )
    folder = _tmp()
    io.write_theta(folder / "t.csv", theta)
    io.write_trajectory(folder / "t.tum", traj)
    back, tback = io.read_theta(folder / "t.csv"), io.read_trajectory(folder / "t.tum")
    assert_allclose(back.t_s, t, rtol=0, atol=5e-10 + 1e-16 * t.max())  # %.9f
    # %.12f: half a unit of the last decimal, plus the few ulps of printing and parsing a double
    assert_allclose(
        back.theta_rad, theta.theta_rad, rtol=0, atol=5e-13 + 1e-15 * np.abs(theta.theta_rad).max()
    )
    assert_allclose(tback.t_s, t, rtol=0, atol=5e-10 + 1e-16 * t.max())
    assert_allclose(tback.positions_xyz, traj.positions_xyz, rtol=0, atol=5e-10 + 1e-15 * 100)
    # 9 decimals per component, renormalised on reading: the same rotation (q or -q)
    dots = np.abs(np.sum(tback.quat_xyzw * traj.quat_xyzw, axis=1))
    assert np.all(dots > 1 - 1e-8)


# ------------------------------------------------------------------------------- garbage


_PREFIXES: dict[str, bytes] = {}


def _prefix(fmt: str) -> bytes:
    """The first bytes of a valid file of ``fmt``: garbage behind a real magic number."""
    if fmt not in _PREFIXES:
        from .corpus import write_sample

        folder = _tmp()
        sample = write_sample(fmt, folder)
        _PREFIXES[fmt] = (folder / sample.mutable[0]).read_bytes()[:600]
    return _PREFIXES[fmt]


@settings(
    max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    st.sampled_from([f for f in FORMATS if f not in ("db3", "mcap")]),
    st.integers(0, 600),
    st.binary(max_size=3000),
)
def test_garbage_bytes_raise_only_input_file_error(fmt, keep, noise):
    suffix = {"e57": ".e57", "e57-cloud": ".e57", "tum": ".tum", "theta": ".csv"}.get(
        fmt, f".{fmt}"
    )
    path = _tmp() / f"garbage{suffix}"
    path.write_bytes(_prefix(fmt)[:keep] + noise)
    try:
        value = read_format(fmt, path)
    except InputFileError as exc:
        assert str(path) in str(exc)
    else:
        assert value is not None  # a valid object: the model checked itself


@settings(max_examples=examples(30), deadline=None)
@given(st.sampled_from([".db3", ".mcap"]), st.binary(max_size=4000))
def test_garbage_bare_ros2_storage_raises_only_input_file_error(suffix, noise):
    path = _tmp() / f"junk{suffix}"
    path.write_bytes(noise)
    with pytest.raises(InputFileError) as excinfo:
        io.read_capture(path)
    assert str(path) in str(excinfo.value)


# ------------------------------------------------------------------------------- geometry


DEVICE = DeviceConfig()


@settings(max_examples=examples(200), deadline=None)
@given(st.floats(0.0, math.pi / 2 - 1e-3), st.floats(0.05, 0.24), st.floats(0.2, 2.0))
def test_tilt_from_distance_inverts_the_floor_distance(tilt, r_i, r0):
    """Eq. 6: a channel at distance R_i from the floor, tilted by ``tilt``, sees the floor at
    d = R0 / cos(tilt) - R0 + R_i; the tilt comes back."""
    d = r0 / math.cos(tilt) - r0 + r_i
    back = float(tilt_from_distance(np.array([d]), r0, r_i)[0])
    assert back == pytest.approx(tilt, abs=1e-6 + 1e-9 / max(math.sin(tilt), 1e-9))


def _floor_hit(theta, beam, r0, r1, psi):
    """Where a beam meets the floor z = 0, ray-cast from the wheel's pose (independent of Eq. 8).

    The wheel (radius r0) rolls without slipping along +y on z = 0, so after turning theta its
    centre is at (0, r0 theta, r0) (the cycloid, Eq. 5) and every point fixed to it is turned by
    theta about x, the top moving forwards. The scanner sits r0 - r1 above the centre when
    theta = 0 (its beams then reach the floor straight down at r0 + (r0 - r1)); a beam of angle
    ``beam`` from its zenith, in a scan plane turned by ``psi`` about the zenith, leaves along
    (sin(beam) cos(psi), sin(beam) sin(psi), cos(beam)) in the wheel's frame. Returns the
    scanner-frame (X, Z) of the return and its world point, or None when the beam misses the
    floor.
    """
    c, s = math.cos(theta), math.sin(theta)
    turn = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])  # (0, 0, 1) -> (0, s, c)
    scanner = np.array([0.0, r0 * theta, r0]) + turn @ np.array([0.0, 0.0, r0 - r1])
    ray = turn @ np.array(
        [math.sin(beam) * math.cos(psi), math.sin(beam) * math.sin(psi), math.cos(beam)]
    )
    if ray[2] > -1e-2:  # parallel to the floor or pointing away from it
        return None
    distance = -scanner[2] / ray[2]
    return (distance * math.sin(beam), distance * math.cos(beam)), scanner + distance * ray


@settings(max_examples=examples(200), deadline=None)
@given(
    st.floats(-1e4, 1e4),
    st.floats(-math.pi, math.pi),
    st.floats(0.4, 1.5),
    st.floats(0.02, 0.06),
    st.sampled_from([0.0, 0.5, -2.0]),
)
def test_eq8_puts_a_beam_where_it_meets_the_floor(theta, beam, per_turn, r1, psi_deg):
    """Eq. 8 maps a return to the point where its beam, ray-cast from the rolling wheel's pose
    (written out in :func:`_floor_hit`, not from Eq. 8), meets the floor. Tolerance: both sides
    round to a few ulps of the largest length in the sum (y = r0 theta up to ~2.4 km, the ray up
    to ~40 m for a beam grazing the floor); 1e-14 of it is ~50 ulps (2e-16 measured)."""
    device = DeviceConfig(
        distance_per_turn_m=per_turn, ptf_floor_distance_m=r1, scan_plane_tilt_deg=psi_deg
    )
    hit = _floor_hit(theta, beam, per_turn / (2 * math.pi), r1, math.radians(psi_deg))
    assume(hit is not None)
    (x, z), want = hit
    world = sensor_to_world(np.array([x]), np.array([z]), np.array([theta]), device)[0]
    scale_m = 1.0 + np.abs(want).max() + math.hypot(x, z)
    assert_allclose(world, want, rtol=0, atol=1e-14 * scale_m)


@settings(max_examples=examples(60), deadline=None)
@given(
    st.integers(2, 20),
    st.integers(0, 19),
    st.sampled_from([np.nan, np.inf, -np.inf]),
    st.sampled_from(["profile_t_s", "point_dt_s"]),
)
def test_capture_rejects_non_finite_times(n, k, bad, name):
    k = k % n
    values = dict(
        profile_t_s=np.arange(n, dtype=float),
        angle_rad=np.zeros((n, 3)),
        range_m=np.ones((n, 3)),
        intensity=np.zeros((n, 3), np.float32),
        valid=np.ones((n, 3), bool),
        point_dt_s=np.zeros((n, 3), np.float32),
    )
    values[name] = np.array(values[name])
    values[name][(k,) if name == "profile_t_s" else (k, 1)] = bad
    with pytest.raises(DataError):
        Capture(**values)


@settings(max_examples=examples(60), deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=30))
def test_theta_series_accepts_only_strictly_increasing_times(times):
    t = np.array(times)
    ok = bool(np.all(np.diff(t) > 0))
    try:
        ThetaSeries(t_s=t, theta_rad=np.zeros_like(t))
    except DataError:
        assert not ok
    else:
        assert ok
