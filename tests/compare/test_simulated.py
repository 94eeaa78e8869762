"""compare on the simulator's car park: the truth cloud against the simulated TLS survey."""

from __future__ import annotations

import numpy as np
import pytest

from vilma_opt.compare.geometry import apply_transform, rigid_difference
from vilma_opt.compare.pillars import consecutive_spacings, detect_vertical_features
from vilma_opt.compare.registration import register
from vilma_opt.config import CompareConfig, load_config
from vilma_opt.simulate import simulate


def _sim(duration_s: float, beams: int, stations: int, step_deg: float):
    cfg = load_config(
        None,
        [
            f"simulate.duration_s={duration_s}",
            f"device.beams_per_profile={beams}",
            f"simulate.tls.stations={stations}",
            f"simulate.tls.angular_step_deg={step_deg}",
        ],
    )
    return simulate(cfg.simulate, cfg.device)


@pytest.fixture(scope="module")
def small_sim():
    return _sim(4.0, 500, 2, 0.5)


def _check(sim, backend: str):
    truth = sim.truth_cloud.points_xyz
    reg = register(truth, sim.tls_reference.points_xyz, CompareConfig(backend=backend))
    # Open3D (point-to-plane): the 2 mm / 0.01 deg. KISS-ICP is point-to-point on its
    # voxel map's sampled points, which leaves a few millimetres of bias on these surveys.
    bounds = {"open3d": (0.002, 0.01), "kiss-icp": (0.005, 0.02)}
    for b in reg.backends:
        dt, dr = rigid_difference(b.T_reference_cloud, sim.T_tls_world, truth.mean(axis=0))
        assert dt < bounds[b.backend][0] and dr < bounds[b.backend][1], (b.backend, dt, dr)
    return reg


def test_registration_recovers_the_tls_transform(small_sim):
    _check(small_sim, "open3d")


def test_tls_pillar_spacing_is_781(small_sim):
    ref_world = apply_transform(
        np.linalg.inv(small_sim.T_tls_world), small_sim.tls_reference.points_xyz
    )
    spacings = consecutive_spacings(
        detect_vertical_features(ref_world, CompareConfig()), CompareConfig()
    )
    assert spacings
    np.testing.assert_allclose([s.distance_m for s in spacings], 7.81, atol=0.005)


@pytest.mark.slow
def test_ten_second_carpark_both_backends_and_pillars():
    sim = _sim(10.0, 2000, 8, 0.25)
    reg = _check(sim, "both")
    assert reg.agreement is not None
    ref = apply_transform(reg.T_cloud_reference, sim.tls_reference.points_xyz)
    spacings = consecutive_spacings(detect_vertical_features(ref, CompareConfig()), CompareConfig())
    # A pillar the survey barely saw is not detected; its neighbours then pair across it (15.62 m).
    d = np.array([s.distance_m for s in spacings])
    k = np.round(d / 7.81)
    assert np.count_nonzero(k == 1) >= 4
    np.testing.assert_allclose(d, 7.81 * k, atol=0.005)
