"""``vilma-opt estimate`` (the paper's theta) and ``vilma-opt reconstruct`` (Eq. 8 and Sec. 3.3)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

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

CaptureArg = Annotated[Path, typer.Argument(help="Capture (.e57 .npz .bag ROS2 folder).")]


class StartOpt(str, Enum):
    ZERO = "zero"
    DETECT = "detect"


class ModeOpt(str, Enum):
    PAPER = "paper"
    PER_POINT = "per-point"


@guarded(kernels=True)
def estimate_command(
    capture: CaptureArg,
    out: OutOpt,
    start: Annotated[
        StartOpt | None,
        typer.Option(
            "--start",
            help="zero: the paper's theta(0) = 0 (zenith up); detect: from the first profiles "
            "(default: estimate.initial_phase).",
        ),
    ] = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Estimate theta(t) from the scan data alone, as the paper does it (Sec. 3.2).

    Writes theta.csv (t,theta per profile, at its zenith beam's time), estimate.json (what was
    patched, where the floor was not seen) and config.toml.
    """
    from ..config import InitialPhase
    from ..estimate import estimate_source
    from ..io import open_source, write_theta
    from ..io.atomic import StagedOutputDir, atomic_path

    cfg = resolve_config(config, set_)
    if start is not None:
        cfg = cfg.model_copy(
            update={
                "estimate": cfg.estimate.model_copy(
                    update={"initial_phase": InitialPhase(start.value)}
                )
            }
        )
    timer = StageTimer()
    with timer("read"):
        src = open_source(capture, cfg)  # native .npz: read chunk by chunk while estimating
    with timer("estimate"), progress("estimating theta") as update:
        est = estimate_source(src, cfg.device, cfg.estimate, progress=update)
    diagnostics = est.diagnostics() | {"capture": str(capture), "seconds": timer.seconds}
    with StagedOutputDir(out) as stage:
        write_theta(stage.path("theta.csv"), est.theta)
        with atomic_path(stage.path("estimate.json")) as tmp:
            tmp.write_text(json.dumps(diagnostics, indent=2), encoding="utf-8")
        write_resolved_config(stage.path("config.toml"), cfg)
    print_summary(
        f"theta of {capture} -> {out}",
        [
            ("profiles", f"{est.n_profiles:,}"),
            ("turns", f"{diagnostics['turns']:.2f}"),
            (
                "theta",
                f"{diagnostics['theta_start_rad']:.3f} .. {diagnostics['theta_end_rad']:.3f} rad",
            ),
            ("runs (U upright, D upside down)", diagnostics["run_phases"][:60]),
            ("no floor seen", f"{diagnostics['no_floor_profiles']:,} profiles"),
            (
                "patched",
                f"{diagnostics['patched_profiles']:,} profiles ({100 * diagnostics['patched_fraction']:.1f} %)",
            ),
            (
                "start",
                f"{est.initial_phase.value}{'' if est.start_upright else ' (first profile not upright)'}",
            ),
        ],
    )


@guarded(kernels=True)
def reconstruct_command(
    capture: CaptureArg,
    theta: Annotated[
        Path, typer.Option("--theta", help="theta CSV (t,theta), e.g. from estimate.")
    ],
    out: OutOpt,
    mode: Annotated[
        ModeOpt | None,
        typer.Option(
            "--mode", help="paper: one theta per profile; per-point: at each beam's time."
        ),
    ] = None,
    filter_: Annotated[
        bool | None,
        typer.Option(
            "--filter/--no-filter", help="Apply the Sec. 3.3 filters (default: filter.enabled)."
        ),
    ] = None,
    states: Annotated[
        Optional[Path],
        typer.Option(
            "--states",
            help="slope_states.csv of refine --model slope-heading: place the points with its pitch, "
            "roll, heading, drift and elevation (per point; --theta must be the same run's theta.csv).",
        ),
    ] = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Turn a capture and its theta into a 3D cloud with the paper's Eq. 8 and filters (Sec. 3.3).

    Writes cloud.<format> for every output.cloud_formats, trajectory.tum (the sensor poses at
    theta's instants), reconstruct.json and config.toml. With --states the slope-heading model
    places the points (and the poses) instead of Eq. 8.
    """
    from ..config import ReconstructMode
    from ..errors import ConfigError, InputFileError
    from ..io import open_source, read_theta, write_trajectory
    from ..io.atomic import StagedOutputDir, atomic_path
    from ..pipeline import open_cloud_writers, scratch_dir, stream_cloud
    from ..reconstruct import trajectory_from_theta

    cfg = resolve_config(config, set_)
    if mode is not None:
        cfg = cfg.model_copy(
            update={
                "reconstruct": cfg.reconstruct.model_copy(
                    update={"mode": ReconstructMode(mode.value)}
                )
            }
        )
    if filter_ is not None:
        cfg = cfg.model_copy(update={"filter": cfg.filter.model_copy(update={"enabled": filter_})})
    timer = StageTimer()
    with timer("read"):
        src = open_source(capture, cfg)  # native .npz: read chunk by chunk below
        series = read_theta(theta)
    t0, t1 = src.profile_t_s[0], src.profile_t_s[-1]
    if series.t_s[-1] < t0 or series.t_s[0] > t1:
        raise InputFileError(
            theta,
            f"theta covers {series.t_s[0]:.3f} .. {series.t_s[-1]:.3f} s but the capture runs "
            f"{t0:.3f} .. {t1:.3f} s: not the theta of this capture",
        )
    slope_model = None
    if states is not None:
        from ..slope import read_states_csv

        if mode is not None and mode.value != ReconstructMode.PER_POINT.value:
            raise ConfigError("--states places every point at its own time: use --mode per-point (or leave it out)")
        slope_model = read_states_csv(states, series, cfg.device)
        cfg = cfg.model_copy(update={"reconstruct": cfg.reconstruct.model_copy(
            update={"mode": ReconstructMode.PER_POINT})})
    names = [f"cloud.{fmt.value}" for fmt in cfg.output.cloud_formats]
    with StagedOutputDir(out) as stage:
        writers = open_cloud_writers(stage, series, cfg)
        try:
            with timer("reconstruct"), progress("reconstructing") as update:
                counts = stream_cloud(
                    src, series, cfg, writers, work_dir=scratch_dir(stage), mode=cfg.reconstruct.mode,
                    chunk_profiles=cfg.reconstruct.chunk_profiles, progress=update, slope_model=slope_model,
                )
        except BaseException:
            for w in writers:
                w.abort()
            raise
        n_all, kept = counts["reconstructed"], counts["points"] or 0
        rows = [("points", f"{n_all:,}"), ("mode", cfg.reconstruct.mode.value
                                            + (", slope-heading states" if slope_model is not None else ""))]
        report: dict = {"capture": str(capture), "theta": str(theta), "points": n_all,
                        "model": "slope-heading" if slope_model is not None else "theta",
                        **({"states": str(states)} if states is not None else {})}
        if cfg.filter.enabled:
            sin_kept = counts["after_sin_filter"]
            report |= {
                "sin_theta_kept": sin_kept,
                "outlier_kept": kept,
                "kept_fraction": kept / n_all if n_all else 0.0,
                "outlier_filter": counts["outlier_filter"],
            }
            rows += [
                ("kept by sin(theta) score", f"{sin_kept:,} ({100 * sin_kept / max(n_all, 1):.1f} %)"),
                ("kept by both filters", f"{kept:,} ({100 * kept / max(n_all, 1):.1f} %)"),
            ]
        report["seconds"] = timer.seconds
        if slope_model is not None:
            write_trajectory(stage.path("trajectory.tum"), slope_model.trajectory())
        else:
            write_trajectory(stage.path("trajectory.tum"), trajectory_from_theta(series, cfg.device))
        write_resolved_config(stage.path("config.toml"), cfg)
        with atomic_path(stage.path("reconstruct.json")) as tmp:
            tmp.write_text(json.dumps(report, indent=2), encoding="utf-8")
    rows += [("wrote", ", ".join([*names, "trajectory.tum"]))]
    print_summary(f"cloud of {capture} -> {out}", rows)
