"""``vilma-opt compare``: a cloud against a TLS reference; or two theta series; or two trajectories.

Three modes, exactly one per call:

* ``vilma-opt compare CLOUD --reference REF --out DIR``: registration, C2C and M3C2 distances,
  pillar distances and tilts, drift along the path; metrics.json, report.md/.html, PNGs.
* ``vilma-opt compare --theta A.csv B.csv [--reference TRUTH.csv] --out DIR``.
* ``vilma-opt compare --trajectory A.tum B.tum [--reference TRUTH.tum] --out DIR``.
"""

from __future__ import annotations

import json
import math
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from ..errors import ConfigError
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


class BackendOpt(str, Enum):
    OPEN3D = "open3d"
    KISS_ICP = "kiss-icp"
    BOTH = "both"


@guarded
def compare_command(
    cloud: Annotated[Optional[Path], typer.Argument(help="Cloud to judge (.las .laz .ply .e57 .pcd .xyz).")] = None,
    reference: Annotated[
        Optional[Path],
        typer.Option("--reference", "-r", help="Reference cloud (TLS); with --theta/--trajectory: the ground truth."),
    ] = None,
    out: OutOpt = Path("compare-out"),
    backend: Annotated[
        Optional[BackendOpt], typer.Option("--backend", help="Fine registration (default: compare.backend).")
    ] = None,
    align_first_m: Annotated[
        Optional[float],
        typer.Option("--align-first-m", help="Align only on cloud points with 0 <= y <= this (default: compare.align_first_m)."),
    ] = None,
    initial_transform: Annotated[
        Optional[Path],
        typer.Option("--initial-transform", help="4x4 text file, p_reference = T p_cloud; replaces coarse alignment."),
    ] = None,
    theta: Annotated[
        Optional[tuple[Path, Path]], typer.Option("--theta", help="Two theta CSVs (e.g. heuristic, optimised).")
    ] = None,
    trajectory: Annotated[
        Optional[tuple[Path, Path]], typer.Option("--trajectory", help="Two TUM trajectories.")
    ] = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Compare a cloud with a TLS reference (the paper's and the community's metrics), or two
    theta series, or two trajectories (against a ground truth when --reference is given).

    Writes metrics.json, report.md, report.html, PNG pictures and config.toml into OUT;
    nothing is published unless every step succeeds.
    """
    modes = [m for m, given in (("cloud", cloud), ("theta", theta), ("trajectory", trajectory)) if given]
    if len(modes) != 1:
        raise ConfigError("compare: give exactly one of CLOUD (with --reference), --theta A B or --trajectory A B")
    cfg = resolve_config(config, set_)
    updates = {}
    if backend is not None:
        updates["backend"] = backend.value
    if align_first_m is not None:
        updates["align_first_m"] = align_first_m
    if updates:
        from ..config import CompareConfig

        try:
            section = CompareConfig.model_validate({**cfg.compare.model_dump(), **updates})
        except ValueError as exc:
            raise ConfigError(f"compare: {exc}") from None
        cfg = cfg.model_copy(update={"compare": section})
    if modes == ["cloud"]:
        if reference is None:
            raise ConfigError("compare CLOUD needs --reference REF (the TLS cloud)")
        _clouds(cloud, reference, initial_transform, out, cfg)
    elif modes == ["theta"]:
        _theta(theta, reference, out, cfg)
    else:
        _trajectories(trajectory, reference, out, cfg)


def _write_json(path: Path, data) -> None:
    from ..io.atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, allow_nan=False), encoding="utf-8")


def _write_report(stage, report) -> None:
    from ..io.atomic import atomic_path

    for name, text in (("report.md", report.markdown()), ("report.html", report.html())):
        with atomic_path(stage.path(name)) as tmp:
            tmp.write_text(text, encoding="utf-8")


def _clouds(cloud_path: Path, reference_path: Path, initial_path: Optional[Path], out: Path, cfg) -> None:
    from .. import plots
    from ..compare import compare_clouds, read_transform, to_jsonable
    from ..compare.report import cloud_report
    from ..io import read_cloud
    from ..io.atomic import StagedOutputDir

    timer = StageTimer()
    with timer("read"):
        cloud = read_cloud(cloud_path)
        reference = read_cloud(reference_path)
        initial = read_transform(initial_path) if initial_path else None
    with timer("compare"), progress("comparing") as update:
        result = compare_clouds(cloud, reference, cfg.compare, initial_transform=initial, progress=update)
    with StagedOutputDir(out) as stage:
        with timer("plots"):
            ref_xyz = result.reference_in_cloud_frame(reference)
            images = {
                "overlay": plots.plot_overlay(stage.path("overlay_top.png"), cloud.points_xyz, ref_xyz, result).name,
                "drift": plots.plot_drift(stage.path("drift.png"), result).name,
                "histogram": plots.plot_distance_histogram(stage.path("distance_histogram.png"), result).name,
                "distance_top": plots.plot_distance_top(stage.path("distance_top.png"), cloud.points_xyz, result).name,
                "pillars": plots.plot_pillars(stage.path("pillars.png"), result).name,
            }
        metrics = to_jsonable(result) | {"cloud": str(cloud_path), "reference": str(reference_path), "seconds": timer.seconds}
        _write_json(stage.path("metrics.json"), metrics)
        _write_report(stage, cloud_report(result, cloud_name=cloud_path.name, reference_name=reference_path.name, images=images))
        _write_transform(stage.path("T_reference_cloud.txt"), result.registration.T_reference_cloud)
        write_resolved_config(stage.path("config.toml"), cfg)
    _print_cloud_summary(cloud_path, reference_path, out, result, timer)


def _write_transform(path: Path, T) -> None:
    from ..io.atomic import atomic_path

    rows = "\n".join(" ".join(f"{v:.12f}" for v in row) for row in T)
    with atomic_path(path) as tmp:
        tmp.write_text(f"# T_reference_cloud (4x4): p_reference = T @ [p_cloud, 1]\n{rows}\n", encoding="utf-8")


def _mm(v: float) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{1e3 * v:.1f} mm"


def _print_cloud_summary(cloud_path, reference_path, out, r, timer) -> None:
    reg = r.registration
    rows = [("points", f"{r.n_cloud:,} cloud, {r.n_reference:,} reference")]
    for b in reg.backends:
        rows.append((f"registration {b.backend}", f"fitness {b.fitness:.3f}, residual {_mm(b.rmse_m)}, {b.seconds:.1f} s"))
    if reg.agreement is not None:
        a = reg.agreement
        rows.append(("backends", f"{'agree' if a.agree else 'DISAGREE'}: {_mm(a.translation_m)}, {a.rotation_deg:.4f} deg apart"))
    d = r.distances
    rows.append(("C2C overlap mean / median / RMS / p95",
                 f"{_mm(d.overlap.mean_m)} / {_mm(d.overlap.median_m)} / {_mm(d.overlap.rms_m)} / {_mm(d.overlap.p95_m)} "
                 f"({100 * d.overlap_fraction:.1f} % within {d.overlap_distance_m:g} m)"))
    if r.m3c2.available and r.m3c2.stats is not None:
        s = r.m3c2.stats
        rows.append(("M3C2 mean / median / RMS", f"{_mm(s.mean_m)} / {_mm(s.median_m)} / {_mm(s.rms_m)} ({s.n:,} core points)"))
    else:
        rows.append(("M3C2", r.m3c2.message))
    ps = r.pillars.summary
    if ps.n_pairs:
        rows.append(("pillar distances", f"{ps.n_pairs} pairs, ref {ps.reference_mean_m:.4f} m, error {_mm(ps.mean_error_m)} "
                     f"+- {_mm(ps.sem_error_m)}, RMS {_mm(ps.rms_error_m)}, 1:{ps.ratio_n:.0f}"))
    else:
        rows.append(("pillar distances", f"no pair in both ({len(r.pillars.cloud.pillars)} / {len(r.pillars.reference.pillars)} pillars)"))
    ts = r.pillars.tilt_summary
    if ts.n_faces:
        rows.append(("face tilt |cloud| / |ref|", f"{ts.cloud_mean_abs_deg:.3f} / {ts.reference_mean_abs_deg:.3f} deg ({ts.n_faces} faces)"))
    sm = r.drift.summary
    rows.append(("drift dx per 10 m / dz range", f"{_mm(sm.dx_per_10m_m)} / {_mm(sm.dz_range_m)}"))
    rows.append(("time", ", ".join(f"{k} {v:.1f} s" for k, v in {**timer.seconds, **r.timing_s}.items())))
    print_summary(f"compare {cloud_path} against {reference_path} -> {out}", rows)


def _names(paths) -> dict:
    """Labels for two files: their stems, or their folders' names when the stems are equal."""
    a, b = Path(paths[0]), Path(paths[1])
    if a.stem != b.stem:
        return {a.stem: a, b.stem: b}
    if a.parent.name != b.parent.name:
        return {a.parent.name: a, b.parent.name: b}
    return {"A": a, "B": b}


def _theta(paths, truth_path: Optional[Path], out: Path, cfg) -> None:
    from .. import plots
    from ..compare import compare_theta, to_jsonable
    from ..compare.report import theta_report
    from ..io import read_theta

    series = {name: read_theta(p) for name, p in _names(paths).items()}
    truth = read_theta(truth_path) if truth_path else None
    result = compare_theta(series, truth, rolling_radius_m=cfg.device.rolling_radius_m, delta_m=cfg.compare.trajectory_delta_m)
    _publish_series(
        out, cfg, paths, truth_path, to_jsonable(result),
        lambda stage: {"theta": plots.plot_theta(stage.path("theta.png"), series, result, truth).name},
        lambda images: theta_report(result, images=images),
    )
    rows = []
    if result.difference_rad is not None:
        d = result.difference_rad
        rows.append((f"{result.names[1]} - {result.names[0]}", f"RMS {1e3 * d.rmse:.3f} mrad over {d.n:,} instants"))
    for name, e in result.errors.items():
        rows.append((f"{name} vs truth", f"RMS {1e3 * e.rms_rad:.3f} mrad ({_mm(e.rms_m)} rolled), final {1e3 * e.final_rad:.3f} mrad, "
                     f"drift {_mm(e.drift_m.rmse)} per {e.delta_m:g} m"))
    print_summary(f"compare theta -> {out}", rows)


def _publish_series(out: Path, cfg, paths, truth_path: Optional[Path], metrics: dict, plot, report) -> None:
    """metrics.json, the plot, the report and config.toml of a theta or trajectory comparison."""
    from ..io.atomic import StagedOutputDir

    with StagedOutputDir(out) as stage:
        images = plot(stage)
        files = {"files": [str(p) for p in paths], "truth": str(truth_path) if truth_path else None}
        _write_json(stage.path("metrics.json"), metrics | files)
        _write_report(stage, report(images))
        write_resolved_config(stage.path("config.toml"), cfg)


def _trajectories(paths, truth_path: Optional[Path], out: Path, cfg) -> None:
    from .. import plots
    from ..compare import compare_trajectories, to_jsonable
    from ..compare.report import trajectory_report
    from ..io import read_trajectory

    trajs = {name: read_trajectory(p) for name, p in _names(paths).items()}
    truth = read_trajectory(truth_path) if truth_path else None
    result = compare_trajectories(trajs, truth, delta_m=cfg.compare.trajectory_delta_m)
    _publish_series(
        out, cfg, paths, truth_path, to_jsonable(result),
        lambda stage: {"trajectory": plots.plot_trajectories(stage.path("trajectory.png"), trajs, result, truth).name},
        lambda images: trajectory_report(result, images=images),
    )
    rows = []
    if result.difference_m is not None:
        d = result.difference_m
        rows.append((f"{result.names[1]} - {result.names[0]}", f"RMS {_mm(d.rmse)}, max {_mm(d.max)} over {d.n:,} stamps"))
    for name, e in result.errors.items():
        rows.append((f"{name} vs truth", f"APE RMSE {_mm(e.ape_m.rmse)}, max {_mm(e.ape_m.max)}; drift {_mm(e.drift_m.mean)} per {e.delta_m:g} m"))
    print_summary(f"compare trajectories -> {out}", rows)
