"""Captures that break the motion the pipeline expects, through ``vilma-opt refine``.

No floor in view, half a turn, rolling backwards, and a wheel that stops for a minute: each case
states the one outcome a user should get, a theta close to the truth (monotone where the wheel rolls
forwards) or one error line naming the capture with nothing published, and asserts that outcome
only. Small analytic captures (301 beams) keep them fast.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from vilma_opt.io import read_theta, write_capture
from vilma_opt.model import Capture
from vilma_opt.testing.analytic import Motion, analytic_capture, device_sets, small_device

from .conftest import assert_nothing_published, assert_one_line_error, invoke

BEAMS = 301
DEVICE = small_device(BEAMS)
SETS = list(device_sets(DEVICE))
SPEED = 2 * math.pi * 0.9  # rad/s
NOISE_M = 0.002
# "Close to the truth": a theta error of NOISE_M / 1 m moves a return at 1 m (the corridor's side
# walls) by no more than one return's range noise, so a larger error would show in the cloud.
THETA_TOL_RAD = NOISE_M / 1.0


class BackwardsMotion(Motion):
    """The wheel rolling the other way: theta decreasing from 0."""

    def theta(self, t_s):
        return -super().theta(t_s)


def _write(tmp_path, name, motion, duration_s, *, seed=3):
    ac = analytic_capture(motion, duration_s, device=DEVICE, noise_m=NOISE_M, seed=seed)
    path = tmp_path / f"{name}.npz"
    write_capture(path, ac.capture)
    return ac, path


def _refine(path, out, *extra):
    return invoke("refine", path, "--out", out, *SETS, *extra)


def _theta_error(out, ac):
    theta = read_theta(out / "theta.csv")
    return theta, theta.theta_rad - ac.truth_at(theta.t_s)


def _assert_correct(result, out, ac):
    """refine succeeded with one theta per profile, non-decreasing, within THETA_TOL_RAD (RMS) of
    the truth. A refusal fails: these are captures a user can refine."""
    assert result.exit_code == 0, result.output
    theta, error = _theta_error(out, ac)
    assert len(theta) == ac.capture.n_profiles
    assert np.all(np.diff(theta.theta_rad) >= 0)
    rms = float(np.sqrt(np.mean(error**2)))
    assert rms < THETA_TOL_RAD, f"theta RMS error {rms:.3g} rad"


def test_no_floor_in_view_is_one_error_line(tmp_path):
    ac = analytic_capture(Motion(knots=((0.0, SPEED), (1.0, SPEED))), 2.0, device=DEVICE, seed=1)
    cap = ac.capture
    x, _ = cap.points_sensor_xz()
    keep = cap.valid & ~(np.abs(x) < 0.9)  # only the far side walls remain
    blind = Capture(
        profile_t_s=cap.profile_t_s,
        angle_rad=cap.angle_rad,
        range_m=cap.range_m,
        intensity=cap.intensity,
        valid=keep,
        point_dt_s=cap.point_dt_s,
        source="x",
    )
    path = tmp_path / "nofloor.npz"
    write_capture(path, blind)
    out = tmp_path / "out"
    line = assert_one_line_error(_refine(path, out), path)
    assert "floor" in line
    assert_nothing_published(out)


def test_half_a_turn_is_refused(tmp_path):
    _, path = _write(tmp_path, "half", Motion(knots=((0.0, SPEED), (1.0, SPEED))), 0.55)
    out = tmp_path / "out"
    line = assert_one_line_error(_refine(path, out), path)
    assert "turns only 0.4" in line and "refine.min_turns" in line
    assert_nothing_published(out)


def test_half_a_turn_with_min_turns_lowered_is_correct(tmp_path):
    """Half a turn still shows the floor over a quarter turn of profiles: with the guard lowered
    by the user, refine must return the theta, not refuse."""
    ac, path = _write(tmp_path, "half", Motion(knots=((0.0, SPEED), (1.0, SPEED))), 0.55)
    out = tmp_path / "out"
    _assert_correct(_refine(path, out, "--set", "refine.min_turns=0.25"), out, ac)


def test_rolling_backwards_reads_as_the_mirror_forward_roll(tmp_path):
    """A capture rolled backwards from start to end holds exactly the data of a forward roll
    through the mirror image of the scene (theta -> -theta, y -> -y): the scan data cannot tell
    them apart, so by default refine returns that mirror, a forward (increasing) theta."""
    ac, path = _write(
        tmp_path, "backwards", BackwardsMotion(knots=((0.0, SPEED), (1.0, SPEED))), 1.5
    )
    out = tmp_path / "out"
    result = _refine(path, out)
    assert result.exit_code == 0, result.output
    theta = read_theta(out / "theta.csv")
    mirror = theta.theta_rad + ac.truth_at(theta.t_s)  # -theta_true
    assert np.all(np.diff(theta.theta_rad) >= 0)
    assert np.sqrt(np.mean(mirror**2)) < THETA_TOL_RAD


def test_rolling_backwards_declared_is_correct(tmp_path):
    """``input.rolling_direction = "backward"`` turns the mirror back: theta decreases and
    matches the truth."""
    ac, path = _write(
        tmp_path, "backwards", BackwardsMotion(knots=((0.0, SPEED), (1.0, SPEED))), 1.5
    )
    out = tmp_path / "out"
    result = _refine(path, out, "--set", "input.rolling_direction='backward'")
    assert result.exit_code == 0, result.output
    _, error = _theta_error(out, ac)
    assert np.sqrt(np.mean(error**2)) < THETA_TOL_RAD
    report = json.loads((out / "report.json").read_text())
    assert report["refine"]["turns"] < -1.0


def _stopping_motion(stop_s: float) -> Motion:
    """1.6 s rolling, slowing to rest, ``stop_s`` at rest, rolling on again."""
    a, b = 2.0, 2.0 + stop_s
    return Motion(
        knots=((0.0, SPEED), (1.6, SPEED), (a, 0.0), (b, 0.0), (b + 0.4, SPEED), (b + 2.0, SPEED))
    )


def _check_stop(tmp_path, stop_s):
    motion = _stopping_motion(stop_s)
    ac, path = _write(tmp_path, "stop", motion, stop_s + 4.0)
    out = tmp_path / "out"
    result = _refine(path, out)
    assert result.exit_code == 0, result.output
    theta, error = _theta_error(out, ac)
    assert len(theta) == ac.capture.n_profiles
    assert np.all(np.diff(theta.theta_rad) >= 0)
    assert np.sqrt(np.mean(error**2)) < THETA_TOL_RAD
    rest = (theta.t_s > 2.2) & (theta.t_s < 2.0 + stop_s - 0.2)
    assert np.ptp(theta.theta_rad[rest]) < 5e-3  # it stays put while the wheel rests
    report = json.loads((out / "report.json").read_text())
    assert report["capture"]["profiles"] == ac.capture.n_profiles


def test_stop_of_a_few_seconds(tmp_path):
    _check_stop(tmp_path, 4.0)


@pytest.mark.slow
def test_stop_of_a_minute(tmp_path):
    _check_stop(tmp_path, 60.0)


def _with_huge_ranges(tmp_path):
    """A rolling capture where 1 % of the beams return 1e9 m (a scanner's overflow value)."""
    ac = analytic_capture(
        Motion(knots=((0.0, SPEED), (1.0, SPEED))), 2.0, device=DEVICE, noise_m=NOISE_M, seed=3
    )
    cap = ac.capture
    ranges, valid = np.array(cap.range_m), np.array(cap.valid)
    huge = np.random.default_rng(0).random(ranges.shape) < 0.01
    ranges[huge], valid[huge] = 1e9, True
    path = tmp_path / "huge.npz"
    write_capture(
        path,
        Capture(
            profile_t_s=cap.profile_t_s,
            angle_rad=cap.angle_rad,
            range_m=ranges,
            intensity=cap.intensity,
            valid=valid,
            point_dt_s=cap.point_dt_s,
            source="huge",
        ),
    )
    return ac, path


def test_huge_ranges_refine_without_filter(tmp_path):
    """Overflow returns are far beyond any floor the gate accepts, so they cannot move theta: refine
    must succeed as close to the truth as on a clean capture, here without the cloud's outlier
    filter (the slow test below runs it with the filter)."""
    ac, path = _with_huge_ranges(tmp_path)
    out = tmp_path / "out"
    _assert_correct(_refine(path, out, "--set", "filter.enabled=false"), out, ac)


@pytest.mark.slow
def test_huge_ranges_refine_finishes(tmp_path):
    """The same capture through a real process with the default filter: it finishes with exit 0
    and a theta within THETA_TOL_RAD of the truth (the overflow returns change the cloud's size,
    not the theta)."""
    import subprocess
    import sys

    ac, path = _with_huge_ranges(tmp_path)
    out = tmp_path / "out"
    try:
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "vilma_opt.cli.main",
                "refine",
                str(path),
                "--out",
                str(out),
                *SETS,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("refine did not finish within 120 s")
    assert proc.returncode == 0, proc.stderr
    _, error = _theta_error(out, ac)
    assert np.sqrt(np.mean(error**2)) < THETA_TOL_RAD
