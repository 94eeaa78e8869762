"""A scanner mounted off the wheel's axes (device.zenith_offset_deg delta, scan_plane_tilt_deg
psi): processed with its mount, a capture is as exact as a perfectly mounted one's.

The captures are traced here, from the simulator's convention (vilma_opt/simulate/sensor.py
``beam_rays``) and not from the pipeline's code: a beam reported at angle a points along
``(sin(a + delta) cos psi, sin(a + delta) sin psi, cos(a + delta))`` in the wheel's frame, which
``Rx(-theta)`` turns into the world, from the sensor at ``(0, R0 theta + (R0 - R1) sin theta,
R0 + (R0 - R1) cos theta)``; the scene is a flat floor z = 0, side walls x = +-1.5 m and a
ceiling at 2.5 m, every beam at its own time on the true theta(t).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vilma_opt.config import RefineConfig
from vilma_opt.estimate import estimate_theta
from vilma_opt.model import ZENITH_OFFSET_META, Capture, ThetaSeries, usable_beams
from vilma_opt.reconstruct import reconstruct, sensor_to_world, trajectory_from_theta
from vilma_opt.refine import collect_candidates, observe_options, refine_theta
from vilma_opt.refine.observe import CandidateStore, FloorCandidates, observe_all
from vilma_opt.testing.analytic import small_device

DELTA_DEG = PSI_DEG = 0.3
PERFECT = small_device(601)
MOUNTED = small_device(601, zenith_offset_deg=DELTA_DEG, scan_plane_tilt_deg=PSI_DEG)
WALL_X_M, CEILING_M = 1.5, 2.5
# theta(t) = w0 t + a t^2 / 2: 0.8 turn/s speeding up to 1.2 turn/s, 2 turns in 2 s
W0, ACCEL = 2 * math.pi * 0.8, 2 * math.pi * 0.2


def _theta(t_s: np.ndarray) -> np.ndarray:
    return W0 * t_s + 0.5 * ACCEL * t_s**2


def _rx(angle: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about x by ``angle`` (y towards z)."""
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(angle), np.zeros_like(angle)
    return np.stack(
        [
            np.stack([one, zero, zero], -1),
            np.stack([zero, c, -s], -1),
            np.stack([zero, s, c], -1),
        ],
        -2,
    )


def _mounted_capture(
    device, duration_s: float = 2.0
) -> tuple[Capture, np.ndarray, np.ndarray]:
    """The capture of ``device`` on the scene above, (P, B) true theta of every beam and (P, B)
    True where the return is the floor's."""
    rate, n = device.profile_rate_hz, device.beams_per_profile
    fov = math.radians(device.field_of_view_deg)
    angle = -fov / 2 + (np.arange(n) + 0.5) * fov / n
    dt = (np.arange(n) * (device.field_of_view_deg / 360) / (rate * n)).astype(np.float32)
    profile_t = np.arange(round(duration_s * rate)) / rate
    t = profile_t[:, None] + dt.astype(np.float64)[None, :]  # the times the pipeline reads
    theta = _theta(t)
    delta, psi = math.radians(device.zenith_offset_deg), math.radians(device.scan_plane_tilt_deg)
    body = np.stack(
        [
            np.sin(angle + delta) * math.cos(psi),
            np.sin(angle + delta) * math.sin(psi),
            np.cos(angle + delta),
        ],
        -1,
    )
    u = np.einsum("pbij,bj->pbi", _rx(-theta), body)
    r0, off = device.rolling_radius_m, device.sensor_offset_m
    origin = np.stack(
        [np.zeros_like(theta), r0 * theta + off * np.sin(theta), r0 + off * np.cos(theta)], -1
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        hits = [
            -origin[..., 2] / u[..., 2],  # floor
            (CEILING_M - origin[..., 2]) / u[..., 2],
            (WALL_X_M - origin[..., 0]) / u[..., 0],
            (-WALL_X_M - origin[..., 0]) / u[..., 0],
        ]
    hits = np.array([np.where(h > 0, h, np.inf) for h in hits])
    r = hits.min(axis=0)
    valid = np.isfinite(r) & (r >= device.min_range_m) & (r <= device.max_range_m)
    shape = r.shape
    capture = Capture(
        profile_t_s=profile_t,
        angle_rad=np.broadcast_to(angle, shape),
        range_m=np.where(valid, r, np.nan),
        intensity=np.full(shape, 0.5, np.float32),
        valid=valid,
        point_dt_s=np.broadcast_to(dt, shape),
        source="mounted scanner",
    )
    return capture, theta, valid & (hits.argmin(axis=0) == 0)


@pytest.fixture(scope="module")
def mounted():
    return _mounted_capture(MOUNTED)


def _beam_truth(capture: Capture, theta: np.ndarray) -> ThetaSeries:
    """theta at exactly every beam's instant (they increase through the capture), so that the
    reconstruction interpolates nothing."""
    t = capture.point_t_s().ravel()
    assert np.all(np.diff(t) > 0)
    return ThetaSeries(t_s=t, theta_rad=theta.ravel())


def test_reconstruct_with_the_mount_is_exact_and_without_it_misplaces_by_the_mount(mounted):
    capture, theta, floor = mounted
    truth = _beam_truth(capture, theta)
    cloud = reconstruct(capture, truth, MOUNTED, "per-point")
    p = np.full(capture.range_m.shape + (3,), np.nan)
    p[cloud.profile_index, cloud.beam_index] = cloud.points_xyz
    assert floor.sum() > 30_000
    np.testing.assert_allclose(p[floor][:, 2], 0.0, atol=1e-9)
    on_wall = np.abs(np.abs(p[..., 0]) - WALL_X_M) < 1e-6
    assert on_wall.sum() > 1000
    wall_or_floor_or_ceiling = (
        on_wall | (np.abs(p[..., 2]) < 1e-9) | (np.abs(p[..., 2] - CEILING_M) < 1e-9)
    )
    assert wall_or_floor_or_ceiling[capture.valid].all()  # psi's x = X cos(psi) included

    # The same capture taken for a perfectly mounted scanner: every floor return's height off
    # by exactly the difference of the two mounts' Eq. 8 (module docstring's convention).
    zero = reconstruct(capture, truth, PERFECT, "per-point")
    q = np.full_like(p, np.nan)
    q[zero.profile_index, zero.beam_index] = zero.points_xyz
    r, a = capture.range_m, capture.angle_rad
    d, psi = math.radians(DELTA_DEG), math.radians(PSI_DEG)
    expected = r * (np.cos(a) - np.cos(a + d)) * np.cos(theta) + r * np.sin(a + d) * math.sin(
        psi
    ) * np.sin(theta)
    np.testing.assert_allclose(q[floor][:, 2], expected[floor], atol=1e-9)
    assert np.nanmax(np.abs(q[floor][:, 2])) > 0.01  # centimetres at the grazing ends


def test_floor_line_slope_in_the_reported_frame(mounted):
    """On a flat floor, the reported (X, Z) of a profile half lie on
    Z = -R0 / cos(theta) - (R0 - R1) + X (delta + psi tan(theta)) to first order in the angles:
    the sign of the psi term for this codebase's theta (the zenith turning towards +y)."""
    capture, theta, floor = mounted
    r0, off = MOUNTED.rolling_radius_m, MOUNTED.sensor_offset_m
    d, psi = math.radians(DELTA_DEG), math.radians(PSI_DEG)
    x, z = capture.range_m * np.sin(capture.angle_rad), capture.range_m * np.cos(capture.angle_rad)
    predicted = -r0 / np.cos(theta) - off + x * (d + psi * np.tan(theta))
    near = floor & (np.abs(x) < 1.0) & (np.abs(np.cos(theta)) > 0.5)
    # second order: (delta^2 + ...) |X Z| / 2, a few 1e-5 m here
    np.testing.assert_allclose(z[near], predicted[near], atol=1e-4)
    no_psi = -r0 / np.cos(theta) - off + x * d
    assert np.max(np.abs(z[near] - no_psi[near])) > 1e-3  # the psi term is there and matters


def test_zenith_is_the_beam_along_the_wheels_zenith(mounted):
    capture, _, _ = mounted
    # 601 beams over 300 deg: beam 300 is the scanner's 0; turned by 0.3 deg, beam 299
    # (at -0.499 + 0.3 deg) is nearest the wheel's zenith
    seen = usable_beams(capture, MOUNTED)
    assert np.array_equal(seen.zenith_t_s(), capture.profile_t_s + capture.point_dt_s[0, 299])
    assert np.array_equal(capture.zenith_t_s(), capture.profile_t_s + capture.point_dt_s[0, 300])
    np.testing.assert_allclose(
        seen.angle_rad - capture.angle_rad, math.radians(DELTA_DEG), rtol=0, atol=1e-15
    )
    assert usable_beams(seen, MOUNTED).angle_rad is seen.angle_rad  # turned once, not twice
    assert seen.meta[ZENITH_OFFSET_META] == math.radians(DELTA_DEG)
    back = usable_beams(seen, PERFECT)  # another mount: the difference only
    np.testing.assert_allclose(back.angle_rad, capture.angle_rad, rtol=0, atol=1e-15)


def test_trajectory_pose_maps_the_reported_points_to_the_cloud(mounted):
    """T_world_sensor is the scanner's own frame: pose * r (sin a, 0, cos a), with the file's
    angle a, is the cloud's point."""
    capture, theta, _ = mounted
    k = np.arange(0, capture.n_profiles, 17)
    one = capture.select_profiles(k)  # poses at the instants of one beam per profile
    series = ThetaSeries(t_s=one.point_t_s()[:, 150], theta_rad=theta[k, 150])
    traj = trajectory_from_theta(series, MOUNTED)
    r, a = one.range_m[:, 150], one.angle_rad[:, 150]
    local = np.stack([r * np.sin(a), np.zeros_like(r), r * np.cos(a)], 1)
    by_pose = traj.positions_xyz + Rotation.from_quat(traj.quat_xyzw).apply(local)
    a_wheel = usable_beams(one, MOUNTED).angle_rad[:, 150]
    by_eq8 = sensor_to_world(r * np.sin(a_wheel), r * np.cos(a_wheel), series.theta_rad, MOUNTED)
    np.testing.assert_allclose(by_pose, by_eq8, atol=1e-12)
    x, z = by_pose[:, 0], by_pose[:, 2]
    off_scene = np.min(
        [np.abs(z), np.abs(z - CEILING_M), np.abs(np.abs(x) - WALL_X_M)], axis=0
    )
    assert np.all(off_scene < 1e-9)  # and it is the scene's
    flat = trajectory_from_theta(series, PERFECT)
    half = -0.5 * series.theta_rad
    assert np.array_equal(flat.quat_xyzw[:, 0], np.sin(half))  # a perfect mount: as before
    assert np.array_equal(flat.quat_xyzw[:, 3], np.cos(half))
    assert np.array_equal(flat.positions_xyz, traj.positions_xyz)


def _refined(capture: Capture, device) -> np.ndarray:
    est = estimate_theta(capture, device)
    res = refine_theta(capture, est.theta, device, RefineConfig(), start_upright=True)
    return res.theta.theta_rad - _theta(res.theta.t_s)


def test_refine_with_the_mount_recovers_theta_as_a_perfect_mount_does(mounted):
    capture, _, _ = mounted
    rms = {
        name: float(np.sqrt(np.mean(_refined(cap, device) ** 2)))
        for name, cap, device in (
            ("right", capture, MOUNTED),
            ("wrong", capture, PERFECT),  # the mount left out
            ("perfect", _mounted_capture(PERFECT)[0], PERFECT),  # a perfectly mounted scanner
        )
    }
    # noise-free: what the jerk prior leaves (1.2e-5 rad both); the mount left out: 8.6 mrad
    assert rms["right"] < 1e-4, rms
    assert rms["right"] < 1.05 * rms["perfect"], rms
    assert rms["wrong"] > 100 * rms["right"], rms


def test_a_perfect_mount_reads_no_sensor_x(mounted):
    """With psi = 0 the floor observations never read the candidates' X (the arrays are those of
    before the mount existed: benchmarks.identical checks the outputs bit for bit)."""
    capture, theta, _ = mounted
    assert usable_beams(capture, PERFECT) is capture  # nothing turned, nothing copied
    store = collect_candidates(capture, RefineConfig(), device=PERFECT)
    blind = CandidateStore()
    for part in store:
        fields = {k: getattr(part, k) for k in FloorCandidates.__dataclass_fields__}
        blind.add(FloorCandidates(**(fields | {"x_m": np.full_like(part.x_m, np.nan)})))
    guess = ThetaSeries(t_s=capture.zenith_t_s(), theta_rad=_theta(capture.zenith_t_s()))
    opt = observe_options(RefineConfig())
    a, b = observe_all(store, guess, PERFECT, opt), observe_all(blind, guess, PERFECT, opt)
    assert len(a) > 100
    for k in ("t_s", "a_m", "b_m", "sigma_m", "n_points", "profile", "spread_m"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    x, z, th = np.array([0.3, -1.2]), np.array([-0.9, 0.4]), np.array([0.1, 2.0])
    s, c = np.sin(th), np.cos(th)
    r0, off = PERFECT.rolling_radius_m, PERFECT.sensor_offset_m
    eq8 = np.stack([x, s * z + (r0 * th + off * s), c * z + (r0 + off * c)], 1)
    assert np.array_equal(sensor_to_world(x, z, th, PERFECT), eq8)


def test_the_pipeline_with_the_mount_is_as_exact_as_with_a_perfect_mount():
    """run_refine (the scan pass, the start, the refinement with recovery, the cloud): theta
    and the floor of the cloud, for the mounted scanner with and without its mount, and for a
    perfectly mounted one."""
    from vilma_opt.config import VilmaConfig
    from vilma_opt.run import run_refine

    def run(device, capture_device) -> tuple[float, float]:
        capture, _, floor = _mounted_capture(capture_device, 3.0)
        config = VilmaConfig(device=device.model_dump(), filter={"enabled": False})
        result = run_refine(capture, config)
        e = result.theta.theta_rad - _theta(result.theta.t_s)
        c = result.cloud
        z = c.points_xyz[floor[c.profile_index, c.beam_index], 2]
        return float(np.sqrt(np.mean(e**2))), float(np.percentile(np.abs(z), 95))

    right, wrong, perfect = run(MOUNTED, MOUNTED), run(PERFECT, MOUNTED), run(PERFECT, PERFECT)
    # theta RMS 2.5e-4 rad and the floor's p95 0.1 mm with the mount or a perfect one;
    # the mount left out: 9 mrad and 9 mm
    assert right[0] < 1.1 * perfect[0] and right[1] < 1.1 * perfect[1], (right, perfect)
    assert right[0] < 1e-3 and right[1] < 3e-4, right
    assert wrong[0] > 10 * right[0] and wrong[1] > 10 * right[1], (wrong, right)
