"""compare: registration, distances, pillars, drift on a synthetic car park with a known truth."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from vilma_opt.compare import compare_clouds, to_jsonable
from vilma_opt.compare.drift import drift_along_path
from vilma_opt.compare.geometry import apply_transform, invert, rigid_difference, rotation_angle_deg
from vilma_opt.compare.metrics import cloud_to_cloud, m3c2_distances
from vilma_opt.compare.pillars import consecutive_spacings, detect_vertical_features
from vilma_opt.compare.registration import agreement_between, register
from vilma_opt.config import CompareConfig, load_config
from vilma_opt.errors import ConfigError, DataError, InputFileError
from vilma_opt.io.text import read_transform
from vilma_opt.model import Cloud
from vilma_opt.testing import compare_scene as scene

T_TRUE = scene.rigid(35.0, 0.2, (12.0, -5.0, 1.5))  # like the simulator's T_tls_world


@pytest.fixture(scope="module")
def cloud_xyz():
    return scene.carpark(seed=1)


@pytest.fixture(scope="module")
def reference_xyz():
    return apply_transform(T_TRUE, scene.carpark(seed=2, noise_m=0.001))


@pytest.fixture(scope="module")
def both(cloud_xyz, reference_xyz):
    return register(cloud_xyz, reference_xyz, CompareConfig(backend="both"))


def test_open3d_registration_recovers_known_offset(both, cloud_xyz):
    """Within 2 mm (at the cloud centre) and 0.01 deg, from no hint at all."""
    o3d_result = both.backends[0]
    assert o3d_result.backend == "open3d"
    dt, dr = rigid_difference(o3d_result.T_reference_cloud, T_TRUE, cloud_xyz.mean(axis=0))
    assert dt < 0.002 and dr < 0.01
    assert o3d_result.fitness > 0.95 and o3d_result.rmse_m < 0.008


def test_kiss_icp_registration_recovers_known_offset_and_agrees(both, cloud_xyz):
    """KISS-ICP's point-to-point ICP on its voxel map: the same 2 mm / 0.01 deg bound here."""
    kiss = both.backends[1]
    assert kiss.backend == "kiss-icp"
    dt, dr = rigid_difference(kiss.T_reference_cloud, T_TRUE, cloud_xyz.mean(axis=0))
    assert dt < 0.002 and dr < 0.01
    assert both.agreement is not None and both.agreement.agree


def test_backends_reported_as_disagreeing_when_they_differ(both, cloud_xyz):
    a, b = both.backends
    centre = cloud_xyz.mean(axis=0)
    assert agreement_between(a, b, centre, CompareConfig()).agree
    strict = agreement_between(a, b, centre, CompareConfig(disagree_translation_m=1e-7))
    assert not strict.agree and strict.translation_m == both.agreement.translation_m


def test_initial_transform_replaces_coarse_step(cloud_xyz, reference_xyz):
    guess = T_TRUE.copy()
    guess[:3, 3] += (0.05, -0.04, 0.02)
    reg = register(cloud_xyz, reference_xyz, CompareConfig(), initial=guess)
    assert reg.coarse.method == "initial transform"
    dt, dr = rigid_difference(reg.T_reference_cloud, T_TRUE, cloud_xyz.mean(axis=0))
    assert dt < 0.002 and dr < 0.01


def test_align_first_metres_uses_only_that_window(cloud_xyz, reference_xyz):
    reg = register(cloud_xyz, reference_xyz, CompareConfig(align_first_m=6.0), initial=T_TRUE)
    assert reg.window_y_m == (0.0, 6.0)
    inside = np.count_nonzero((cloud_xyz[:, 1] >= 0) & (cloud_xyz[:, 1] <= 6.0))
    assert reg.n_window_points == inside
    dt, dr = rigid_difference(reg.T_reference_cloud, T_TRUE, cloud_xyz.mean(axis=0))
    assert dt < 0.005 and dr < 0.02


def test_align_first_metres_without_points_says_how_to_fix(cloud_xyz, reference_xyz):
    with pytest.raises(DataError, match="raise compare.align_first_m or set it to 0"):
        register(
            cloud_xyz + [0, 100.0, 0],
            reference_xyz,
            CompareConfig(align_first_m=1.0),
            initial=T_TRUE,
        )


def test_cloud_to_cloud_agrees_with_brute_force(cloud_xyz, reference_xyz):
    ref = apply_transform(invert(T_TRUE), reference_xyz)
    result = cloud_to_cloud(cloud_xyz, ref, overlap_distance_m=0.5)
    probe = np.random.default_rng(0).choice(len(cloud_xyz), 300, replace=False)
    brute = np.array([np.sqrt(np.min(np.sum((ref - p) ** 2, axis=1))) for p in cloud_xyz[probe]])
    assert_allclose(result.distance_m[probe], brute, rtol=1e-6, atol=1e-9)  # float32 storage
    d = result.distance_m.astype(np.float64)
    assert result.all.mean_m == pytest.approx(d.mean(), rel=1e-6)
    assert result.all.rms_m == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-6)
    assert result.all.p95_m == pytest.approx(np.percentile(d, 95), rel=1e-6)
    assert result.overlap_fraction == 1.0


def test_cloud_to_cloud_overlap_excludes_unseen_parts():
    ref = np.random.default_rng(0).random((1000, 3))
    cloud = np.vstack([ref[:500] + 1e-3, ref[:100] + [5.0, 0, 0]])
    r = cloud_to_cloud(cloud, ref, overlap_distance_m=0.5)
    assert r.overlap_fraction == pytest.approx(500 / 600)
    assert r.overlap.max_m < 0.01 and r.all.max_m > 3.0


def test_m3c2_sees_a_raised_floor_as_positive():
    pytest.importorskip("py4dgeo")
    ref = scene.carpark(seed=3, density_per_m2=60.0)
    cloud = scene.carpark(seed=4, density_per_m2=60.0)
    cloud[cloud[:, 2] < 0.05, 2] += 0.01  # the floor 1 cm higher: in front of the reference's
    cfg = CompareConfig(m3c2_core_spacing_m=1.0)
    m = m3c2_distances(cloud, ref, cfg)
    assert m.available
    floor = m.core_xyz[:, 2] < 0.05
    assert np.nanmedian(m.distance_m[floor]) == pytest.approx(0.01, abs=0.002)
    assert abs(np.nanmedian(m.distance_m[~floor])) < 0.002


def test_m3c2_turned_off_says_so(cloud_xyz):
    m = m3c2_distances(cloud_xyz, cloud_xyz, CompareConfig(m3c2=False))
    assert not m.available and "compare.m3c2 = false" in m.message


def test_reference_pillar_spacing_is_781(reference_xyz):
    """The paper's measure in the reference alone (moved upright by its known transform)."""
    feats = detect_vertical_features(
        apply_transform(invert(T_TRUE), reference_xyz), CompareConfig()
    )
    assert len(feats.pillars) == len(scene.pillar_centres())
    for p in feats.pillars:
        assert (
            min(np.hypot(p.centre_xy[0] - x, p.centre_xy[1] - y) for x, y in scene.pillar_centres())
            < 0.01
        )
        assert p.size_m == pytest.approx((0.6, 0.6), abs=0.01)
    spacings = consecutive_spacings(feats, CompareConfig())
    assert len(spacings) >= 2 * (scene.N_PILLARS - 1) * 2  # two rows, +y and -y faces
    assert_allclose([s.distance_m for s in spacings], scene.SPACING_M, atol=0.005)


def test_tilted_pillars_show_their_tilt():
    """Faces of pillars sheared by 1 deg (top towards +y): -1 deg on +y faces, +1 deg on -y."""
    feats = detect_vertical_features(scene.carpark(seed=5, pillar_tilt_deg=1.0), CompareConfig())
    tilts = {
        (round(f.normal_xy[0]), round(f.normal_xy[1])): [] for p in feats.pillars for f in p.faces
    }
    for p in feats.pillars:
        for f in p.faces:
            tilts[(round(f.normal_xy[0]), round(f.normal_xy[1]))].append(f.tilt_deg)
    assert_allclose(tilts[(0, 1)], -1.0, atol=0.05)
    assert_allclose(tilts[(0, -1)], 1.0, atol=0.05)
    assert_allclose(tilts[(1, 0)] + tilts[(-1, 0)], 0.0, atol=0.05)


def test_drift_recovers_injected_heading_drift():
    """Heading turning 1.5 mrad per metre after y = 5 m: dx(y) = -(1 - cos k t) / k, about
    -0.27 m at 24 m, recovered within 1 cm; heading and dy too; dz stays 0."""
    k, y0 = 0.0015, 5.0
    cloud = scene.carpark(seed=6)
    real = scene.heading_drift(scene.carpark(seed=7, noise_m=0.001), start_y_m=y0, rate_rad_per_m=k)
    # Straight-path cloud, curved reference: reference points are "where things really are".
    cfg = CompareConfig(drift_corridor_m=7.5)
    drift = drift_along_path(cloud, real, cfg, start_y_m=2.5)
    prof = drift.profile
    ok = (prof.y_m > 0.0) & (prof.y_m < 23.0)
    ex, ey = scene.expected_path(prof.y_m[ok], start_y_m=y0, rate_rad_per_m=k)
    assert np.all(np.isfinite(prof.dx_m[ok]))
    assert_allclose(prof.dx_m[ok], ex, atol=0.01)
    seen = ok & np.isfinite(prof.dy_m)  # dy is NaN in slices without a surface facing y
    assert seen.sum() >= 0.5 * ok.sum()
    assert_allclose(prof.dy_m[seen], (ey - prof.y_m[ok])[seen[ok]], atol=0.01)
    assert_allclose(prof.dz_m[ok], 0.0, atol=0.003)
    assert_allclose(
        np.radians(prof.heading_deg[ok]), k * np.clip(prof.y_m[ok] - y0, 0, None), atol=0.002
    )
    y_all = prof.y_m
    ex_all, _ = scene.expected_path(y_all, start_y_m=y0, rate_rad_per_m=k)
    change = np.max(
        np.abs(np.interp(y_all + 10.0, y_all, ex_all, right=np.nan) - ex_all)[
            y_all + 10.0 <= y_all[-1]
        ]
    )
    assert drift.summary.dx_max_change_10m_m == pytest.approx(change, abs=0.01)


def test_drift_follows_a_floor_step_in_dz():
    cloud = scene.carpark(seed=8)
    real = scene.carpark(seed=9, noise_m=0.001)
    real[real[:, 1] > 12.0, 2] += 0.04  # everything beyond 12 m stands 4 cm higher
    prof = drift_along_path(cloud, real, CompareConfig(), start_y_m=2.0).profile
    assert_allclose(prof.dz_m[prof.y_m < 10.5], 0.0, atol=0.003)
    assert_allclose(prof.dz_m[prof.y_m > 13.5], 0.04, atol=0.003)


def test_compare_clouds_end_to_end_and_json(cloud_xyz, reference_xyz):
    calls: list[tuple[str, float, float]] = []
    result = compare_clouds(
        Cloud.from_points(cloud_xyz),
        Cloud.from_points(reference_xyz),
        CompareConfig(m3c2=False),
        progress=lambda *c: calls.append(c),
    )
    # progress names each stage as it starts (the registration, the long first one, also its
    # steps: it sat at 0 % for seconds) and ends it full
    stages = list(dict.fromkeys(name for name, _, _ in calls))
    assert stages == ["registration", "distances", "m3c2", "pillars", "drift"]
    registration = [(d, t) for name, d, t in calls if name == "registration"]
    assert registration[0][0] == 0 and len(registration) >= 4
    for stage in stages:
        counts = [(d, t) for name, d, t in calls if name == stage]
        assert (
            all(b[0] >= a[0] for a, b in zip(counts, counts[1:])) and counts[-1][0] == counts[-1][1]
        )
    dt, dr = rigid_difference(result.registration.T_reference_cloud, T_TRUE, cloud_xyz.mean(axis=0))
    assert dt < 0.002 and dr < 0.01
    assert result.distances.overlap.median_m < 0.06  # set by the reference spacing (8 cm)
    s = result.pillars.summary
    assert s.n_pairs >= 4
    assert abs(s.mean_error_m) < 0.003 and s.rms_error_m < 0.005 and s.ratio_n > 1500
    assert result.drift.summary.dx_max_abs_m < 0.01
    text = json.dumps(to_jsonable(result), allow_nan=False)
    data = json.loads(text)
    assert "distance_m" not in data["distances"]  # per-point arrays stay out
    assert data["pillars"]["pairs"][0]["error_m"] == pytest.approx(result.pillars.pairs[0].error_m)
    assert set(result.timing_s) == {"registration", "distances", "m3c2", "pillars", "drift"}


def test_too_few_points_is_a_data_error():
    with pytest.raises(DataError, match="too few points to compare"):
        compare_clouds(
            Cloud.from_points(np.zeros((10, 3))),
            Cloud.from_points(np.zeros((10, 3))),
            CompareConfig(),
        )


def test_rotation_angle_is_accurate_near_zero():
    T = scene.rigid(1e-4, 0.0, (0, 0, 0))
    assert rotation_angle_deg(T[:3, :3]) == pytest.approx(1e-4, rel=1e-6)


def test_read_transform_accepts_simulator_format_and_names_problems(tmp_path):
    good = tmp_path / "t.txt"
    good.write_text("# T_tls_world\n" + "\n".join(" ".join(map(str, r)) for r in T_TRUE))
    assert_allclose(read_transform(good), T_TRUE)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0\n0 1 0\n0 0 1\n")
    with pytest.raises(InputFileError, match=r"bad\.txt: expected 4 rows of 4 numbers"):
        read_transform(bad)
    skew = tmp_path / "skew.txt"
    skew.write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputFileError, match="not a rotation matrix"):
        read_transform(skew)
    with pytest.raises(InputFileError, match="file not found"):
        read_transform(tmp_path / "none.txt")


@pytest.mark.parametrize(
    "override, phrase",
    [
        ("compare.icp_voxels_m=[0.05, 0.1]", "coarse to fine"),
        ("compare.kiss_voxels_m=[]", "one or more voxel sizes"),
        ("compare.pillar_min_size_m=3.0", "pillar_min_size_m < pillar_max_size_m"),
        ("compare.drift_step_m=5.0", "drift_step_m must not exceed drift_slice_m"),
        ("compare.backend='open3D'", "open3d"),
        ("compare.m3c2_normal_radii_m=[0.0]", "radii"),
    ],
)
def test_compare_config_rejects_bad_values(override, phrase):
    with pytest.raises(ConfigError, match=phrase):
        load_config(None, [override])


def test_open3d_only_by_default():
    assert CompareConfig().backend.value == "open3d" and not math.isnan(
        CompareConfig().coarse_voxel_m
    )


def test_coarse_alignment_is_not_fooled_by_a_repeating_pillar_grid():
    """A simulated case that once failed (tests/data/carpark_repeating_grid.npz: a slope-heading
    cloud of the simulated car park and its simulated 8-station TLS survey, voxelised to 0.15 m,
    in cm): FPFH + RANSAC alone held only aliases of the 7.81 m pillar grid and aligned the cloud
    two bays (15.6 m) off. The exhaustive yaw search by occupancy correlation finds the true pose;
    ICP then settles it."""
    from pathlib import Path

    data = np.load(Path(__file__).parents[1] / "data" / "carpark_repeating_grid.npz")
    cloud, reference = data["cloud_cm"] / 100.0, data["reference_cm"] / 100.0
    truth = data["T_reference_cloud"]
    reg = register(cloud, reference, CompareConfig())
    dt, dr = rigid_difference(reg.coarse.T_reference_cloud, truth, cloud.mean(axis=0))
    assert dt < 0.5 and dr < 1.0
    dt, dr = rigid_difference(reg.T_reference_cloud, truth, cloud.mean(axis=0))
    assert dt < 0.03 and dr < 0.05
