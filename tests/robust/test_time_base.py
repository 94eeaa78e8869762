"""Captures whose profile times are in the wrong unit (issue 16, item 9).

Times written in milliseconds give a profile rate 1000 times too low; every command used to run
to the end on them (theta 0.41 rad off, exit 0). ``refine``, ``estimate`` and ``reconstruct``
must refuse them before any work, in one line naming the capture and the rate found.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vilma_opt.config import VilmaConfig
from vilma_opt.errors import InputFileError
from vilma_opt.io import write_capture, write_theta
from vilma_opt.model import Capture, MemorySource, ThetaSeries
from vilma_opt.run.source import check_profile_rate
from vilma_opt.testing.analytic import Motion, analytic_capture, device_sets, small_device

from .conftest import assert_nothing_published, assert_one_line_error, invoke
from .corpus import sample_capture

BEAMS = 301
DEVICE = small_device(BEAMS)
SETS = list(device_sets(DEVICE))
SPEED = 2 * math.pi * 0.9  # rad/s


def _rescaled(capture: Capture, factor: float) -> Capture:
    """The same capture with every time multiplied by ``factor`` (1000: written in ms)."""
    return Capture(
        profile_t_s=capture.profile_t_s * factor,
        angle_rad=capture.angle_rad,
        range_m=capture.range_m,
        intensity=capture.intensity,
        valid=capture.valid,
        point_dt_s=capture.point_dt_s * factor,
        source=capture.source,
    )


@pytest.fixture(scope="module")
def in_milliseconds(tmp_path_factory):
    """A refinable capture (1.8 turns in 2 s) written with its times in milliseconds, and a
    theta covering those times (so that reconstruct has nothing else to refuse)."""
    root = tmp_path_factory.mktemp("milliseconds")
    ac = analytic_capture(Motion(knots=((0.0, SPEED), (1.0, SPEED))), 2.0, device=DEVICE, seed=3)
    capture = _rescaled(ac.capture, 1000.0)
    path = root / "capture.npz"
    write_capture(path, capture)
    theta = root / "theta.csv"
    t = capture.profile_t_s
    write_theta(theta, ThetaSeries(t_s=t, theta_rad=SPEED * (t - t[0]) / 1000.0))
    return path, theta


@pytest.mark.parametrize("command", ["refine", "estimate", "reconstruct"])
def test_times_in_milliseconds_refused(in_milliseconds, tmp_path, command):
    path, theta = in_milliseconds
    out = tmp_path / "out"
    extra = ["--theta", theta] if command == "reconstruct" else []
    result = invoke(command, path, *extra, "--out", out, *SETS)
    assert_one_line_error(
        result, path, "0.095 Hz", "95 Hz", "milliseconds", "device.profile_rate_hz"
    )
    assert_nothing_published(out)


def _source(rate_hz: float) -> MemorySource:
    return MemorySource(_rescaled(sample_capture(), 95.0 / rate_hz))  # sampled at 95 Hz


@pytest.mark.parametrize("rate_hz", [50.0, 95.0, 150.0])
def test_real_rates_pass(rate_hz):
    """Within a factor of two of the device's rate: a scanner set to another rate, or dropped
    profiles, are not a unit error."""
    check_profile_rate(_source(rate_hz), "c.npz", VilmaConfig().device)


@pytest.mark.parametrize(
    "rate_hz, phrase",
    [(0.095, "milliseconds"), (95e-6, "microseconds"), (20.0, "Hz (set"), (400.0, "Hz (set")],
)
def test_far_rates_refused(rate_hz, phrase):
    with pytest.raises(InputFileError, match=r"c\.npz: profiles every") as excinfo:
        check_profile_rate(_source(rate_hz), "c.npz", VilmaConfig().device)
    assert phrase in str(excinfo.value)


def test_rate_set_in_the_config_is_followed():
    """A capture really scanned at 10 Hz passes once the config says so."""
    device = VilmaConfig().device.model_copy(update={"profile_rate_hz": 10.0})
    source = _source(10.0)
    assert np.isclose(1.0 / np.median(np.diff(source.profile_t_s)), 10.0)
    check_profile_rate(source, "c.npz", device)
