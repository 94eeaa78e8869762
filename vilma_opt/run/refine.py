"""``vilma-opt refine`` as library calls: theta, the cloud and every output of a capture.

``refine_file`` reads a capture and writes a folder; ``refine_to_folder`` streams into a
staged folder the caller publishes; ``run_refine`` runs the same stages and keeps the cloud in
memory (for library users and tests). Memory is bounded for any capture length: the beams are
read in chunks of profiles in two passes only (:mod:`vilma_opt.run.scan`, then
:mod:`vilma_opt.run.cloud`); between them everything is per profile.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import __version__
from ..config import ReconstructMode, VilmaConfig
from ..estimate import ThetaEstimate
from ..filtering import FilteredCloud, filter_cloud
from ..io import write_theta, write_trajectory
from ..io.atomic import StagedOutputDir, write_json
from ..io.text import write_theta_csv
from ..model import (
    Capture,
    CaptureSource,
    Cloud,
    MemorySource,
    ThetaSeries,
    as_source,
    origin_s,
    usable_beams,
)
from ..reconstruct import Placement, place
from ..refine import RefineResult
from . import cloud as cloud_pass
from . import provenance
from .cloud import scratch_dir, write_cloud_stream
from .folder import Inputs, output_dir, write_resolved_config
from .source import open_capture
from .theta import StageProgress, ThetaRun, refine_source, stage_progress

if TYPE_CHECKING:
    from .calibrate import Calibration


@dataclass(frozen=True, eq=False)
class RefineRun:
    """:func:`run_refine`'s result: theta and the cloud, in memory."""

    capture: Capture
    estimate: ThetaEstimate | None
    refined: RefineResult
    cloud: Cloud  # after filtering (all points when filtering is off)
    filtered: FilteredCloud | None
    placement: Placement  # Eq. 8 under the refined theta, or the slope-heading model
    seconds: dict[str, float] = field(default_factory=dict)
    start_upright: bool = True  # theta(0) = 0 was held (the paper's assumption, checked)

    @property
    def theta(self) -> ThetaSeries:
        return self.placement.theta


THETA_FILES = ("theta.csv", "theta_paper.csv", "slope_states.csv")
"""The outputs ``reconstruct`` reads back: their SHA-256 go in report.json's provenance."""


def run_refine(
    capture: Capture,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    progress: StageProgress | None = None,
) -> RefineRun:
    """Estimate (paper), refine, reconstruct per point and filter one capture, in memory.

    The same stages as :func:`refine_to_folder` (which streams the cloud to files); tests check
    that both give the same theta and the same cloud.
    """
    run = refine_source(capture, config, initial=initial, progress=progress)
    seconds = dict(run.seconds)
    t0 = time.perf_counter()
    cloud = place(
        usable_beams(capture, config.device),
        run.placement,
        chunk_profiles=cloud_pass.CHUNK_PROFILES,
        progress=stage_progress(progress, "reconstruct"),
    )
    seconds["reconstruct"] = time.perf_counter() - t0
    filtered = None
    if config.filter.enabled:
        t0 = time.perf_counter()
        filtered = filter_cloud(
            cloud, run.theta, config.filter, progress=stage_progress(progress, "filter")
        )
        cloud = filtered.cloud
        seconds["filter"] = time.perf_counter() - t0
    return RefineRun(
        capture,
        run.estimate,
        run.refined,
        cloud,
        filtered,
        run.placement,
        seconds,
        run.start_upright,
    )


def refine_to_folder(
    source: CaptureSource | Capture,
    stage: StagedOutputDir,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    progress: StageProgress | None = None,
    read_s: float = 0.0,
    plots: bool = False,
    check_input: Callable[[], None] | None = None,
    capture: tuple[str, str] | None = None,
    run: ThetaRun | None = None,
    calibration: Calibration | None = None,
) -> tuple[ThetaRun, dict[str, Any]]:
    """Refine a capture and stream every output into ``stage`` (published by the caller's
    context manager only if this returns). Returns theta and the report (also report.json).

    ``plots``: also refine.png (speed and theta sigma along the capture) and the model's own
    pictures (:meth:`~vilma_opt.reconstruct.Placement.extra_outputs`'s PNGs are drawn here).
    ``check_input``: called before the cloud pass reads the beams again and before returning;
    it raises if the capture changed (:meth:`~vilma_opt.run.source.WatchedCapture.check_unchanged`).
    ``capture``: (name, :func:`~vilma_opt.io.fingerprint.content_fingerprint`) of the capture's
    file, recorded in report.json's ``provenance`` with the SHA-256 of the theta and states
    files (:mod:`vilma_opt.run.provenance`: ``reconstruct`` checks them).
    ``run`` and ``calibration``: theta already refined, with ``config.device`` calibrated by
    :func:`~vilma_opt.run.calibrate.calibrate_source` (``refine --calibrate``): report.json
    gains its ``calibration`` section and, with ``plots``, calibration.png is drawn.
    """
    check_input = check_input or (lambda: None)
    source = as_source(source)
    work = scratch_dir(stage)
    spill = None if isinstance(source, MemorySource) else work
    if run is None:
        run = refine_source(source, config, initial=initial, spill_dir=spill, progress=progress)
    run.scan.candidates.release()  # theta is solved: free their memory or disk for the cloud pass
    seconds = {"read": read_s, **run.seconds} if read_s else dict(run.seconds)
    if calibration is not None:  # its rounds' refines, then this theta's own stages
        seconds = {"calibrate": calibration.seconds, **seconds}
    t0 = time.perf_counter()
    origin = source.time_origin_ns  # relative inside, absolute in the files
    write_theta(stage.path("theta.csv"), run.theta, origin)
    if run.estimate is not None:
        write_theta(stage.path("theta_paper.csv"), run.estimate.theta, origin)
    write_trajectory(stage.path("trajectory.tum"), run.placement.trajectory(), origin)
    for name, write in run.placement.extra_outputs().items():
        write(stage.path(name))
    if run.theta.sigma_rad is not None:
        write_theta_csv(stage.path("theta_sigma.csv"), run.theta, origin, values="sigma")
    check_input()  # theta came from this file: the cloud must come from the same one
    cloud = write_cloud_stream(
        stage,
        source,
        run.placement,
        config,
        progress=stage_progress(progress, "cloud"),
    )
    seconds["cloud"] = time.perf_counter() - t0
    report = _report(run, config, cloud, seconds)
    if calibration is not None:
        report["calibration"] = calibration.report()
    if capture is not None:
        theta_files = [n for n in THETA_FILES if n in stage.names]
        report[provenance.SECTION] = provenance.provenance(stage, dict([capture]), theta_files)
    write_json(stage.path("report.json"), report, default=_json_default)
    write_resolved_config(stage.path("config.toml"), config)
    shutil.rmtree(work, ignore_errors=True)
    if plots:
        _plots(stage, run, report)
        if calibration is not None:
            from ..plots import plot_calibration

            plot_calibration(stage.path("calibration.png"), calibration)
    check_input()
    return run, report


def refine_file(
    capture_path: str | Path,
    out_dir: str | Path,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    progress: StageProgress | None = None,
    plots: bool = False,
    inputs: Inputs | None = None,
    calibrate: bool = False,
) -> dict[str, Any]:
    """``vilma-opt refine`` as a library call: read, refine, write all outputs into ``out_dir``.

    ``calibrate``: first measure the device from the capture (:func:`~vilma_opt.run.calibrate.
    calibrate_source`) and refine with it (config.toml then holds the calibrated device).

    Native ``.npz`` captures are read chunk by chunk (any length); other formats are read whole.
    Outputs are staged and published together only when every stage succeeded (a failed or
    killed run leaves the folder as it was). Returns the report written to report.json.
    ``initial``: a theta on the capture file's clock (as read from a theta.csv).
    ``inputs``: the other files the caller read for this run (``{"--initial": path}``): no
    output may replace them (nor the capture).
    """
    known = ["theta.csv", "trajectory.tum", "report.json", "config.toml"]
    known += [f"cloud.{fmt.value}" for fmt in config.output.cloud_formats]
    with output_dir(
        out_dir, "refine", {"the capture": capture_path, **(inputs or {})}, known
    ) as stage:
        t0 = time.perf_counter()
        if progress:
            progress("read", 0, 1)
        watched = open_capture(capture_path, config)
        if initial is not None:  # on the files' clock: relative to the capture's origin inside
            initial = initial.time_shifted(-origin_s(watched.source.time_origin_ns))
        if progress:
            progress("read", 1, 1)
        fingerprint = watched.fingerprint.content()
        read_s = time.perf_counter() - t0
        run, calibration = None, None
        if calibrate:
            from .calibrate import calibrate_source, calibrated_config

            spill = None if isinstance(watched.source, MemorySource) else scratch_dir(stage)
            calibration = calibrate_source(
                watched.source, config, initial=initial, spill_dir=spill, progress=progress
            )
            if calibration.changed:
                config = calibrated_config(config, calibration)
                run = calibration.run  # else refined again below, with the configured model
        _, report = refine_to_folder(
            watched.source,
            stage,
            config,
            run=run,
            calibration=calibration,
            initial=initial,
            progress=progress,
            read_s=read_s,
            plots=plots,
            check_input=watched.check_unchanged,
            capture=(str(capture_path), fingerprint),
        )
    return report


def _plots(stage: StagedOutputDir, run: ThetaRun, report: dict[str, Any]) -> None:
    from ..plots import plot_placement, plot_refine

    plot_refine(
        stage.path("refine.png"), run.theta, run.estimate.theta if run.estimate else None, report
    )
    plot_placement(stage, run.placement)


def _report(
    run: ThetaRun, config: VilmaConfig, cloud: dict[str, Any], seconds: dict[str, float]
) -> dict[str, Any]:
    scan = run.scan
    no_returns = scan.valid_per_profile == 0
    return {
        "vilma_opt": __version__,
        "capture": {
            "source": scan.source,
            "profiles": scan.n_profiles,
            "beams": scan.n_beams,
            "duration_s": scan.duration_s,
            "valid_points": scan.n_valid,
            "profiles_without_returns": int(no_returns.sum()),
        },
        "initial_estimate": run.estimate.diagnostics()
        if run.estimate is not None
        else {"error": run.estimate_error},
        "start": {
            "phase": "upright: theta(0) = 0 held"
            if run.start_upright
            else "detected from the floor lines",
            **(run.start.report() if run.start is not None else {}),
            "recovery": run.recovery,
            "ambiguous": [a.report() for a in run.ambiguous],
        },
        "refine": {
            **run.refined.report(config.refine.weak_sigma_rad),
            "rolling_radius_m": config.device.rolling_radius_m,  # R0 * sigma: along the track
        },
        "reconstruct": {"mode": ReconstructMode.PER_POINT.value},
        "cloud": {
            **cloud,
            "filtered": bool(config.filter.enabled),
            "kept_fraction": (cloud["points"] / cloud["reconstructed"])
            if cloud.get("reconstructed")
            else 0.0,
            "formats": [f.value for f in config.output.cloud_formats],
        },
        "floor_candidates": {
            "count": scan.candidates.n_candidates,
            "spilled": scan.candidates.spill_dir is not None,
        },
        "seconds": seconds,
        "distance_rolled_m": float(
            config.device.rolling_radius_m * (run.theta.theta_rad[-1] - run.theta.theta_rad[0])
        ),
        **run.placement.report_sections(),
        **({"slope_heading": {"rejected": run.model_note}} if run.model_note else {}),
        **({"model_fit": run.model_fit.report()} if run.model_fit is not None else {}),
    }


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value).__name__)
