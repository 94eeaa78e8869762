"""The slope-heading model places returns in the scan plane: a scan plane turned off the axle
(device.scan_plane_tilt_deg) is refused with one line, before any beam is read."""

from __future__ import annotations

import numpy as np
import pytest

from vilma_opt.config import VilmaConfig
from vilma_opt.errors import ConfigError
from vilma_opt.model import ThetaSeries
from vilma_opt.slope import read_states_csv, refine_slope_heading
from vilma_opt.slope.kinematics import SlopeHeadingModel, SlowStates, check_mount
from vilma_opt.testing.analytic import small_device

TILTED = small_device(601, scan_plane_tilt_deg=0.3)
MESSAGE = "device.scan_plane_tilt_deg is applied by the 1-DoF model only"


class _Unreadable:
    """A capture source whose beams must not be read."""

    source = "unreadable"
    n_profiles = 100
    n_beams = 601
    profile_t_s = np.arange(100) / 95.0
    time_origin_ns = 0

    def chunk(self, start, stop):
        raise AssertionError("the beams were read")


def _theta() -> ThetaSeries:
    t = np.arange(100) / 95.0
    return ThetaSeries(t_s=t, theta_rad=2 * np.pi * t)


def test_check_mount_refuses_a_tilted_scan_plane_only():
    with pytest.raises(ConfigError, match=MESSAGE) as err:
        check_mount(TILTED)
    assert "0.3 deg" in str(err.value) and "\n" not in str(err.value)
    check_mount(small_device(601, zenith_offset_deg=0.3))  # in the beams' angles already


def test_every_entry_refuses_before_reading(tmp_path):
    with pytest.raises(ConfigError, match=MESSAGE):
        refine_slope_heading(_Unreadable(), _theta(), TILTED)
    with pytest.raises(ConfigError, match=MESSAGE):  # before opening the file
        read_states_csv(tmp_path / "missing.csv", _theta(), TILTED)
    with pytest.raises(ConfigError, match=MESSAGE):
        SlopeHeadingModel.of(_theta(), SlowStates.zeros(0.0, 1.0, 0.5, 0.0), TILTED)

    from vilma_opt.run.theta import refine_source

    config = VilmaConfig(
        device=TILTED.model_dump(), refine={"model": "slope-heading"}
    )
    with pytest.raises(ConfigError, match=MESSAGE):
        refine_source(_Unreadable(), config)


def test_zero_states_give_eq8s_poses_with_the_zenith_offset():
    """The zenith offset is in the beams' angles; the poses turn by it too, as Eq. 8's do, so
    pose * (the file's point) is the cloud's point in both models."""
    from scipy.spatial.transform import Rotation

    from vilma_opt.reconstruct import trajectory_from_theta

    device = small_device(601, zenith_offset_deg=0.7)
    theta = _theta()
    model = SlopeHeadingModel.of(theta, SlowStates.zeros(0.0, 4.0, 0.5, 0.0), device)
    slope, eq8 = model.trajectory(), trajectory_from_theta(theta, device)
    np.testing.assert_allclose(slope.positions_xyz, eq8.positions_xyz, atol=1e-12)
    a, b = (Rotation.from_quat(t.quat_xyzw).as_matrix() for t in (slope, eq8))
    np.testing.assert_allclose(a, b, atol=1e-12)
    plain = SlopeHeadingModel.of(theta, model.states, small_device(601)).trajectory()
    turn = Rotation.from_quat(plain.quat_xyzw).inv() * Rotation.from_quat(slope.quat_xyzw)
    np.testing.assert_allclose(np.degrees(turn.magnitude()), 0.7, rtol=1e-9)
