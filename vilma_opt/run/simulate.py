"""``vilma-opt simulate`` and ``vilma-opt demo`` as library calls: a simulated capture with its
ground truth and a TLS reference, to a folder; the demo also refines it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import __version__
from ..config import CloudFormat, VilmaConfig
from ..io import write_capture, write_cloud, write_theta, write_trajectory
from ..io.atomic import StagedOutputDir, write_json
from ..io.fingerprint import content_fingerprint
from ..io.text import write_transform
from ..numerics import ProgressFn
from . import provenance
from .folder import Inputs, StageTimer, output_dir, write_resolved_config
from .refine import refine_to_folder
from .theta import StageProgress, ThetaRun, stage_progress

CAPTURE_FORMATS = ("npz", "e57")


@dataclass(frozen=True, eq=False)
class SimulationRun:
    simulation: Any  # vilma_opt.simulate.Simulation
    seconds: dict[str, float]  # the simulator's stages and the writing
    files: list[str]


def simulate_folder(
    out_dir: str | Path,
    config: VilmaConfig,
    *,
    capture_formats: Sequence[str] = CAPTURE_FORMATS,
    cloud_formats: Sequence[CloudFormat] | None = None,
    progress: ProgressFn | None = None,
    inputs: Inputs | None = None,
) -> SimulationRun:
    """Simulate ``config.simulate`` and write capture.npz / capture.e57, truth_theta.csv (world
    theta at each profile's zenith instant), truth_theta_floor.csv (floor-relative theta),
    truth_theta_full.csv and truth_trajectory.tum (full rate), truth_cloud.*, tls_reference.*
    with tls_transform.json / .txt (T_tls_world), config.toml and simulation.json. Nothing is
    published if a step fails. ``inputs``: the files the caller read (``{"--config": path}``),
    never replaced."""
    from ..simulate import simulate

    captures = list(dict.fromkeys(capture_formats))
    clouds = list(dict.fromkeys(cloud_formats or list(config.simulate.cloud_formats)))
    known = [f"capture.{fmt}" for fmt in captures] + ["config.toml", "simulation.json"]
    stage = output_dir(out_dir, "simulate", inputs, known)
    sim = simulate(config.simulate, config.device, progress=progress)
    timer = StageTimer()
    files = _write_outputs(stage, sim, config, captures, clouds, timer)
    return SimulationRun(sim, {**sim.timing_s, **timer.seconds}, files)


@dataclass(frozen=True, eq=False)
class DemoRun:
    simulation: Any  # vilma_opt.simulate.Simulation
    run: ThetaRun
    report: dict[str, Any]  # refine's report.json


def demo(
    out_dir: str | Path,
    config: VilmaConfig,
    *,
    progress: StageProgress | None = None,
    inputs: Inputs | None = None,
) -> DemoRun:
    """Simulate ``config.simulate`` (DIR/capture.npz with its truth) and refine it (DIR/refine/,
    with refine.png as ``vilma-opt refine`` draws it).
    ``inputs``: the files the caller read (``{"--config": path}``), never replaced."""
    from ..simulate import simulate

    top = output_dir(out_dir, None, inputs, ["capture.npz", "truth_theta.csv"])
    out = top.out_dir
    sim = simulate(
        config.simulate,
        config.device,
        progress=stage_progress(progress, "simulate"),
    )
    with top as stage:
        write_capture(stage.path("capture.npz"), sim.capture)
        write_theta(stage.path("truth_theta_floor.csv"), sim.theta_floor_truth)
        write_theta(stage.path("truth_theta.csv"), sim.theta_truth)
    npz = top.final_path("capture.npz")
    capture = (str(npz), content_fingerprint(npz))
    with output_dir(out / "refine", "refine", inputs, ["config.toml"]) as stage:
        run, report = refine_to_folder(
            sim.capture, stage, config, progress=progress, capture=capture, plots=True
        )
    return DemoRun(sim, run, report)


def _write_outputs(
    stage: StagedOutputDir, sim: Any, cfg: Any, captures: list, clouds: list, timer: StageTimer
) -> list[str]:
    names: list[str] = []

    def path(name: str) -> Path:
        names.append(name)
        return stage.path(name)

    with stage:
        for fmt in captures:
            with timer(f"write capture.{fmt}"):
                write_capture(path(f"capture.{fmt}"), sim.capture)
        with timer("write truth"):
            write_theta(path("truth_theta.csv"), sim.theta_truth)
            write_theta(path("truth_theta_floor.csv"), sim.theta_floor_truth)
            write_theta(path("truth_theta_full.csv"), sim.theta_truth_full)
            write_trajectory(path("truth_trajectory.tum"), sim.trajectory)
        for fmt in clouds:
            with timer(f"write clouds .{fmt.value}"):
                write_cloud(path(f"truth_cloud.{fmt.value}"), sim.truth_cloud, cfg.output)
                write_cloud(path(f"tls_reference.{fmt.value}"), sim.tls_reference, cfg.output)
        _write_transform(path("tls_transform.txt"), path("tls_transform.json"), sim)
        write_resolved_config(path("config.toml"), cfg)
        files = sorted([*names, "simulation.json"])
        report = _report(sim, cfg, timer, files)
        fingerprints = {
            str(stage.final_path(f"capture.{fmt}")): content_fingerprint(
                stage.path(f"capture.{fmt}")
            )
            for fmt in captures
        }
        theta_files = ["truth_theta.csv", "truth_theta_floor.csv", "truth_theta_full.csv"]
        report[provenance.SECTION] = provenance.provenance(stage, fingerprints, theta_files)
        write_json(path("simulation.json"), report)
    return files


def _write_transform(txt: Path, js: Path, sim: Any) -> None:
    T = sim.T_tls_world
    write_transform(txt, T)  # plain 4x4 for CloudCompare's -APPLY_TRANS; the meaning is below
    payload = {
        "T_tls_world": T.tolist(),
        "meaning": "p_tls = T_tls_world @ [x, y, z, 1] of a world point; world = the capture's frame",
        "txt": "tls_transform.txt holds T_tls_world as 4 lines of 4 numbers (CloudCompare "
        "-APPLY_TRANS tls_transform.txt moves truth_cloud onto tls_reference)",
        "stations_world_xyz_m": sim.tls_stations_xyz.tolist(),
    }
    write_json(js, payload)


def _report(sim: Any, cfg: Any, timer: StageTimer, files: list[str]) -> dict:
    cap = sim.capture
    theta = sim.theta_truth.theta_rad
    return {
        "vilma_opt_version": __version__,
        "scene": sim.scene.name,
        "scene_source": sim.scene.source,
        "seed": sim.seed,
        "duration_s": cfg.simulate.duration_s,
        "profiles": cap.n_profiles,
        "beams_per_profile": cap.n_beams,
        "valid_beams": cap.n_valid,
        "invalid_fraction": round(cap.invalid_fraction, 6),
        "mixed_pixels": int(sim.mixed_pixel.sum()),
        "spurious_returns": int(sim.spurious_return.sum()),
        "truth_cloud_points": len(sim.truth_cloud),
        "tls_points": len(sim.tls_reference),
        "tls_stations": len(sim.tls_stations_xyz),
        "distance_rolled_m": round(sim.distance_rolled_m, 4),
        "turns": round(float(theta[-1] - theta[0]) / (2 * 3.141592653589793), 4),
        "rolling_radius_m": cfg.device.rolling_radius_m,
        "ptf_floor_distance_m": cfg.device.ptf_floor_distance_m,
        "true_device": _true_device(sim.true_device),
        "timing_s": {k: round(v, 3) for k, v in {**sim.timing_s, **timer.seconds}.items()},
        "files": files,
    }


def _true_device(device: Any) -> dict[str, float]:
    """The device the beams were traced with (config + simulate.device_error): the truth a
    self-calibration recovers; rolling_radius_m and ptf_floor_distance_m above are the config's."""
    return {
        "rolling_radius_m": device.rolling_radius_m,
        "distance_per_turn_m": device.distance_per_turn_m,
        "ptf_floor_distance_m": device.ptf_floor_distance_m,
        "sensor_offset_m": device.sensor_offset_m,
        "zenith_offset_deg": device.zenith_offset_deg,
        "scan_plane_tilt_deg": device.scan_plane_tilt_deg,
    }
