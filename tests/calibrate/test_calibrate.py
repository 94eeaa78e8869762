"""Self-calibration (issue 19): each injected device error is recovered, the nominal device is
left alone, and a capture that cannot observe a parameter keeps the configured value and says
why.

The captures are simulated with the real scanner's imperfections on (sporadic short, long and
rim returns, dropout bursts, timing jitter, mixed pixels) and a flat floor; the simulator's
device differs from the configuration by ``simulate.device_error`` (config = nominal, the
wheel = nominal + error). Tolerances: the issue's targets (R0 0.1 mm, R1 0.2 mm, angles
0.01 deg) and, for each estimate, its own stated sigma (error within 4 sigma).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vilma_opt.calibrate.floor import FloorFitOptions, collect_floor_points, fit_floor
from vilma_opt.config import load_config
from vilma_opt.run.calibrate import calibrate_source, calibrated_config
from vilma_opt.run.theta import refine_source
from vilma_opt.testing.simulated import STILL, simulate_scene

BEAMS = 500
NO_TURNS = "calibrate.turn_registration=false"  # the second R0 has its own tests


def _sim(seed: int, *errors: str, duration: float = 10.0, extra=()):
    sets = ("simulate.floor_relief_scale=0", *errors, *extra)
    sim, _ = simulate_scene("hallway", duration, BEAMS, seed, clean=False, sets=sets)
    return sim


def _config(*sets: str):
    return load_config(None, [f"device.beams_per_profile={BEAMS}", NO_TURNS, *sets])


def _errors(cal, sim):
    d, t = cal.device, sim.true_device
    return {
        "R0_mm": (d.rolling_radius_m - t.rolling_radius_m) * 1e3,
        "R1_mm": (d.ptf_floor_distance_m - t.ptf_floor_distance_m) * 1e3,
        "zenith_offset_deg": d.zenith_offset_deg - t.zenith_offset_deg,
        "scan_plane_tilt_deg": d.scan_plane_tilt_deg - t.scan_plane_tilt_deg,
    }


def _sigmas(cal):
    rep = cal.report()["parameters"]
    return {k: rep[k]["sigma"] for k in ("R0_mm", "R1_mm", "zenith_offset_deg", "scan_plane_tilt_deg")}


TARGET = {"R0_mm": 0.1, "R1_mm": 0.2, "zenith_offset_deg": 0.01, "scan_plane_tilt_deg": 0.01}


@pytest.fixture(scope="module")
def off_device():
    """The issue's case: the configured R0 2 mm and R1 3 mm off, the mount 0.3 deg off both ways."""
    sim = _sim(
        1,
        "simulate.device_error.rolling_radius_mm=2",
        "simulate.device_error.ptf_floor_distance_mm=-3",
        "simulate.device_error.zenith_offset_deg=0.3",
        "simulate.device_error.scan_plane_tilt_deg=-0.3",
    )
    return sim, calibrate_source(sim.capture, _config())


def test_every_injected_error_is_recovered_within_target_and_sigma(off_device):
    sim, cal = off_device
    assert cal.changed and cal.refused is None
    err, sig = _errors(cal, sim), _sigmas(cal)
    for name, e in err.items():
        assert abs(e) < TARGET[name], (name, e)
        assert abs(e) < 4 * sig[name], (name, e, sig[name])
    # the configured values really were off by the injected amounts
    nominal = cal.report()["nominal_device"]
    assert nominal["rolling_radius_m"] == pytest.approx(sim.true_device.rolling_radius_m - 0.002)


def test_calibrated_theta_is_as_good_as_the_true_device_and_better_than_nominal(off_device):
    sim, cal = off_device

    def rms(theta):
        t = sim.theta_truth
        e = theta.interpolate(t.t_s) - t.theta_rad
        return float(np.sqrt(np.mean((e - np.median(e)) ** 2)))

    true_cfg = _config().model_copy(update={"device": sim.true_device})
    right = rms(refine_source(sim.capture, true_cfg).theta)
    wrong = rms(refine_source(sim.capture, _config()).theta)
    got = rms(cal.run.theta)
    assert got <= 1.10 * right + 1e-4, (got, right)  # within 10 % (0.1 mrad floor)
    assert wrong > 2 * got, (wrong, got)


def test_refine_with_the_calibrated_config_repeats_the_calibrated_theta(off_device):
    sim, cal = off_device
    again = refine_source(sim.capture, calibrated_config(_config(), cal)).theta
    np.testing.assert_array_equal(again.theta_rad, cal.run.theta.theta_rad)


def test_report_says_which_observation_carried_each_parameter(off_device):
    _, cal = off_device
    rep = cal.report()["parameters"]
    # R1 only from the floor upside down; R0 needs both phases (2 R0 - R1 and R1)
    assert rep["R1_mm"]["carried_by"]["theta ~ pi (R1)"] > 0.9
    assert rep["R0_mm"]["carried_by"]["theta ~ 0 (2 R0 - R1)"] > 0.9
    assert rep["R0_mm"]["carried_by"]["theta ~ pi (R1)"] > 0.5
    # the tilt's slope grows as tan(theta): away from 0 and pi
    assert rep["scan_plane_tilt_deg"]["carried_by"]["between"] > 0.9
    assert len(cal.rounds) <= 8


def test_nominal_device_is_left_within_its_sigma():
    sim = _sim(2)
    cal = calibrate_source(sim.capture, _config())
    err, sig = _errors(cal, sim), _sigmas(cal)
    for name, e in err.items():
        assert abs(e) < TARGET[name] / 2, (name, e)
        assert abs(e) < 4 * sig[name], (name, e, sig[name])


def test_too_short_a_capture_is_refused_and_keeps_the_nominal_device():
    sim = _sim(0, duration=2.5)  # 1.35 turns: refine works, calibration needs 2
    cal = calibrate_source(sim.capture, _config())
    assert cal.refused is not None and "calibrate.min_turns" in cal.refused
    assert cal.device == _config().device and not cal.changed


def test_a_wheel_at_rest_is_refused():
    sim = _sim(0, duration=3.0, extra=STILL)
    cal = calibrate_source(sim.capture, _config("refine.min_turns=0"))
    assert cal.refused is not None and "turned 0.0" in cal.refused
    assert cal.device == _config().device


def test_radii_need_the_floor_at_both_phases():
    """Floor returns only within 0.3 m: upright the floor is never that near (2 R0 - R1 =
    0.37 m below), so R0 and R1 are not identifiable and keep their values, with the reason;
    the zenith offset is still found from the floor seen upside down."""
    sim = _sim(0, "simulate.device_error.zenith_offset_deg=0.3")
    cal = calibrate_source(sim.capture, _config("calibrate.max_floor_range_m=0.3"))
    rep = cal.report()["parameters"]
    for name in ("R0_mm", "R1_mm"):
        assert not rep[name]["estimated"]
        assert "theta ~ 0 in 0 and" in rep[name]["not_estimated"]
        assert rep[name]["value"] == rep[name]["nominal"]
    assert cal.device.rolling_radius_m == _config().device.rolling_radius_m
    assert cal.device.ptf_floor_distance_m == _config().device.ptf_floor_distance_m
    assert rep["zenith_offset_deg"]["estimated"]
    assert abs(cal.device.zenith_offset_deg - 0.3) < 0.01


def test_held_parameters_keep_their_configured_values(off_device):
    sim, _ = off_device
    cfg = _config('calibrate.hold=["scan_plane_tilt", "zenith_offset"]')
    run = refine_source(sim.capture, cfg)
    options = FloorFitOptions.from_config(cfg.calibrate, cfg.refine)
    fit = fit_floor(
        collect_floor_points(sim.capture, run.theta, cfg.device, options),
        cfg.device,
        options,
        hold=("scan_plane_tilt", "zenith_offset"),
    )
    assert not fit.estimated[2] and not fit.estimated[3]
    assert fit.values[2] == 0.0 and fit.values[3] == 0.0
    assert fit.estimated[0] and fit.estimated[1]
    assert "held" in fit.reasons["scan_plane_tilt"]


def test_floor_fit_on_the_true_theta_is_exact_without_noise():
    """The fit's model is Eq. 8 with the mount: on noise-free returns and the true theta it
    gives the true device to micrometres (a sign or axis slip would not)."""
    from vilma_opt.testing.simulated import QUIET

    sim, _ = simulate_scene(
        "hallway",
        6.0,
        BEAMS,
        0,
        sets=(
            "simulate.floor_relief_scale=0",
            *QUIET,
            "simulate.device_error.rolling_radius_mm=1.5",
            "simulate.device_error.ptf_floor_distance_mm=-2",
            "simulate.device_error.zenith_offset_deg=-0.4",
            "simulate.device_error.scan_plane_tilt_deg=0.5",
        ),
    )
    nominal = _config().device
    options = FloorFitOptions()
    pts = collect_floor_points(sim.capture, sim.theta_truth_full, nominal, options)
    fit = fit_floor(pts, nominal, options)
    t = sim.true_device
    assert fit.values[0] == pytest.approx(t.rolling_radius_m, abs=2e-6)
    assert fit.values[1] == pytest.approx(t.ptf_floor_distance_m, abs=2e-6)
    assert math.degrees(fit.values[2]) == pytest.approx(t.zenith_offset_deg, abs=2e-4)
    assert math.degrees(fit.values[3]) == pytest.approx(t.scan_plane_tilt_deg, abs=2e-4)


def test_a_sloped_floor_is_refused_even_when_the_device_is_off():
    """The fit's model is the flat floor's: on a sloped car park even the calibrated device
    leaves the floor unexplained, and the numbers would not be the device's."""
    sim, _ = simulate_scene(
        "carpark",
        10.0,
        BEAMS,
        1,
        clean=False,
        sets=("simulate.floor_relief_scale=1", "simulate.device_error.rolling_radius_mm=2"),
    )
    cal = calibrate_source(sim.capture, _config())
    assert cal.refused is not None and "the floor is not flat" in cal.refused
    assert not cal.changed and cal.device == _config().device


def test_the_distance_rolled_per_turn_gives_a_second_r0_that_agrees():
    """With turn registration on (the default), the report holds R0 from the sweeps, measured
    independently of the floor, and how far it is from the floor's."""
    sim, _ = simulate_scene(
        "carpark",
        10.0,
        600,
        2,
        clean=False,
        sets=("simulate.floor_relief_scale=0", "simulate.device_error.rolling_radius_mm=2"),
    )
    cfg = load_config(None, ["device.beams_per_profile=600"])
    cal = calibrate_source(sim.capture, cfg)
    turns = cal.report()["turn_registration"]
    assert turns["observable"], turns
    assert abs(turns["R0_mm"] - sim.true_device.rolling_radius_m * 1e3) < 0.5
    assert turns["agree"] is True
    assert abs(turns["minus_floor_R0_mm"]) < 0.5
