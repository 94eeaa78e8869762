"""Eq. 8 and the sensor trajectory, against analytic corridors with known planes."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from vilma_opt.config import ReconstructMode
from vilma_opt.estimate import estimate_theta
from vilma_opt.model import Capture, ThetaSeries, usable_beams
from vilma_opt.reconstruct import (
    Eq8Placement,
    place,
    place_beams,
    reconstruct,
    sensor_to_world,
    trajectory_from_theta,
)
from vilma_opt.testing.analytic import (
    Corridor,
    analytic_capture,
    constant_speed,
    pushed_motion,
    small_device,
)

CORRIDOR = Corridor()


def _plane_residuals(cloud, corridor: Corridor) -> np.ndarray:
    """Distance of each point to the nearest corridor plane (flat floor: world = floor frame).

    Eq. 8 puts the wheel's track at x = 0; the corridor's is at ``sensor_x_m``.
    """
    p = cloud.points_xyz + np.array([corridor.sensor_x_m, 0.0, 0.0])
    res = [np.abs(p @ n - c) for n, c, _ in corridor.planes()]
    return np.min(res, axis=0)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2)))


def test_true_theta_per_point_rebuilds_the_corridor_exactly():
    dev = small_device(beams=401)
    ac = analytic_capture(pushed_motion(), 3.0, device=dev)
    cloud = reconstruct(ac.capture, ac.truth(), dev, ReconstructMode.PER_POINT)
    assert len(cloud) == ac.capture.n_valid
    # truth sampled at 20 kHz and linearly interpolated: theta within ~1e-8 rad, points within 1e-7 m
    assert _plane_residuals(cloud, CORRIDOR).max() < 1e-6


def test_cloud_carries_time_intensity_and_grid_indices():
    dev = small_device(beams=201)
    ac = analytic_capture(constant_speed(1.0), 0.5, device=dev)
    cap = ac.capture
    cloud = reconstruct(cap, ac.truth(), dev, ReconstructMode.PAPER, chunk_profiles=7)
    rows, cols = cloud.profile_index, cloud.beam_index
    np.testing.assert_array_equal(cloud.t_s, cap.point_t_s()[rows, cols])
    np.testing.assert_array_equal(cloud.intensity, cap.intensity[rows, cols])
    whole = reconstruct(cap, ac.truth(), dev, ReconstructMode.PAPER, chunk_profiles=10_000)
    np.testing.assert_array_equal(cloud.points_xyz, whole.points_xyz)  # chunking changes nothing


def test_paper_mode_uses_one_theta_per_profile_at_its_zenith_instant():
    dev = small_device(beams=201)
    ac = analytic_capture(constant_speed(1.0), 0.5, device=dev)
    cap = ac.capture
    cloud = reconstruct(cap, ac.truth(), dev, ReconstructMode.PAPER)
    x, z = cap.points_sensor_xz()
    th = ac.truth_at(cap.zenith_t_s())
    p = 17
    sel = cloud.profile_index == p
    expected = sensor_to_world(x[p], z[p], np.full(x.shape[1], th[p]), dev)[cap.valid[p]]
    np.testing.assert_allclose(cloud.points_xyz[sel], expected, atol=1e-7)


@pytest.mark.parametrize(
    ("source", "turns_per_s", "noise_m", "ratio"),
    [("truth", 3.0, 0.0, 1e-5), ("estimate", 2.0, 0.0, 0.8), ("estimate", 2.0, 0.0005, 0.9)],
)
def test_per_point_beats_per_profile_when_rolling_fast(source, turns_per_s, noise_m, ratio):
    """Rolling fast, a profile's ends are 4.4 ms (0.055 rad at 2 turns/s) from its zenith instant.

    Error = RMS distance of each point from where the true theta puts the same beam (exact, see
    above). With the true theta the skew is all there is: per profile 3.9 cm at 3 turns/s, per
    point 0. With the paper's estimate its own error stays in both modes and per point removes
    the skew's share: measured per-point / per-profile 0.72 noise-free and 0.79-0.80 with
    0.5 mm noise (seeds 0-1); asserted below 0.8 and 0.9.
    """
    dev = small_device(beams=801)
    ac = analytic_capture(constant_speed(turns_per_s), 2.0, device=dev, noise_m=noise_m)
    truth_points = reconstruct(ac.capture, ac.truth(), dev, ReconstructMode.PER_POINT).points_xyz
    theta = ac.truth() if source == "truth" else estimate_theta(ac.capture, dev).theta

    def error(mode):
        cloud = reconstruct(ac.capture, theta, dev, mode)
        return _rms(np.linalg.norm(cloud.points_xyz - truth_points, axis=1))

    paper, per_point = error(ReconstructMode.PAPER), error(ReconstructMode.PER_POINT)
    assert paper > 0.02
    assert per_point < ratio * paper


def test_sloped_floor_is_rebuilt_flat_and_walls_lean():
    """The paper's Sec. 4 distortion: on a slope the cloud is floor-relative, world walls lean by it."""
    slope = 0.05
    corridor = Corridor(slope_rad=slope, end_wall_y_m=8.0)
    dev = small_device(beams=401)
    ac = analytic_capture(constant_speed(1.0), 3.0, device=dev, corridor=corridor)
    cloud = reconstruct(ac.capture, ac.truth(), dev, ReconstructMode.PER_POINT)
    end_wall = (
        np.abs(cloud.points_xyz @ np.array([0.0, math.cos(slope), -math.sin(slope)]) - 8.0) < 1e-6
    )
    assert end_wall.sum() > 500
    pts = cloud.points_xyz[end_wall]
    # in the rebuilt (floor) frame the world-vertical wall leans back by the slope
    dz, dy = np.ptp(pts[:, 2]), pts[np.argmax(pts[:, 2]), 1] - pts[np.argmin(pts[:, 2]), 1]
    assert math.atan2(dy, dz) == pytest.approx(slope, abs=1e-6)


def test_trajectory_is_the_cycloid_and_rotates_the_zenith():
    dev = small_device()
    theta = ThetaSeries(t_s=np.linspace(0, 2, 9), theta_rad=np.linspace(-1.0, 9.0, 9))
    traj = trajectory_from_theta(theta, dev)
    th = theta.theta_rad
    r0, off = dev.rolling_radius_m, dev.sensor_offset_m
    np.testing.assert_allclose(traj.positions_xyz[:, 1], r0 * th + off * np.sin(th))
    np.testing.assert_allclose(traj.positions_xyz[:, 2], r0 + off * np.cos(th))
    qx, qw = traj.quat_xyzw[:, 0], traj.quat_xyzw[:, 3]
    # R(q) applied to the sensor's zenith (0, 0, 1): for a rotation about x, (0, -2 qx qw, 1 - 2 qx^2)
    np.testing.assert_allclose(-2 * qx * qw, np.sin(th), atol=1e-12)
    np.testing.assert_allclose(1 - 2 * qx**2, np.cos(th), atol=1e-12)
    # and a sensor point through the pose equals Eq. 8
    z_sensor = 1.7
    world = sensor_to_world(np.zeros_like(th), np.full_like(th, z_sensor), th, dev)
    posed = traj.positions_xyz + z_sensor * np.stack(
        [np.zeros_like(th), -2 * qx * qw, 1 - 2 * qx**2], 1
    )
    np.testing.assert_allclose(world, posed, atol=1e-12)


def _tiny_capture() -> Capture:
    """Five profiles of four beams with hand-picked ranges, angles and times; two beams invalid
    (one of them a whole profile's worth in profile 2) so rows and columns must be tracked."""
    rng = np.random.default_rng(7)
    valid = np.ones((5, 4), bool)
    valid[1, 2] = False
    valid[2, :] = False
    return Capture(
        profile_t_s=np.array([0.0, 0.01, 0.02, 0.03, 0.04]),
        angle_rad=np.tile(np.array([-2.0, -0.5, 0.25, 1.5]), (5, 1)),
        range_m=rng.uniform(1.0, 5.0, (5, 4)),
        intensity=rng.uniform(0, 1, (5, 4)).astype(np.float32),
        valid=valid,
        point_dt_s=np.tile(np.array([0.0, 1e-3, 2e-3, 3e-3], np.float32), (5, 1)),
    )


def _recording_place(calls: list):
    """A PlaceFn that records its arguments and returns (x, z, row) as the 'world' point."""

    def place(x, z, t, rows):
        calls.append((x, z, t, rows))
        return np.stack([x, z, rows.astype(np.float64)], axis=1)

    return place


@pytest.mark.parametrize("chunk_profiles", [None, 3, 1])  # one chunk; two (3 + 2); five
def test_place_beams_feeds_every_valid_beam_with_its_time_and_row(chunk_profiles):
    """The one loop behind every placement: each valid beam once, in capture order, with sensor
    X = r sin a, Z = r cos a (exact same float ops), its own time t = profile time + dt, and its
    row of the capture (not of the chunk); progress is told each chunk's end. Exact equality:
    nothing here is approximated."""
    cap = _tiny_capture()
    calls, ticks = [], []
    cloud = place_beams(
        cap,
        _recording_place(calls),
        chunk_profiles=chunk_profiles,
        progress=lambda done, total: ticks.append((done, total)),
    )
    rows, cols = np.nonzero(cap.valid)
    r, a = cap.range_m[rows, cols], cap.angle_rad[rows, cols]
    assert len(cloud) == cap.n_valid == 15
    expected = np.stack([r * np.sin(a), r * np.cos(a), rows], axis=1)
    np.testing.assert_array_equal(cloud.points_xyz, expected)
    np.testing.assert_array_equal(cloud.t_s, cap.point_t_s()[rows, cols])
    np.testing.assert_array_equal(cloud.intensity, cap.intensity[rows, cols])
    np.testing.assert_array_equal(cloud.profile_index, rows)  # first_profile defaults to 0
    np.testing.assert_array_equal(cloud.beam_index, cols)
    ends = {None: [5], 3: [3, 5], 1: [1, 2, 3, 4, 5]}[chunk_profiles]
    assert ticks == [(e, 5) for e in ends]
    assert len(calls) == len(ends)
    shifted = place_beams(
        cap, _recording_place([]), first_profile=100, chunk_profiles=chunk_profiles
    )
    np.testing.assert_array_equal(shifted.profile_index, rows + 100)  # a chunk of a longer capture
    np.testing.assert_array_equal(shifted.points_xyz[:, 2], rows)  # the place fn sees chunk rows


@pytest.mark.parametrize("chunk_profiles", [None, 2])
def test_a_capture_without_valid_beams_gives_an_empty_cloud(chunk_profiles):
    cap = _tiny_capture()
    empty = replace(cap, valid=np.zeros_like(cap.valid))
    cloud = place_beams(empty, _recording_place([]), chunk_profiles=chunk_profiles)
    assert len(cloud) == 0 and cloud.points_xyz.shape == (0, 3)


def test_reconstruct_reports_progress_per_chunk_and_places_by_its_mode():
    """reconstruct passes its chunking and progress through (Eq. 8 per chunk: the points equal
    the whole capture's), and Eq8Placement's trajectory is Eq. 5's."""
    dev = small_device(beams=201)
    ac = analytic_capture(constant_speed(1.0), 0.5, device=dev)
    cap, truth = ac.capture, ac.truth()
    n = cap.n_profiles
    ticks = []
    cloud = reconstruct(
        cap,
        truth,
        dev,
        ReconstructMode.PER_POINT,
        chunk_profiles=20,
        progress=lambda done, total: ticks.append((done, total)),
    )
    assert ticks == [(min(e, n), n) for e in range(20, n + 20, 20)]
    placement = Eq8Placement(truth, dev, ReconstructMode.PER_POINT)
    whole = place(usable_beams(cap, dev), placement)
    np.testing.assert_array_equal(cloud.points_xyz, whole.points_xyz)
    expected = trajectory_from_theta(truth, dev)
    got = placement.trajectory()
    np.testing.assert_array_equal(got.positions_xyz, expected.positions_xyz)
    np.testing.assert_array_equal(got.quat_xyzw, expected.quat_xyzw)
    paper = reconstruct(cap, truth, dev)  # the default mode is the paper's, one theta per profile
    np.testing.assert_array_equal(
        paper.points_xyz, reconstruct(cap, truth, dev, ReconstructMode.PAPER).points_xyz
    )
    assert not np.array_equal(paper.points_xyz, cloud.points_xyz)


def test_quaternion_product_is_hamiltons():
    """``_quat_product`` composes rotations: R(q r) = R(q) R(r) (x, y, z, w order).

    The mount's own quaternions have zero components (a turn about x after a turn about z then
    y), which hide sign errors in half of the product's terms, so: the basis units exactly
    (i j = k, j k = i, k i = j, j i = -k, i i = -1) and random unit quaternions against scipy's
    rotation matrices within 1e-15 (a few float64 roundings of unit-size numbers).
    """
    from scipy.spatial.transform import Rotation

    from vilma_opt.reconstruct import _quat_product

    one, i, j, k = np.eye(4)[[3, 0, 1, 2]]
    left = np.stack([i, j, k, j, i, one])
    right = np.stack([j, k, i, i, i, k])
    expected = np.stack([k, i, j, -k, -one, k])
    np.testing.assert_array_equal(_quat_product(left, right), expected)
    np.testing.assert_array_equal(_quat_product(left, k), np.stack([-j, i, -one, i, -j, k]))
    rng = np.random.default_rng(3)
    q, r = (Rotation.random(50, random_state=rng).as_quat() for _ in range(2))
    qr = _quat_product(q, r)
    got, want = Rotation.from_quat(qr), Rotation.from_quat(q) * Rotation.from_quat(r)
    np.testing.assert_allclose(got.as_matrix(), want.as_matrix(), atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(qr, axis=1), 1.0, atol=1e-15)


@pytest.mark.parametrize(
    ("delta_deg", "psi_deg"),
    [(0.3, 0.0), (0.0, 0.3), (0.3, -0.4), (-2.0, 10.0)],  # 10 deg: the config's limit
)
def test_a_mounted_scanner_is_placed_by_the_docstrings_eq8_and_its_pose(delta_deg, psi_deg):
    """The mount (module docstring): a return at wheel angle a' = a + delta and range r has
    X = r sin a', Z = r cos a', Y' = X sin psi, and Eq. 8 becomes x = X cos psi,
    y = R0 th + (R0 - R1) sin th + sin th Z + cos th Y', z = R0 + (R0 - R1) cos th + cos th Z -
    sin th Y'. Written out here term by term, it must equal sensor_to_world within 1e-12 m
    (float64 roundings of metre-size terms), and the trajectory's pose applied to the file's
    own point r (sin a, 0, cos a) must land on the same point, with either part of the mount
    alone or both."""
    from scipy.spatial.transform import Rotation

    dev = small_device(zenith_offset_deg=delta_deg, scan_plane_tilt_deg=psi_deg)
    rng = np.random.default_rng(11)
    th = rng.uniform(-4.0, 20.0, 40)
    r, a = rng.uniform(0.3, 8.0, 40), rng.uniform(-2.6, 2.6, 40)
    delta, psi = math.radians(delta_deg), math.radians(psi_deg)
    x_s, z_s = r * np.sin(a + delta), r * np.cos(a + delta)
    y_w = x_s * math.sin(psi)
    r0, off = dev.rolling_radius_m, dev.sensor_offset_m
    expected = np.stack(
        [
            x_s * math.cos(psi),
            r0 * th + off * np.sin(th) + np.sin(th) * z_s + np.cos(th) * y_w,
            r0 + off * np.cos(th) + np.cos(th) * z_s - np.sin(th) * y_w,
        ],
        axis=1,
    )
    np.testing.assert_allclose(sensor_to_world(x_s, z_s, th, dev), expected, rtol=0, atol=1e-12)
    traj = trajectory_from_theta(ThetaSeries(t_s=np.arange(40.0), theta_rad=th), dev)
    local = np.stack([r * np.sin(a), np.zeros_like(r), r * np.cos(a)], axis=1)
    posed = traj.positions_xyz + Rotation.from_quat(traj.quat_xyzw).apply(local)
    np.testing.assert_allclose(posed, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("psi_deg", [0.0, 0.3])
def test_eq8_computes_in_float64_whatever_the_input_dtype(psi_deg):
    """float32 inputs (e.g. theta read from a float32 column) are converted, not computed in
    float32: the points equal those of the same values as float64 exactly (at theta ~ 100 rad a
    float32 R0 * theta would be off by ~1e-6 m; cos(psi) * X by ~1e-7 m)."""
    dev = small_device(scan_plane_tilt_deg=psi_deg)
    rng = np.random.default_rng(2)
    th = rng.uniform(90.0, 110.0, 30).astype(np.float32)
    x, z = (rng.uniform(-3, 3, 30).astype(np.float32) for _ in range(2))
    got = sensor_to_world(x, z, th, dev)
    assert got.dtype == np.float64
    want = sensor_to_world(x.astype(np.float64), z.astype(np.float64), th.astype(np.float64), dev)
    np.testing.assert_array_equal(got, want)


def test_place_numbers_a_chunks_profiles_from_first_profile():
    """A chunk of a longer capture (the streamed pipeline) carries its profiles' indices in the
    whole capture: profile_index = row + first_profile, the points those of the chunk alone."""
    dev = small_device(beams=101)
    ac = analytic_capture(constant_speed(1.0), 0.3, device=dev)
    chunk = usable_beams(ac.capture.select_profiles(slice(10, 20)), dev)
    placement = Eq8Placement(ac.truth(), dev, ReconstructMode.PER_POINT)
    alone, shifted = place(chunk, placement), place(chunk, placement, first_profile=10)
    rows = np.nonzero(chunk.valid)[0]
    np.testing.assert_array_equal(alone.profile_index, rows)
    np.testing.assert_array_equal(shifted.profile_index, rows + 10)
    np.testing.assert_array_equal(shifted.points_xyz, alone.points_xyz)


def test_eq8_broadcasts_its_inputs():
    """One theta for a whole profile, or one beam at many thetas: X, Z and theta broadcast
    against each other like numpy arrays (exactly the values of the fully expanded call)."""
    dev = small_device()
    x, z, th = np.array([0.5, -1.0, 2.0]), np.array([-0.2, 0.4, 1.5]), np.array([0.1, 2.0, 7.0])
    full = sensor_to_world(x, z, th, dev)
    inputs = (x, z, th)
    for j in range(3):  # input j keeps its shape (3,); the others are its first value
        args = [v if k == j else v[0] for k, v in enumerate(inputs)]
        expanded = [v if k == j else np.full(3, v[0]) for k, v in enumerate(inputs)]
        got = sensor_to_world(*args, dev)
        assert got.shape == (3, 3)
        np.testing.assert_array_equal(got, sensor_to_world(*expanded, dev))
    np.testing.assert_array_equal(sensor_to_world(x[0], z[0], th[0], dev), full[0])


def _numpy_per_point(capture, placement, **kwargs):
    """The reference: place_beams with the numpy Eq. 8 at each beam's theta (what place() ran
    before the compiled pass)."""
    return place_beams(capture, placement.place_fn(capture), **kwargs)


def _random_capture(rng, n_profiles: int, n_beams: int, *, t0: float = 0.0) -> Capture:
    angle = np.sort(rng.uniform(-2.6, 2.6, (n_profiles, n_beams)), axis=1)
    dt = np.sort(rng.uniform(0.0, 0.0105, (n_profiles, n_beams)), axis=1).astype(np.float32)
    return Capture(
        profile_t_s=t0 + np.arange(n_profiles) / 95.0,
        angle_rad=angle,
        range_m=rng.uniform(0.05, 40.0, (n_profiles, n_beams)),
        intensity=rng.uniform(0, 1, (n_profiles, n_beams)).astype(np.float32),
        valid=rng.random((n_profiles, n_beams)) < 0.7,
        point_dt_s=dt,
    )


@pytest.mark.parametrize("psi_deg", [0.0, 1.3])
@pytest.mark.parametrize("chunk_profiles", [None, 7])
def test_compiled_per_point_eq8_equals_numpys_float_for_float(psi_deg, chunk_profiles):
    """place() runs Eq. 8 per point as one compiled pass (vilma_opt._kernels.eq8_per_point);
    every field equals the numpy path's exactly: beams before theta's first and after its last
    sample (extrapolated), at its samples exactly, a theta of one or two samples, a tilted scan
    plane, chunks and first_profile."""
    rng = np.random.default_rng(int(psi_deg * 10) + (chunk_profiles or 0))
    dev = small_device(scan_plane_tilt_deg=psi_deg)
    cap = _random_capture(rng, 23, 37, t0=0.3)
    t = cap.point_t_s()
    inside = t[cap.valid][(t[cap.valid] > 0.35) & (t[cap.valid] < 0.5)]
    knots = np.sort(rng.choice(inside, 150, replace=False))  # beams exactly at samples
    knots = np.unique(np.concatenate([knots, np.linspace(0.35, 0.5, 30)]))
    thetas = [
        ThetaSeries(knots, np.cumsum(rng.uniform(0.0, 0.1, knots.size))),  # ends inside the capture
        ThetaSeries(knots[[3, 9]], np.array([0.2, 0.9])),
        ThetaSeries(knots[:1], np.array([0.4])),
        ThetaSeries(knots, np.full(knots.size, 1.0)),  # standing still
    ]
    for theta in thetas:
        placement = Eq8Placement(theta, dev, ReconstructMode.PER_POINT)
        got = place(cap, placement, first_profile=11, chunk_profiles=chunk_profiles)
        want = _numpy_per_point(cap, placement, first_profile=11, chunk_profiles=chunk_profiles)
        assert len(got) == cap.n_valid
        for field in ("points_xyz", "t_s", "intensity", "profile_index", "beam_index"):
            a, b = getattr(got, field), getattr(want, field)
            assert a.dtype == b.dtype and a.shape == b.shape, field
            np.testing.assert_array_equal(a, b, err_msg=field)
    outside = (t[cap.valid] < knots[0]).sum(), (t[cap.valid] > knots[-1]).sum()
    assert min(outside) > 0  # both extrapolations were exercised


def test_compiled_per_point_eq8_on_a_rolling_capture_and_an_empty_one():
    """The same on the analytic corridor (true theta at 20 kHz, the usable beams of a 2 s roll)
    and on a capture without a valid beam (an empty cloud of the right shapes)."""
    dev = small_device(beams=301)
    ac = analytic_capture(pushed_motion(), 2.0, device=dev)
    cap = usable_beams(ac.capture, dev)
    placement = Eq8Placement(ac.truth(), dev, ReconstructMode.PER_POINT)
    got, want = place(cap, placement), _numpy_per_point(cap, placement)
    np.testing.assert_array_equal(got.points_xyz, want.points_xyz)
    np.testing.assert_array_equal(got.t_s, want.t_s)
    empty = replace(cap, valid=np.zeros_like(cap.valid))
    cloud = place(empty, placement)
    assert len(cloud) == 0 and cloud.points_xyz.shape == (0, 3)
