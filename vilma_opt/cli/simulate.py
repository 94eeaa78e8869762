"""``vilma-opt simulate``: a simulated capture with its ground truth and a TLS reference."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from ..config import CloudFormat
from .common import (
    ConfigOpt,
    OutOpt,
    SetOpt,
    StageTimer,
    VerboseOpt,
    guarded,
    print_summary,
    progress,
    resolve_config,
    write_resolved_config,
)


class CaptureFormat(str, Enum):
    NPZ = "npz"
    E57 = "e57"


SceneOpt = Annotated[
    Optional[str],
    typer.Option(
        "--scene",
        help="Built-in scene (carpark, carpark-empty, hallway, yard) or a scene .toml or mesh "
        "file (.ply .obj ...). "
        "Default: simulate.scene.",
    ),
]
DurationOpt = Annotated[
    Optional[float],
    typer.Option("--duration", help="Seconds to simulate (default: simulate.duration_s)."),
]
SeedOpt = Annotated[
    Optional[int], typer.Option("--seed", help="Random seed (default: simulate.seed).")
]
BeamsOpt = Annotated[
    Optional[int],
    typer.Option(
        "--beams", help="Beams per profile (default: device.beams_per_profile, the Faro's 8534)."
    ),
]
CaptureFormatOpt = Annotated[
    Optional[list[CaptureFormat]],
    typer.Option(
        "--capture-format", help="Capture files to write (repeatable; default: npz and e57)."
    ),
]
CloudFormatOpt = Annotated[
    Optional[list[CloudFormat]],
    typer.Option(
        "--cloud-format",
        help="Formats of truth_cloud and tls_reference (repeatable; default: simulate.cloud_formats).",
    ),
]


def _overrides(
    sets: Optional[list[str]],
    scene: Optional[str],
    duration: Optional[float],
    seed: Optional[int],
    beams: Optional[int],
) -> list[str]:
    out = list(sets or [])
    if scene is not None:
        out.append(f"simulate.scene={json.dumps(scene)}")  # a JSON string is a TOML basic string
    if duration is not None:
        out.append(f"simulate.duration_s={duration!r}")
    if seed is not None:
        out.append(f"simulate.seed={seed}")
    if beams is not None:
        out.append(f"device.beams_per_profile={beams}")
    return out


@guarded
def simulate_command(
    scene: SceneOpt = None,
    duration: DurationOpt = None,
    seed: SeedOpt = None,
    beams: BeamsOpt = None,
    capture_format: CaptureFormatOpt = None,
    cloud_format: CloudFormatOpt = None,
    out: OutOpt = Path("simulation"),
    config: ConfigOpt = None,
    set_: SetOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Simulate the rolling scanner in a scene: capture, ground truth and a TLS reference.

    Writes capture.npz / capture.e57, truth_theta.csv (world theta at each profile's zenith
    instant), truth_theta_floor.csv (floor-relative theta), truth_theta_full.csv and
    truth_trajectory.tum (full rate), truth_cloud.*, tls_reference.* with tls_transform.json /
    .txt (T_tls_world), config.toml and simulation.json. Nothing is published if a step fails.
    """
    from ..simulate import simulate

    cfg = resolve_config(config, _overrides(set_, scene, duration, seed, beams))
    captures = list(dict.fromkeys(capture_format or list(CaptureFormat)))
    clouds = list(dict.fromkeys(cloud_format or list(cfg.simulate.cloud_formats)))
    with progress("simulating") as update:
        sim = simulate(cfg.simulate, cfg.device, progress=update)
    timer = StageTimer()
    files = _write_outputs(out, sim, cfg, captures, clouds, timer)
    print_summary(f"simulated {sim.scene.name} -> {out}", _summary_rows(sim, timer, files))


def _write_outputs(
    out: Path, sim: Any, cfg: Any, captures: list, clouds: list, timer: StageTimer
) -> list[str]:
    from ..io import write_capture, write_cloud, write_theta, write_trajectory
    from ..io.atomic import StagedOutputDir, atomic_path, write_json

    names: list[str] = []

    def path(name: str) -> Path:
        names.append(name)
        return stage.path(name)

    with StagedOutputDir(out) as stage:
        for fmt in captures:
            with timer(f"write capture.{fmt.value}"):
                write_capture(path(f"capture.{fmt.value}"), sim.capture)
        with timer("write truth"):
            write_theta(path("truth_theta.csv"), sim.theta_truth)
            write_theta(path("truth_theta_floor.csv"), sim.theta_floor_truth)
            write_theta(path("truth_theta_full.csv"), sim.theta_truth_full)
            write_trajectory(path("truth_trajectory.tum"), sim.trajectory)
        for fmt in clouds:
            with timer(f"write clouds .{fmt.value}"):
                write_cloud(path(f"truth_cloud.{fmt.value}"), sim.truth_cloud, cfg.output)
                write_cloud(path(f"tls_reference.{fmt.value}"), sim.tls_reference, cfg.output)
        _write_transform(path("tls_transform.txt"), path("tls_transform.json"), sim, atomic_path)
        write_resolved_config(path("config.toml"), cfg)
        files = sorted([*names, "simulation.json"])
        report = _report(sim, cfg, timer, files)
        write_json(path("simulation.json"), report)
    return files


def _write_transform(txt: Path, js: Path, sim: Any, atomic_path: Any) -> None:
    import numpy as np

    from ..io.atomic import write_json

    T = sim.T_tls_world
    with atomic_path(txt) as tmp:
        np.savetxt(
            tmp, T, fmt="%.12f", header="T_tls_world (4x4): p_tls = T_tls_world @ [p_world, 1]"
        )
    payload = {
        "T_tls_world": T.tolist(),
        "meaning": "p_tls = T_tls_world @ [x, y, z, 1] of a world point; world = the capture's frame",
        "stations_world_xyz_m": sim.tls_stations_xyz.tolist(),
    }
    write_json(js, payload)


def _report(sim: Any, cfg: Any, timer: StageTimer, files: list[str]) -> dict:
    from .. import __version__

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
        "timing_s": {k: round(v, 3) for k, v in {**sim.timing_s, **timer.seconds}.items()},
        "files": files,
    }


def _summary_rows(sim: Any, timer: StageTimer, files: list[str]) -> list[tuple[str, str]]:
    cap = sim.capture
    theta = sim.theta_truth.theta_rad
    seconds = {**sim.timing_s, **timer.seconds}
    return [
        ("scene", f"{sim.scene.name} ({sim.scene.source})"),
        ("profiles x beams", f"{cap.n_profiles:,} x {cap.n_beams:,}"),
        ("valid beams", f"{cap.n_valid:,} ({100 * (1 - cap.invalid_fraction):.1f} %)"),
        (
            "rolled",
            f"{sim.distance_rolled_m:.2f} m, {(theta[-1] - theta[0]) / 6.283185307179586:.2f} turns",
        ),
        ("truth cloud", f"{len(sim.truth_cloud):,} points"),
        (
            "TLS reference",
            f"{len(sim.tls_reference):,} points from {len(sim.tls_stations_xyz)} stations",
        ),
        ("time", ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items())),
        ("files", ", ".join(files)),
    ]
