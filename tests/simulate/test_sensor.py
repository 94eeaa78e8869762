"""The scanner model: channel geometry of the paper, per-beam timing, errors and intensity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vilma_opt.simulate import beam_layout
from vilma_opt.testing.simulated import CLEAN, QUIET, STILL, STRAIGHT, carpark, config, run


def _channel_min(sim, half_width_deg: float, around_rad: float) -> float:
    a = sim.capture.angle_rad[0]
    sel = np.abs(np.angle(np.exp(1j * (a - around_rad)))) <= math.radians(half_width_deg)
    if around_rad == math.pi:  # the down channel: both sides of the dead angle
        sel = np.abs(a) >= math.radians(150.0 - half_width_deg)
    return float(np.nanmin(sim.capture.range_m[:, sel]))


def test_ptf_up_channel_floor_distance_is_r1():
    """theta = pi (perpendicular to the floor): the up channel's minimum range is R1 (1e-5 m)."""
    sim = run(*QUIET, *STILL, "simulate.motion.start_theta_deg=180", "simulate.duration_s=0.05")
    cfg = config()
    assert np.allclose(sim.theta_truth.theta_rad, math.pi)
    up = _channel_min(sim, cfg.device.up_channel_width_deg / 2, 0.0)
    assert up == pytest.approx(cfg.device.ptf_floor_distance_m, abs=1e-5)


def test_upright_down_channel_minimum_is_r2():
    """theta = 0: the down channel's minimum is R2 = (2 R0 - R1) / cos(30 deg) = 0.4277 m (1e-4 m).

    The config's upright_down_channel_distance_m = 0.42 is the paper's rounded figure: the
    geometry of its own device gives 0.4277 m (1.8 % more), which the simulator reproduces.
    """
    sim = run(*QUIET, *STILL, "simulate.motion.start_theta_deg=0", "simulate.duration_s=0.05")
    dev = config().device
    geometric = (2 * dev.rolling_radius_m - dev.ptf_floor_distance_m) / math.cos(math.radians(30.0))
    assert geometric == pytest.approx(0.4277, abs=1e-4)
    down = _channel_min(sim, dev.down_channel_width_deg, math.pi)
    assert down == pytest.approx(geometric, abs=1e-4)
    assert down == pytest.approx(dev.upright_down_channel_distance_m, rel=0.02)


def test_beam_layout_is_the_documented_model():
    """Angles -fov/2 + (i + 0.5) fov/n; times i (fov/360) / (rate n), the readers' model."""
    dev = config().device
    angle, dt = beam_layout(dev, 8534)
    fov = math.radians(dev.field_of_view_deg)
    assert angle[0] == pytest.approx(-fov / 2 + 0.5 * fov / 8534)
    assert angle[-1] == pytest.approx(fov / 2 - 0.5 * fov / 8534)
    assert dt[1] == pytest.approx((300 / 360) / (95 * 8534), rel=1e-6)
    assert dt[-1] == pytest.approx(8533 * (300 / 360) / (95 * 8534), rel=1e-6)


def test_per_beam_times_reproduce_the_intra_profile_rotation():
    """The wheel turns about 3 deg during one sweep; Eq. 8 with theta at each beam's own time
    (Capture.point_t_s) puts the floor at z = 0 (1e-4 m), theta at the zenith instant for the
    whole profile does not (millimetres to centimetres off)."""
    sim = run(*QUIET, *STRAIGHT, "simulate.duration_s=3.0", "device.beams_per_profile=2000")
    dev = config().device
    r0, r1 = dev.rolling_radius_m, dev.ptf_floor_distance_m
    cap = sim.capture
    rows = slice(150, 250)  # rolling at about 1 turn/s
    X, Z = (v[rows] for v in cap.points_sensor_xz())

    def floor_z(theta):
        return r0 + (r0 - r1) * np.cos(theta) + np.cos(theta) * Z  # Eq. 8

    theta_beam = sim.motion.state(cap.point_t_s()[rows].ravel()).theta_world_rad.reshape(X.shape)
    down = (np.cos(theta_beam) * Z < -0.3) & (np.abs(X) < 0.9) & np.isfinite(Z)  # floor hits
    assert down.sum() > 10_000
    np.testing.assert_allclose(floor_z(theta_beam)[down], 0.0, atol=1e-4)
    theta_zenith = np.broadcast_to(sim.theta_truth.theta_rad[rows, None], X.shape)
    assert np.max(np.abs(floor_z(theta_zenith)[down])) > 3e-3
    sweep = float(cap.point_dt_s[0, -1])
    turned = theta_beam[:, -1] - theta_beam[:, 0]
    rate = sim.motion.state(cap.profile_t_s[rows] + sweep / 2).rate_rad_s
    np.testing.assert_allclose(turned, rate * sweep, rtol=1e-3)
    assert np.all(np.degrees(turned) > 1.5)


def test_truth_points_lie_on_scene_surfaces_within_the_noise():
    """Truth-cloud points (measured range, true per-beam pose) lie on the mesh within the range
    noise: under 6 sigma everywhere (sigma includes the oblique footprint's spread, which
    lies along the beam, so off the surface it is smaller), RMS under sigma; only the
    flagged mixed pixels and spurious returns (short, long, rim) sit off the surfaces."""
    sim = run("simulate.duration_s=1.0", "device.beams_per_profile=600", scene=carpark())
    cfg = config().simulate.sensor
    cloud = sim.truth_cloud
    d = sim.scene.distance_to_surface_m(cloud.points_xyz)
    r = sim.capture.range_m[cloud.profile_index, cloud.beam_index]
    sigma = np.hypot(
        cfg.range_noise_m, 0.5e-3 * cfg.beam_divergence_mrad * r * 30.0
    )  # tan(88 deg) < 30
    mixed = sim.mixed_pixel[cloud.profile_index, cloud.beam_index]
    spurious = sim.spurious_return[cloud.profile_index, cloud.beam_index]
    assert mixed.sum() > 0 and spurious.sum() > 0 and not np.any(mixed & spurious)
    clean = ~mixed & ~spurious
    assert np.all(d[clean] < 6 * sigma[clean])
    assert np.sqrt(np.mean(d[clean] ** 2)) < cfg.range_noise_m
    assert np.median(d[mixed]) > 5 * cfg.range_noise_m
    assert np.median(d[spurious]) > 5 * cfg.range_noise_m


def test_oblique_returns_are_noisier_along_the_beam():
    """Range noise grows with the footprint's depth spread: floor returns far to the side
    (grazing) scatter more along the beam than those below the wheel."""
    quiet = run(*QUIET, "simulate.duration_s=1.0", "device.beams_per_profile=800", scene=carpark())
    noisy = run(
        *CLEAN,
        "simulate.duration_s=1.0",
        "device.beams_per_profile=800",
        "simulate.sensor.mixed_pixel_probability=0",
        "simulate.sensor.dropout_probability=0",
        scene=carpark(),
    )
    both = quiet.capture.valid & noisy.capture.valid
    err = (noisy.capture.range_m - quiet.capture.range_m)[both]
    r = quiet.capture.range_m[both]
    near, far = err[r < 1.0], err[(r > 6.0) & (r < 12.0)]
    assert np.std(near) == pytest.approx(config().simulate.sensor.range_noise_m, rel=0.1)
    assert np.std(far) > 1.5 * np.std(near)


def test_dropouts_at_grazing_incidence_and_range_limits():
    """Grazing returns and returns beyond the device's max range are invalid."""
    base = run(*QUIET, "simulate.duration_s=0.5", "device.beams_per_profile=1000", scene=carpark())
    grazing = run(
        *QUIET,
        "simulate.duration_s=0.5",
        "device.beams_per_profile=1000",
        "simulate.sensor.max_incidence_deg=60",
        scene=carpark(),
    )
    assert grazing.capture.invalid_fraction > base.capture.invalid_fraction + 0.05
    short = run(
        *QUIET,
        "simulate.duration_s=0.5",
        "device.beams_per_profile=1000",
        "device.max_range_m=5",
        scene=carpark(),
    )
    assert np.nanmax(short.capture.range_m) <= 5.0
    assert short.capture.invalid_fraction > base.capture.invalid_fraction
    noisy = run(
        "simulate.duration_s=0.5",
        "device.beams_per_profile=1000",
        "simulate.sensor.dropout_probability=0.2",
        scene=carpark(),
    )
    assert noisy.capture.invalid_fraction > base.capture.invalid_fraction + 0.15


def test_intensity_follows_reflectivity():
    """White floor paint returns more than the concrete around it (same incidence)."""
    sim = run(*QUIET, "simulate.duration_s=4.0", "device.beams_per_profile=1500", scene=carpark())
    c = sim.truth_cloud
    floor = np.abs(c.points_xyz[:, 2]) < 0.1
    near = floor & (np.hypot(c.points_xyz[:, 0] - 3.1, 0) < 0.03)  # the aisle line at x = 3.1
    off = floor & (np.abs(c.points_xyz[:, 0] - 2.6) < 0.1)
    assert near.sum() > 20 and off.sum() > 20
    assert np.median(c.intensity[near]) > 1.8 * np.median(c.intensity[off])
    assert np.all((c.intensity >= 0) & (c.intensity <= 1))
