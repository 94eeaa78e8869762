"""``simulate.device_error``: the simulated wheel differs from the config by chosen amounts.

Geometry straight from the simulated returns on the hallway's flat floor. In the reported
sensor frame, ``(X, Z) = r (sin a, cos a)``, a flat floor seen at world theta ``th`` by a scanner
mounted at ``delta`` (zenith offset) and ``psi`` (scan plane tilt) is the line

    Z cos(delta) - X sin(delta) = -h / cos(th) + sin(psi) tan(th) (X cos(delta) + Z sin(delta)),

``h = R0 + (R0 - R1) cos(th)`` the scanner's height (the beam's physical direction is
``(sin(a + delta) cos(psi), sin(a + delta) sin(psi), cos(a + delta))``, the sensor's Y turns to
``(0, cos th, -sin th)`` in the world). To first order: intercept ``-R0 / cos(th) - (R0 - R1)``
(``-(2 R0 - R1)`` at 0, ``+R1`` at pi) and slope ``tan(delta) + sin(psi) tan(th)``.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from vilma_opt.cli.main import app
from vilma_opt.config.simulate import SimDeviceErrorConfig, true_device
from vilma_opt.errors import ConfigError
from vilma_opt.simulate.sensor import Mount
from vilma_opt.testing.simulated import CLEAN, QUIET, STILL, STRAIGHT, carpark, config, run

RADII = (
    "simulate.device_error.rolling_radius_mm=2",
    "simulate.device_error.ptf_floor_distance_mm=-3",
)
BEAMS = "device.beams_per_profile=600"
# Noise-free returns: float32 rays of a few decimetres leave the floor by well under 1e-5 m.
EXACT_M = 1e-5


def _still(theta_deg: float, *sets: str, quiet: bool = True):
    """The wheel standing at ``theta_deg`` for 0.05 s (5 profiles)."""
    return run(
        *(QUIET if quiet else ()),
        *STILL,
        f"simulate.motion.start_theta_deg={theta_deg}",
        "simulate.duration_s=0.05",
        BEAMS,
        *sets,
    )


def _floor_beams(sim, within_m: float = 1e-3) -> np.ndarray:
    """(P, B) bool: valid beams whose true point lies on the floor (z = 0), under the wheel
    (|X| < 0.9 m: clear of the walls' skirting boards), not mixed or spurious."""
    c = sim.truth_cloud
    on = np.zeros(sim.capture.range_m.shape, bool)
    on[c.profile_index, c.beam_index] = np.abs(c.points_xyz[:, 2]) < within_m
    X, _ = sim.capture.points_sensor_xz()
    return on & (np.abs(np.nan_to_num(X, nan=9.0)) < 0.9) & ~sim.mixed_pixel & ~sim.spurious_return


def _floor_line(sim) -> tuple[float, float, int]:
    """(slope, intercept, points) of the floor line in the reported (X, Z) of all profiles."""
    X, Z = sim.capture.points_sensor_xz()
    floor = _floor_beams(sim, within_m=0.05)
    slope, intercept = np.polyfit(X[floor], Z[floor], 1)
    return float(slope), float(intercept), int(floor.sum())


def test_radius_errors_move_the_floor_and_the_rolling():
    """R0 + 2 mm, R1 - 3 mm: floor returns sit at -R0/cos(th) - (R0 - R1) of the true device
    (-(2 R0 - R1) near th = 0, +R1 near pi; 1e-5 m), 7 mm and 3 mm from the config's; the
    centre advances the true R0 per radian of truth theta (1e-9 m/rad)."""
    sim = run(*QUIET, *STRAIGHT, "simulate.duration_s=3.0", "device.beams_per_profile=300", *RADII)
    nominal = config().device
    truth = sim.true_device
    r0, r1 = truth.rolling_radius_m, truth.ptf_floor_distance_m
    assert r0 - nominal.rolling_radius_m == pytest.approx(0.002, abs=1e-12)
    assert r1 - nominal.ptf_floor_distance_m == pytest.approx(-0.003, abs=1e-12)
    cap = sim.capture
    X, Z = cap.points_sensor_xz()
    theta = sim.motion.state(cap.point_t_s().ravel()).theta_world_rad.reshape(X.shape)
    floor = _floor_beams(sim)
    for centre, at_centre in ((0.0, -(2 * r0 - r1)), (math.pi, r1)):
        near = floor & (np.abs(np.angle(np.exp(1j * (theta - centre)))) < math.radians(1.0))
        assert near.sum() > 50
        np.testing.assert_allclose(Z[near], -r0 / np.cos(theta[near]) - (r0 - r1), atol=EXACT_M)
        assert np.median(Z[near]) == pytest.approx(at_centre, abs=1e-4)  # cos(1 deg) = 0.99985
        config_z = -(2 * nominal.rolling_radius_m - nominal.ptf_floor_distance_m)
        config_z = config_z if centre == 0.0 else nominal.ptf_floor_distance_m
        assert abs(np.median(Z[near]) - config_z) > 2.5e-3
    # Eq. 5: sensor = centre + (R0 - R1) zenith, the centre at height R0 moving R0 per radian.
    traj, th = sim.trajectory, sim.theta_truth_full.theta_rad
    assert th[-1] - th[0] > 3 * math.pi  # over one and a half turns
    centre = traj.positions_xyz - (r0 - r1) * np.column_stack(
        [np.zeros_like(th), np.sin(th), np.cos(th)]
    )
    advance, start = np.polyfit(th, centre[:, 1], 1)
    assert advance == pytest.approx(r0, abs=1e-9)
    np.testing.assert_allclose(centre[:, 1], start + r0 * th, atol=1e-9)
    np.testing.assert_allclose(centre[:, 2], r0, atol=1e-9)
    assert sim.distance_rolled_m == pytest.approx(r0 * (th[-1] - th[0]), rel=1e-3)


@pytest.mark.parametrize("theta_deg", [0.0, 180.0])
def test_zenith_offset_tilts_the_floor_line_by_itself(theta_deg):
    """delta = 0.3 deg: at th = 0 and pi the floor's slope in the reported (X, Z) is tan(delta)
    (1e-6 on noise-free returns; 0 without the error) and its intercept h / cos(delta)."""
    delta = math.radians(0.3)
    sim = _still(theta_deg, "simulate.device_error.zenith_offset_deg=0.3")
    slope, intercept, n = _floor_line(sim)
    assert n > 300
    assert slope == pytest.approx(math.tan(delta), abs=1e-6)
    dev = config().device
    r0, r1 = dev.rolling_radius_m, dev.ptf_floor_distance_m
    plain = -(2 * r0 - r1) if theta_deg == 0.0 else r1
    assert intercept == pytest.approx(plain / math.cos(delta), abs=EXACT_M)
    assert abs(_floor_line(_still(theta_deg))[0]) < 1e-6


def test_zenith_offset_is_measurable_through_the_range_noise():
    """With the scanner's range noise (2 mm) the fitted floor slope at th = 0 is tan(0.3 deg)
    within 5 standard errors of a line fit, sigma / (sqrt(N) std(X)) with sigma = 2 mm."""
    sim = run(
        *CLEAN,
        *STILL,
        "simulate.duration_s=0.5",
        BEAMS,
        "simulate.device_error.zenith_offset_deg=0.3",
    )
    X, Z = sim.capture.points_sensor_xz()
    floor = _floor_beams(sim, within_m=0.05)
    x = X[floor]
    slope, _ = np.polyfit(x, Z[floor], 1)
    standard_error = config().simulate.sensor.range_noise_m / (math.sqrt(x.size) * np.std(x))
    assert standard_error < 1e-4  # so the test tells 0.3 deg (slope 5.2e-3) from none
    assert slope == pytest.approx(math.tan(math.radians(0.3)), abs=5 * standard_error)


@pytest.mark.parametrize("theta_deg", [30.0, 45.0, 150.0, 330.0])
def test_scan_plane_tilt_turns_the_floor_line_with_theta(theta_deg):
    """psi = 0.3 deg: the floor's slope in the reported (X, Z) is +sin(psi) tan(th) (1e-6; the
    sign of this code's theta: the zenith tilts towards +y as theta grows), its intercept
    unchanged (-h / cos th): at 30 deg 3.0e-3, at 150 deg -3.0e-3."""
    psi = math.radians(0.3)
    sim = _still(theta_deg, "simulate.device_error.scan_plane_tilt_deg=0.3")
    th = float(sim.theta_truth.theta_rad[0])
    assert th == pytest.approx(math.radians(theta_deg), abs=1e-9)
    slope, intercept, n = _floor_line(sim)
    assert n > 300
    assert slope == pytest.approx(math.sin(psi) * math.tan(th), abs=1e-6)
    assert abs(slope) > 2.5e-3
    r0 = sim.true_device.rolling_radius_m
    r1 = sim.true_device.ptf_floor_distance_m
    assert intercept == pytest.approx(-r0 / math.cos(th) - (r0 - r1), abs=EXACT_M)


TINY = ("simulate.duration_s=1.0", "device.beams_per_profile=300")
ARRAYS = ("range_m", "intensity", "valid", "angle_rad", "point_dt_s")


def _same_simulation(a, b) -> None:
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a.capture, name), getattr(b.capture, name))
    np.testing.assert_array_equal(a.truth_cloud.points_xyz, b.truth_cloud.points_xyz)
    np.testing.assert_array_equal(a.trajectory.positions_xyz, b.trajectory.positions_xyz)
    np.testing.assert_array_equal(a.tls_reference.points_xyz, b.tls_reference.points_xyz)
    np.testing.assert_array_equal(a.mixed_pixel, b.mixed_pixel)
    np.testing.assert_array_equal(a.spurious_return, b.spurious_return)


def test_zero_errors_simulate_the_configured_device_exactly():
    """All errors 0 (the default): the traced device is the config itself, and a run with
    the errors spelled out as 0 is bit for bit the default run (imperfections on)."""
    cfg = config(*TINY)
    assert cfg.simulate.device_error == SimDeviceErrorConfig()
    assert true_device(cfg.device, cfg.simulate.device_error) == cfg.device
    a = run(*TINY, scene=carpark())
    zero = [f"simulate.device_error.{k}=0" for k in SimDeviceErrorConfig.model_fields]
    b = run(*TINY, *zero, scene=carpark())
    _same_simulation(a, b)
    assert a.true_device == cfg.device
    assert Mount.of(a.true_device) == Mount()


def test_truth_is_the_config_plus_the_error():
    """A device error traces exactly what a config of the true device traces (bit for bit,
    imperfections on); the capture's metadata names the configured R0 and R1, not the truth."""
    nominal = config().device
    errors = (
        *RADII,
        "simulate.device_error.zenith_offset_deg=0.2",
        "simulate.device_error.scan_plane_tilt_deg=-0.4",
    )
    mounted = ("device.zenith_offset_deg=0.1", "device.scan_plane_tilt_deg=0.1")
    with_error = run(*TINY, *mounted, *errors, scene=carpark())
    truth = with_error.true_device
    assert truth.zenith_offset_deg == pytest.approx(0.3)
    assert truth.scan_plane_tilt_deg == pytest.approx(-0.3)
    as_config = run(
        *TINY,
        f"device.distance_per_turn_m={truth.distance_per_turn_m!r}",
        f"device.ptf_floor_distance_m={truth.ptf_floor_distance_m!r}",
        f"device.zenith_offset_deg={truth.zenith_offset_deg!r}",
        f"device.scan_plane_tilt_deg={truth.scan_plane_tilt_deg!r}",
        scene=carpark(),
    )
    assert as_config.true_device == truth
    _same_simulation(with_error, as_config)
    assert with_error.capture.meta["rolling_radius_m"] == nominal.rolling_radius_m
    assert with_error.capture.meta["ptf_floor_distance_m"] == nominal.ptf_floor_distance_m
    np.testing.assert_array_equal(
        with_error.capture.angle_rad, run(*TINY, scene=carpark()).capture.angle_rad
    )


@pytest.mark.parametrize(
    ("override", "says"),
    [
        ("simulate.device_error.rolling_radius_mm=500", "rolling_radius_mm = 500.0 mm is beyond"),
        ("simulate.device_error.ptf_floor_distance_mm=-25", "ptf_floor_distance_mm = -25.0 mm"),
        ("simulate.device_error.zenith_offset_deg=6", "zenith_offset_deg = 6.0 deg is beyond"),
        ("simulate.device_error.scan_plane_tilt_deg=-90", "scan_plane_tilt_deg = -90.0 deg"),
        ("simulate.device_error.rolling_radius_m=0.002", "unknown key"),
    ],
)
def test_implausible_errors_are_refused_naming_the_option(override, says):
    with pytest.raises(ConfigError, match=f"simulate.device_error.*{says}"):
        config(override)


def test_an_impossible_true_device_is_refused():
    """Config and error each plausible, their sum not: a mount 12 deg off."""
    cfg = config("device.zenith_offset_deg=8", "simulate.device_error.zenith_offset_deg=4")
    with pytest.raises(ConfigError, match=r"simulate.device_error: .*zenith_offset_deg.*10 deg"):
        true_device(cfg.device, cfg.simulate.device_error)


def test_simulate_command_records_the_true_device(tmp_path):
    """``--set simulate.device_error.X=...``: simulation.json holds the true device, the written
    config.toml the configured device and the error."""
    out = tmp_path / "sim"
    result = CliRunner().invoke(
        app,
        [
            "simulate",
            "--out",
            str(out),
            "--scene",
            "hallway",
            "--duration",
            "0.3",
            "--beams",
            "120",
            "--set",
            "simulate.tls.stations=1",
            "--set",
            "simulate.tls.angular_step_deg=5",
            "--set",
            "simulate.device_error.rolling_radius_mm=2",
            "--set",
            "simulate.device_error.scan_plane_tilt_deg=0.3",
        ],
    )
    assert result.exit_code == 0, result.output
    report = json.loads((out / "simulation.json").read_text())
    nominal = config().device
    true = report["true_device"]
    assert true["rolling_radius_m"] == pytest.approx(nominal.rolling_radius_m + 0.002, abs=1e-12)
    assert true["ptf_floor_distance_m"] == nominal.ptf_floor_distance_m
    assert true["scan_plane_tilt_deg"] == pytest.approx(0.3)
    assert true["zenith_offset_deg"] == 0.0
    assert report["rolling_radius_m"] == nominal.rolling_radius_m
    written = (out / "config.toml").read_text()
    assert "rolling_radius_mm = 2.0" in written
    assert "distance_per_turn_m = 1.572" in written


def _exact_floor_line(theta: float, h: float, delta: float, psi: float) -> tuple[float, float]:
    """(slope, intercept) of the floor in the reported (X, Z): the module docstring's line
    solved for Z."""
    ct, st = math.cos(theta), math.sin(theta)
    cd, sd, sp = math.cos(delta), math.sin(delta), math.sin(psi)
    denominator = ct * cd - st * sp * sd
    return (ct * sd + st * sp * cd) / denominator, -h / denominator


def _height(device, theta: float) -> float:
    return device.rolling_radius_m + device.sensor_offset_m * math.cos(theta)


ALL_ERRORS = {
    "rolling_radius_mm": 2.0,
    "ptf_floor_distance_mm": -3.0,
    "zenith_offset_deg": 0.3,
    "scan_plane_tilt_deg": 0.3,
}
ALL_ANGLES_RAD = (math.radians(0.3), math.radians(0.3))


def test_all_errors_at_once_give_the_exact_floor_line():
    """Every error at once, th = 30 deg: the floor line is the exact one of the true device
    (slope 1e-6, intercept 1e-5 m), millimetres from the configured device's."""
    sim = _still(30.0, *(f"simulate.device_error.{k}={v}" for k, v in ALL_ERRORS.items()))
    th = float(sim.theta_truth.theta_rad[0])
    slope, intercept, n = _floor_line(sim)
    assert n > 300
    want = _exact_floor_line(th, _height(sim.true_device, th), *ALL_ANGLES_RAD)
    assert slope == pytest.approx(want[0], abs=1e-6)
    assert intercept == pytest.approx(want[1], abs=EXACT_M)
    assert abs(intercept - _floor_line(_still(30.0))[1]) > 5e-3


def test_analytic_generator_takes_the_same_errors():
    """vilma_opt.testing.analytic with ``device_error``: the same exact floor line (1e-9: float64
    ray-plane intersections), the capture's angles nominal; no error traces the device itself."""
    from vilma_opt.testing.analytic import analytic_capture, constant_speed, small_device

    device = small_device(601)
    error = SimDeviceErrorConfig(**ALL_ERRORS)
    th = math.radians(30.0)
    made = analytic_capture(constant_speed(0.0, th), 0.05, device=device, device_error=error)
    plain = analytic_capture(constant_speed(0.0, th), 0.05, device=device)
    assert made.true_device == true_device(device, error) and plain.true_device == device
    np.testing.assert_array_equal(made.capture.angle_rad, plain.capture.angle_rad)
    lines = (
        (made, _exact_floor_line(th, _height(made.true_device, th), *ALL_ANGLES_RAD)),
        (plain, _exact_floor_line(th, _height(device, th), 0.0, 0.0)),
    )
    for analytic, (slope, intercept) in lines:
        capture = analytic.capture
        X, Z = capture.points_sensor_xz()
        floor = capture.valid & (capture.intensity == np.float32(0.3))  # the corridor's floor
        assert floor.sum() > 300
        np.testing.assert_allclose(Z[floor], intercept + slope * X[floor], atol=1e-9)
