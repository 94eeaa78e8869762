"""compare.trajectory: evo's definitions (checked against evo itself when it is installed)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from vilma_opt.compare.trajectory import (
    associate,
    compare_theta,
    compare_trajectories,
    path_pairs,
    poses_se3,
    trajectory_errors,
)
from vilma_opt.model import ThetaSeries, Trajectory


def _wheel_path(t, *, drift=0.0, seed=0):
    """A rolling wheel: 1 m/s along y, turning about x, with an optional lateral drift (m/m^2)."""
    rng = np.random.default_rng(seed)
    y = 1.0 * t
    pos = np.column_stack([drift * y**2, y, np.full_like(t, 0.25)]) + 0.002 * rng.standard_normal(
        (t.size, 3)
    )
    half = 0.5 * (y / 0.25)
    quat = np.column_stack([np.sin(half), np.zeros_like(t), 0.01 * np.sin(t), np.cos(half)])
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return Trajectory(t, pos, quat)


def test_association_is_nearest_within_10_ms():
    a = np.array([0.0, 1.0, 2.0, 3.0])
    b = np.array([0.004, 0.996, 1.5, 2.02, 3.009])
    ia, ib = associate(a, b)
    assert ia.tolist() == [0, 1, 3] and ib.tolist() == [0, 1, 4]


def test_ape_and_drift_of_a_known_lateral_drift():
    t = np.arange(0.0, 30.0, 0.01)
    truth = _wheel_path(t, seed=1)
    est = _wheel_path(t, drift=0.001, seed=2)  # x error 0.001 y^2: 0.9 m at 30 m
    e = trajectory_errors(truth, est, delta_m=10.0)
    assert e.n_matched == t.size
    assert e.ape_m.max == pytest.approx(0.9, abs=0.02)
    assert e.drift_m.n == 3  # noise makes the path about 32 m: three 10 m pairs
    assert e.path_length_m == pytest.approx(30.0, rel=0.2)


def test_matches_evo():
    evo = pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D

    t_ref = np.arange(0.0, 25.0, 0.001)
    t_est = np.arange(0.0043, 25.0, 1 / 95)
    truth = _wheel_path(t_ref, seed=3)
    est = _wheel_path(t_est, drift=0.0008, seed=4)

    def to_evo(tr):
        wxyz = np.roll(tr.quat_xyzw, 1, axis=1)
        return PoseTrajectory3D(
            positions_xyz=tr.positions_xyz, orientations_quat_wxyz=wxyz, timestamps=tr.t_s
        )

    r, e = sync.associate_trajectories(to_evo(truth), to_evo(est), max_diff=0.01)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    rpe = metrics.RPE(
        metrics.PoseRelation.translation_part, delta=10.0, delta_unit=metrics.Unit.meters
    )
    rpe.process_data((r, e))
    ours = trajectory_errors(truth, est, delta_m=10.0)
    ape_stats, rpe_stats = ape.get_all_statistics(), rpe.get_all_statistics()
    assert ours.n_matched == r.num_poses
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert getattr(ours.ape_m, key) == pytest.approx(ape_stats[key], rel=1e-9, abs=1e-12)
        assert getattr(ours.drift_m, key) == pytest.approx(rpe_stats[key], rel=1e-9, abs=1e-12)
    assert evo.__version__


def test_poses_are_proper_rotations():
    T = poses_se3(_wheel_path(np.linspace(0, 5, 50)))
    R = T[:, :3, :3]
    assert_allclose(
        np.einsum("nij,nkj->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )


def test_path_pairs_consecutive_like_evo():
    p = np.column_stack([np.arange(0.0, 25.0, 0.5), np.zeros(50), np.zeros(50)])
    assert path_pairs(p, 10.0) == [(0, 20), (20, 40)]


def test_theta_errors_of_a_constant_rate_error():
    t = np.linspace(0.0, 20.0, 2001)
    truth = ThetaSeries(t, 4.0 * t)  # 4 rad/s: R0 * 4 = 1 m/s at R0 = 0.25 m
    est = ThetaSeries(t, 4.0 * t * 1.01)
    c = compare_theta({"a": truth, "b": est}, truth, rolling_radius_m=0.25, delta_m=5.0)
    e = c.errors["b"]
    assert e.final_rad == pytest.approx(0.8, rel=1e-6)
    assert e.drift_m.mean == pytest.approx(0.05, rel=0.01)  # 1 % of 5 m
    assert c.errors["a"].rms_rad == 0.0
    assert c.difference_rad.max == pytest.approx(0.8, rel=1e-6)


def test_trajectories_side_by_side_without_truth():
    t = np.arange(0.0, 10.0, 0.01)
    c = compare_trajectories({"a": _wheel_path(t, seed=5), "b": _wheel_path(t, seed=5, drift=0.01)})
    assert c.errors == {} and c.difference_m.max == pytest.approx(1.0, abs=0.02)
