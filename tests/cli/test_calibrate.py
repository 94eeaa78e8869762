"""`vilma-opt calibrate` and `refine --calibrate` end to end: the files they write, that the
device file is a working --config, and their refusals (one line, non-zero exit, no outputs)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from vilma_opt.cli.main import app
from vilma_opt.config import load_config
from vilma_opt.io import read_theta, write_capture
from vilma_opt.testing.simulated import simulate_scene

runner = CliRunner()
BEAMS = 400
SETS = ["--set", f"device.beams_per_profile={BEAMS}", "--set", "calibrate.turn_registration=false"]


@pytest.fixture(scope="module")
def off(tmp_path_factory):
    """A capture of a wheel whose R0 is 2 mm and R1 3 mm larger than the configuration says."""
    sim, _ = simulate_scene(
        "hallway",
        8.0,
        BEAMS,
        4,
        clean=False,
        sets=(
            "simulate.floor_relief_scale=0",
            "simulate.device_error.rolling_radius_mm=2",
            "simulate.device_error.ptf_floor_distance_mm=3",
        ),
    )
    path = tmp_path_factory.mktemp("cal") / "capture.npz"
    write_capture(path, sim.capture)
    return sim, path


@pytest.fixture(scope="module")
def calibrated(off, tmp_path_factory):
    _, path = off
    out = tmp_path_factory.mktemp("out") / "cal"
    result = runner.invoke(app, ["calibrate", str(path), "--out", str(out), *SETS])
    assert result.exit_code == 0, result.output
    return out, result.output


def test_calibrate_writes_a_device_file_that_holds_the_true_device(off, calibrated):
    sim, _ = off
    out, output = calibrated
    assert {p.name for p in out.iterdir()} == {
        "device.toml",
        "theta.csv",
        "calibration.json",
        "calibration.png",
    }
    device = load_config(out / "device.toml", []).device
    assert abs(device.rolling_radius_m - sim.true_device.rolling_radius_m) < 1e-4
    assert abs(device.ptf_floor_distance_m - sim.true_device.ptf_floor_distance_m) < 2e-4
    report = json.loads((out / "calibration.json").read_text())
    assert report["calibrated"] is True
    assert report["parameters"]["R0_mm"]["change"] == pytest.approx(2.0, abs=0.1)
    assert "R0" in output and "+-" in output
    assert (out / "device.toml").read_text().startswith("# vilma-opt")


def test_the_device_file_as_config_repeats_the_calibrated_theta(off, calibrated, tmp_path):
    _, path = off
    out, _ = calibrated
    again = tmp_path / "refine"
    result = runner.invoke(
        app, ["refine", str(path), "--out", str(again), "--config", str(out / "device.toml")]
    )
    assert result.exit_code == 0, result.output
    a, b = read_theta(out / "theta.csv"), read_theta(again / "theta.csv")
    np.testing.assert_array_equal(a.theta_rad, b.theta_rad)


def test_refine_calibrate_reports_the_calibration_and_writes_the_calibrated_config(
    off, calibrated, tmp_path
):
    sim, path = off
    out, _ = calibrated
    ref = tmp_path / "refine"
    result = runner.invoke(app, ["refine", str(path), "--out", str(ref), "--calibrate", *SETS])
    assert result.exit_code == 0, result.output
    report = json.loads((ref / "report.json").read_text())
    assert report["calibration"]["calibrated"] is True
    assert "calibrate" in report["seconds"]
    assert (ref / "calibration.png").stat().st_size > 10_000
    device = load_config(ref / "config.toml", []).device
    assert abs(device.rolling_radius_m - sim.true_device.rolling_radius_m) < 1e-4
    np.testing.assert_array_equal(
        read_theta(ref / "theta.csv").theta_rad, read_theta(out / "theta.csv").theta_rad
    )


def test_a_capture_too_short_to_calibrate_is_refused_in_one_line(tmp_path):
    sim, _ = simulate_scene("hallway", 2.5, BEAMS, 0, sets=("simulate.floor_relief_scale=0",))
    path = tmp_path / "short.npz"
    write_capture(path, sim.capture)
    out = tmp_path / "out"
    result = runner.invoke(app, ["calibrate", str(path), "--out", str(out), *SETS])
    assert result.exit_code != 0
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    assert "short.npz" in lines[0] and "cannot calibrate the device" in lines[0]
    assert "calibrate.min_turns" in lines[0]
    assert not out.exists() or not any(out.iterdir())
