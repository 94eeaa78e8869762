"""The data objects validate themselves and cannot be changed in place."""

from __future__ import annotations

import numpy as np
import pytest

from vilma_opt.errors import DataError
from vilma_opt.model import Capture, Cloud, ThetaSeries, Trajectory
from vilma_opt.testing.random_data import make_grid_capture


def _arrays(cap: Capture) -> dict:
    return {
        k: np.array(getattr(cap, k))
        for k in ("profile_t_s", "angle_rad", "range_m", "intensity", "valid", "point_dt_s")
    }


def test_capture_arrays_are_read_only(grid_capture):
    with pytest.raises(ValueError):
        grid_capture.range_m[0, 0] = 1.0
    original = np.zeros(3)
    theta = ThetaSeries(t_s=np.arange(3.0), theta_rad=original)
    original[0] = 5.0  # the caller keeps a writeable array...
    assert theta.theta_rad.flags.writeable is False  # ...the object does not


def test_capture_derived_quantities():
    cap = make_grid_capture(n_profiles=96, n_beams=10, rate_hz=95.0, invalid_share=0.0)
    assert cap.profile_rate_hz == pytest.approx(95.0)
    assert cap.invalid_fraction == 0.0
    t = cap.point_t_s()
    assert t.shape == (96, 10) and np.all(np.diff(t, axis=1) > 0)
    x, z = cap.points_sensor_xz()
    np.testing.assert_allclose(np.hypot(x, z), cap.range_m)
    np.testing.assert_allclose(np.arctan2(x, z), cap.angle_rad)
    # the zenith instant is the time of the beam nearest angle 0
    zen = cap.zenith_t_s()
    col = np.argmin(np.abs(cap.angle_rad[0]))
    np.testing.assert_allclose(zen, cap.profile_t_s + cap.point_dt_s[:, col])


@pytest.mark.parametrize(
    "change, phrase",
    [
        (
            lambda a: a.__setitem__("profile_t_s", a["profile_t_s"][::-1].copy()),
            "increase strictly",
        ),
        (lambda a: a["profile_t_s"].__setitem__(5, a["profile_t_s"][4]), "profile 5"),
        (lambda a: a.__setitem__("range_m", np.where(a["valid"], -1.0, 0.0)), "finite, positive"),
        (lambda a: a.__setitem__("point_dt_s", -a["point_dt_s"] - 1), "point_dt_s"),
        (lambda a: a.__setitem__("valid", a["valid"][:, :-1]), "shape"),
        (lambda a: a.__setitem__("profile_t_s", a["profile_t_s"][:-1]), "profile times but"),
    ],
)
def test_capture_rejects_broken_contracts(grid_capture, change, phrase):
    arrays = _arrays(grid_capture)
    change(arrays)
    with pytest.raises(DataError, match=phrase):
        Capture(**arrays)


def test_theta_interpolation_extrapolates_linearly():
    theta = ThetaSeries(t_s=np.array([0.0, 1.0, 2.0]), theta_rad=np.array([0.0, 1.0, 3.0]))
    np.testing.assert_allclose(theta.interpolate([-1.0, 0.5, 1.5, 3.0]), [-1.0, 0.5, 2.0, 5.0])
    with pytest.raises(DataError, match="NaN"):
        ThetaSeries(t_s=np.array([0.0, 1.0]), theta_rad=np.array([0.0, np.nan]))


def test_trajectory_and_cloud_validation():
    with pytest.raises(DataError, match="unit length"):
        Trajectory(t_s=[0.0], positions_xyz=[[0, 0, 0]], quat_xyzw=[[0, 0, 0, 2.0]])
    with pytest.raises(DataError, match=r"\(N, 3\)"):
        Cloud.from_points(np.zeros((4, 2)))
    c = Cloud.from_points(np.zeros((4, 3)))
    assert len(Cloud.concatenate([c, c.select(np.array([True, False, True, False]))])) == 6
    with pytest.raises(DataError, match="NaN"):
        Cloud.from_points(np.full((2, 3), np.nan))
