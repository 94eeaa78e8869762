"""The whole simulation: determinism, the TLS reference, and the ``simulate`` command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from vilma_opt.cli.main import app
from vilma_opt.config import load_config
from vilma_opt.io import read_capture, read_cloud, read_theta, read_trajectory
from vilma_opt.testing.simulated import carpark, config, run

TINY = ("simulate.duration_s=1.0", "device.beams_per_profile=300")


def test_deterministic_for_a_seed():
    a = run(*TINY, "simulate.seed=7", scene=carpark())
    b = run(*TINY, "simulate.seed=7", scene=carpark())
    c = run(*TINY, "simulate.seed=8", scene=carpark())
    for name in ("range_m", "intensity", "valid"):
        np.testing.assert_array_equal(getattr(a.capture, name), getattr(b.capture, name))
    np.testing.assert_array_equal(a.truth_cloud.points_xyz, b.truth_cloud.points_xyz)
    np.testing.assert_array_equal(a.tls_reference.points_xyz, b.tls_reference.points_xyz)
    np.testing.assert_array_equal(a.theta_truth_full.theta_rad, b.theta_truth_full.theta_rad)
    assert not np.array_equal(np.nan_to_num(a.capture.range_m), np.nan_to_num(c.capture.range_m))


def test_truth_series_and_trajectory_agree():
    """theta at the profile instants is the full-rate series there; the TUM trajectory is the
    sensor pose; the floor-relative series differs by the floor's tilt only."""
    sim = run(*TINY, "simulate.duration_s=3.0", scene=carpark())
    assert np.array_equal(sim.theta_truth.t_s, sim.capture.zenith_t_s())
    full = sim.theta_truth_full
    np.testing.assert_allclose(
        full.interpolate(sim.theta_truth.t_s), sim.theta_truth.theta_rad, atol=1e-5
    )
    tilt = sim.motion.state(sim.theta_truth.t_s).tilt_rad
    np.testing.assert_allclose(
        sim.theta_truth.theta_rad - sim.theta_floor_truth.theta_rad, tilt, atol=1e-12
    )
    traj = sim.trajectory
    np.testing.assert_allclose(traj.positions_xyz, sim.motion.state(traj.t_s).sensor_xyz)


def test_tls_reference_is_a_rigidly_offset_survey_of_the_scene():
    """Moved back by T_tls_world, TLS points lie on the scene's surfaces (5 mm: 1 mm noise);
    in its own frame the survey is metres and tens of degrees away from the world frame."""
    cfg = config(*TINY, "simulate.tls.stations=3", "simulate.tls.angular_step_deg=1.0")
    sim = run(
        *TINY, "simulate.tls.stations=3", "simulate.tls.angular_step_deg=1.0", scene=carpark()
    )
    T = sim.T_tls_world
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.linalg.det(
        T[:3, :3]
    ) == pytest.approx(1.0)
    assert np.linalg.norm(T[:3, 3]) > 2.0 and np.degrees(np.arccos(T[0, 0])) > 10.0
    world = (sim.tls_reference.points_xyz - T[:3, 3]) @ T[:3, :3]
    d = sim.scene.distance_to_surface_m(world)
    assert np.quantile(d, 0.999) < 5 * cfg.simulate.tls.range_noise_m
    assert len(sim.tls_stations_xyz) == 3
    assert np.all(sim.tls_stations_xyz[:, 2] == pytest.approx(cfg.simulate.tls.height_m, abs=0.1))


def test_wheel_leaving_the_floor_is_a_config_error(tmp_path):
    from vilma_opt.errors import ConfigError
    from vilma_opt.simulate.scene import load_scene

    (tmp_path / "tiny.toml").write_text("[floor]\nx_m = [-2.0, 2.0]\ny_m = [-1.0, 2.0]\n")
    with pytest.raises(ConfigError, match="leaves the floor of scene 'tiny'"):
        run(*TINY, "simulate.duration_s=5.0", scene=load_scene(tmp_path / "tiny.toml"))


runner = CliRunner()
CLI_TINY = [
    "--beams",
    "120",
    "--duration",
    "1.5",
    "--seed",
    "3",
    "--set",
    "simulate.tls.stations=2",
    "--set",
    "simulate.tls.angular_step_deg=3",
]


def test_cli_simulate_writes_every_output_and_they_round_trip(tmp_path):
    out = tmp_path / "sim"
    result = runner.invoke(
        app,
        [
            "simulate",
            "--scene",
            "carpark",
            *CLI_TINY,
            "--cloud-format",
            "ply",
            "--cloud-format",
            "laz",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    expected = {
        "capture.npz",
        "capture.e57",
        "truth_theta.csv",
        "truth_theta_floor.csv",
        "truth_theta_full.csv",
        "truth_trajectory.tum",
        "truth_cloud.ply",
        "truth_cloud.laz",
        "tls_reference.ply",
        "tls_reference.laz",
        "tls_transform.txt",
        "tls_transform.json",
        "config.toml",
        "simulation.json",
    }
    assert expected == {p.name for p in out.iterdir()}
    cfg = load_config(out / "config.toml")
    assert (
        cfg.device.beams_per_profile == 120
        and cfg.simulate.seed == 3
        and cfg.simulate.duration_s == 1.5
    )
    sim = run(
        *TINY,
        "device.beams_per_profile=120",
        "simulate.duration_s=1.5",
        "simulate.seed=3",
        "simulate.tls.stations=2",
        "simulate.tls.angular_step_deg=3",
        scene=carpark(),
    )
    native = read_capture(out / "capture.npz")
    np.testing.assert_array_equal(native.range_m, sim.capture.range_m)
    e57 = read_capture(out / "capture.e57", cfg)
    np.testing.assert_array_equal(e57.valid, sim.capture.valid)
    np.testing.assert_allclose(
        e57.range_m[e57.valid], sim.capture.range_m[sim.capture.valid], atol=1e-9
    )
    theta = read_theta(out / "truth_theta.csv")
    np.testing.assert_allclose(theta.theta_rad, sim.theta_truth.theta_rad, atol=1e-11)
    assert len(read_theta(out / "truth_theta_full.csv")) == len(sim.theta_truth_full)
    traj = read_trajectory(out / "truth_trajectory.tum")
    np.testing.assert_allclose(traj.positions_xyz, sim.trajectory.positions_xyz, atol=1e-8)
    for suffix in ("ply", "laz"):
        assert len(read_cloud(out / f"truth_cloud.{suffix}")) == len(sim.truth_cloud)
        assert len(read_cloud(out / f"tls_reference.{suffix}")) == len(sim.tls_reference)
    T = np.array(json.loads((out / "tls_transform.json").read_text())["T_tls_world"])
    np.testing.assert_allclose(T, sim.T_tls_world)
    np.testing.assert_allclose(np.loadtxt(out / "tls_transform.txt"), sim.T_tls_world)
    report = json.loads((out / "simulation.json").read_text())
    assert report["profiles"] == sim.capture.n_profiles and report["seed"] == 3
    assert report["truth_cloud_points"] == len(sim.truth_cloud)
    assert set(report["timing_s"]) >= {"motion", "scan", "tls"}


def test_cli_simulates_the_new_builtin_scenes(tmp_path):
    """``vilma-opt simulate --scene yard`` (and carpark-empty) run; the report counts the
    spurious returns beside the mixed pixels."""
    for name in ("yard", "carpark-empty"):
        out = tmp_path / name
        result = runner.invoke(
            app,
            ["simulate", "--scene", name, *CLI_TINY, "--capture-format", "npz", "--out", str(out)],
        )
        assert result.exit_code == 0, result.output
        report = json.loads((out / "simulation.json").read_text())
        assert report["scene"] == name and report["spurious_returns"] >= 0
        assert report["valid_beams"] > 0


def test_cli_bad_scene_fails_in_one_line_and_publishes_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[floor]\nx_m = [-1.0, 1.0]\ny_m = [-1.0, 1.0]\ncolour = 3\n")
    out = tmp_path / "sim"
    result = runner.invoke(app, ["simulate", "--scene", str(bad), *CLI_TINY, "--out", str(out)])
    assert result.exit_code == 2
    assert "bad.toml: invalid scene: floor.colour: unknown key" in result.output
    assert not out.exists() or not any(p for p in out.iterdir() if not p.name.startswith("."))
    result = runner.invoke(app, ["simulate", "--beams", "2", "--out", str(out)])
    assert result.exit_code == 2 and "beams_per_profile" in result.output
