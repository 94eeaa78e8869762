"""The slope-heading model's kinematics and observations on exact data: zero states are Eq. 8, the
Jacobian, the simulator's poses, the analytic corridor's surfaces, chunked placement."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from vilma_opt.config import SlopeConfig, VilmaConfig
from vilma_opt.reconstruct import place, sensor_to_world
from vilma_opt.slope import SlopeHeadingModel, SlowStates, collect
from vilma_opt.slope.kinematics import world_points

from .helpers import corridor_capture

# ----------------------------------------------------------------------------- kinematics


def test_zero_states_are_eq8():
    """With every slow state zero the model is the paper's Eq. 8, to rounding."""
    rng = np.random.default_rng(0)
    dev = VilmaConfig().device
    n = 500
    x, z = rng.uniform(-5, 5, n), rng.uniform(-5, 5, n)
    th = np.sort(rng.uniform(0, 60, n))
    st = np.zeros((n, 5))
    got = world_points(
        x, dev.sensor_offset_m + z, th, st, dev.rolling_radius_m * th, dev.rolling_radius_m
    )
    np.testing.assert_allclose(got, sensor_to_world(x, z, th, dev), atol=1e-12)


def test_world_point_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    n, r0 = 200, 0.25
    x, w = rng.uniform(-3, 3, n), rng.uniform(-4, 4, n)
    th = rng.uniform(0, 20, n)
    st = rng.normal(0, [0.03, 0.03, 0.05, 0.2, 0.05], (n, 5))
    along = rng.uniform(0, 10, n)
    _, J = world_points(x, w, th, st, along, r0, jacobian=True)
    h = 1e-6
    for j in range(6):
        d_th = h if j == 0 else 0.0
        d_st = np.zeros(5)
        if j:
            d_st[j - 1] = h
        up = world_points(x, w, th + d_th, st + d_st, along, r0)
        dn = world_points(x, w, th - d_th, st - d_st, along, r0)
        fd = (up - dn) / (2 * h)
        if j == 0:  # the contact's motion R0 * tangent, checked with the states' own tangent
            from vilma_opt.slope.kinematics import tangent

            fd = fd + r0 * tangent(st)
        np.testing.assert_allclose(J[:, :, j], fd, atol=1e-6, err_msg=f"column {j}")


@functools.cache
def _motion_on_sloped_floor():
    """The simulator's wheel rolling on a graded floor with drains and heading drift."""
    from vilma_opt.simulate.motion import simulate_motion
    from vilma_opt.simulate.scene import AnalyticFloor, HeightField

    floor = AnalyticFloor(
        HeightField(grade=(0.01, 0.004), drains=((0.8, 4.0, 0.05, 3.0), (-0.8, 9.0, 0.05, 4.0)))
    )
    cfg = VilmaConfig()
    motion = simulate_motion(
        floor, cfg.device, cfg.simulate.motion, duration_s=12.0, rng=np.random.default_rng([3, 0])
    )
    return motion, cfg.device


def _truth_states(path, r0: float, step: float = 0.02) -> SlowStates:
    s = r0 * path.rolled_rad
    knots = np.arange(-0.5, s[-1], step)
    vals = np.column_stack(
        [
            np.interp(knots, s, v)
            for v in (
                path.tilt_rad,
                path.roll_rad,
                path.heading_rad,
                path.contact_xyz[:, 0],
                path.contact_xyz[:, 2],
            )
        ]
    )
    return SlowStates(float(knots[0]), step, vals, 0.0)


def test_model_poses_match_the_simulator():
    """The model's pose (Rz(heading) Ry(roll) Rx(-theta - pitch), contact + R0 n + offset zenith)
    is the simulator's, given the simulator's path states: an independent check of the model."""
    motion, dev = _motion_on_sloped_floor()
    t = np.linspace(0.0, 12.0, 600)
    truth = motion.trajectory(t)
    assert np.ptp(motion.path.tilt_rad) > 0.02 and np.ptp(motion.path.roll_rad) > 0.01
    model = SlopeHeadingModel.of(
        motion.theta_series(t, floor_relative=True),
        _truth_states(motion.path, dev.rolling_radius_m),
        dev,
    )
    traj = model.trajectory()
    np.testing.assert_allclose(
        traj.positions_xyz, truth.positions_xyz, atol=2e-4
    )  # 2 cm knots: < 0.2 mm
    dots = np.abs(np.einsum("ij,ij->i", traj.quat_xyzw, truth.quat_xyzw))
    assert np.degrees(2 * np.arccos(np.clip(dots, -1, 1))).max() < 0.01


# --------------------------------------------------------------------------- observations


@functools.cache
def test_surface_observations_are_exact_on_the_analytic_corridor():
    """Under the true theta the floor line's height on the track is 0 and the ceiling lines'
    mean height is the ceiling's, to a fraction of a millimetre (no range noise)."""
    ac, dev = corridor_capture()
    truth = ac.truth()
    data = collect(ac.capture, truth, dev, SlopeConfig())
    assert len(data.floor) > 300 and len(data.ceiling) > 300 and len(data.sweeps) >= 3
    model = SlopeHeadingModel.of(truth, SlowStates.zeros(-2, 10, 0.25, 0.0), dev)
    from vilma_opt.slope.api import _surface_heights

    floor_h = _surface_heights(data.floor, model)  # the floor is at z = 0
    ceil_h = _surface_heights(data.ceiling, model)
    assert np.percentile(np.abs(floor_h), 95) < 2e-4
    assert np.percentile(np.abs(ceil_h - 2.5), 95) < 2e-4
    assert np.all(data.floor.xbar_m == pytest.approx(0.0, abs=1e-9))  # heights on the wheel's track


def test_chunked_reconstruction_equals_whole():
    ac, dev = corridor_capture()
    grid = SlowStates.zeros(-2, 10, 0.25, 0.0)
    model = SlopeHeadingModel.of(
        ac.truth(),
        grid.with_values(np.tile([0.01, -0.005, 0.02, 0.0, 0.0], (grid.n_knots, 1))),
        dev,
    )
    whole = place(ac.capture, model, chunk_profiles=10_000)
    parts = [
        place(ac.capture.select_profiles(slice(a, a + 97)), model, first_profile=a)
        for a in range(0, ac.capture.n_profiles, 97)
    ]
    np.testing.assert_array_equal(np.concatenate([p.points_xyz for p in parts]), whole.points_xyz)
    np.testing.assert_array_equal(
        np.concatenate([p.profile_index for p in parts]), whole.profile_index
    )
