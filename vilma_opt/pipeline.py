"""Whole-capture pipelines: the stages chained as the commands run them.

``run_refine``: the paper's estimate as the initial guess, the CasADi refinement, per-point
reconstruction (Eq. 8 at every beam's own time) and the Sec. 3.3 filters. Library code: no
printing; progress through a callback, timings in the result.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .config import InitialPhase, ReconstructMode, VilmaConfig, config_to_toml
from .estimate import ThetaEstimate, estimate_theta
from .filtering import FilteredCloud, filter_cloud
from .io import write_cloud, write_theta, write_trajectory
from .io.atomic import StagedOutputDir
from .model import Capture, Cloud, ThetaSeries
from .reconstruct import reconstruct, trajectory_from_theta
from .refine import RefineResult, refine_theta

StageProgress = Callable[[str, float, float], None]


@dataclass(frozen=True, eq=False)
class RefineRun:
    capture: Capture
    estimate: ThetaEstimate
    refined: RefineResult
    cloud: Cloud  # after filtering (all points when filtering is off)
    filtered: FilteredCloud | None
    seconds: dict[str, float] = field(default_factory=dict)
    start_upright: bool = True  # theta(0) = 0 was held (the paper's assumption, checked)

    @property
    def theta(self) -> ThetaSeries:
        return self.refined.theta

    def report(self, config: VilmaConfig) -> dict[str, Any]:
        refine = self.refined.report()
        return {
            "vilma_opt": __version__,
            "capture": {
                "source": self.capture.source,
                "profiles": self.capture.n_profiles,
                "beams": self.capture.n_beams,
                "duration_s": self.capture.duration_s,
                "valid_points": self.capture.n_valid,
            },
            "initial_estimate": self.estimate.diagnostics(),
            "start": "upright: theta(0) = 0 held" if self.start_upright else "detected from the first profiles",
            "refine": refine,
            "reconstruct": {"mode": ReconstructMode.PER_POINT.value},
            "cloud": {
                "points": len(self.cloud),
                "filtered": self.filtered is not None,
                "kept_fraction": self.filtered.kept_fraction if self.filtered else 1.0,
            },
            "seconds": self.seconds,
            "distance_rolled_m": float(
                config.device.rolling_radius_m * (self.theta.theta_rad[-1] - self.theta.theta_rad[0])
            ),
        }


def run_refine(
    capture: Capture,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    progress: StageProgress | None = None,
) -> RefineRun:
    """Estimate (paper), refine, reconstruct per point and filter one capture."""
    seconds: dict[str, float] = {}

    def stage(name: str):
        return (lambda done, total: progress(name, done, total)) if progress else None

    t0 = time.perf_counter()
    estimate = estimate_theta(capture, config.device, config.estimate, progress=stage("estimate"))
    guess, upright = _initial_guess(capture, config, estimate)
    seconds["estimate"] = time.perf_counter() - t0
    if initial is not None:
        guess = ThetaSeries(t_s=estimate.theta.t_s, theta_rad=initial.interpolate(estimate.theta.t_s))
    t0 = time.perf_counter()
    refined = refine_theta(
        capture,
        guess,
        config.device,
        config.refine,
        start_upright=upright,
        progress=stage("refine"),
    )
    seconds["refine"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cloud = reconstruct(
        capture,
        refined.theta,
        config.device,
        ReconstructMode.PER_POINT,
        chunk_profiles=config.reconstruct.chunk_profiles,
        progress=stage("reconstruct"),
    )
    seconds["reconstruct"] = time.perf_counter() - t0
    filtered = None
    if config.filter.enabled:
        t0 = time.perf_counter()
        filtered = filter_cloud(cloud, refined.theta, config.filter, progress=stage("filter"))
        cloud = filtered.cloud
        seconds["filter"] = time.perf_counter() - t0
    return RefineRun(capture, estimate, refined, cloud, filtered, seconds, upright)


_UPRIGHT_START_RAD = 0.15  # a detected start this close to the zenith-up pose is taken as theta(0) = 0


def _initial_guess(
    capture: Capture, config: VilmaConfig, paper: ThetaEstimate
) -> tuple[ThetaSeries, bool]:
    """The refinement's start and whether to hold theta(0) = 0.

    The paper assumes the capture starts zenith up (``estimate.initial_phase = zero``). The
    refinement checks that assumption: it also detects the initial phase from the first
    profiles, keeps the paper's start (and anchors theta(0) = 0) only if the detected start is
    within 0.15 rad of upright, and otherwise starts from the detected phase, so a capture that
    starts in any orientation still works.
    """
    if config.estimate.initial_phase is InitialPhase.DETECT:
        return paper.theta, False
    if _start_tilt_rad(capture, config, paper.theta) <= _UPRIGHT_START_RAD:
        return paper.theta, True
    detect_cfg = config.estimate.model_copy(update={"initial_phase": InitialPhase.DETECT})
    return estimate_theta(capture, config.device, detect_cfg).theta, False


def _start_tilt_rad(capture: Capture, config: VilmaConfig, guess: ThetaSeries) -> float:
    """|theta| at the start from the exact floor geometry (not Eq. 6, whose R2 is a rounded
    constant): the median of the first three floor observations (a wheel already rolling turns
    ~0.06 rad per profile, so only the earliest ones describe the start)."""
    from .refine import observe_options
    from .refine.observe import floor_candidates, observe_floor

    head = capture.select_profiles(slice(0, min(capture.n_profiles, 5)))
    options = replace(observe_options(config.refine), gate_m=0.3)
    obs = observe_floor(floor_candidates(head, options), guess, config.device, options)
    if len(obs) == 0:
        return float("inf")
    rho = np.hypot(obs.a_m, obs.b_m)
    upright = obs.a_m < 0  # the floor below an upright scanner: Z < -(R0 - R1)
    tilt = np.arccos(np.clip(config.device.rolling_radius_m / np.maximum(rho, 1e-9), -1.0, 1.0))
    return float(np.median(np.where(upright, tilt, np.pi - tilt)[:3]))


def refine_file(
    capture_path: str | Path,
    out_dir: str | Path,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    progress: StageProgress | None = None,
) -> dict[str, Any]:
    """``vilma-opt refine`` as a library call: read, refine, write all outputs into ``out_dir``.

    Outputs are staged and published together only when every stage succeeded (a failed or
    killed run leaves the folder as it was). Returns the report written to report.json.
    """
    from .io import read_capture

    with StagedOutputDir(out_dir) as stage:
        t0 = time.perf_counter()
        capture = read_capture(capture_path, config)
        read_s = time.perf_counter() - t0
        run = run_refine(capture, config, initial=initial, progress=progress)
        run.seconds["read"] = read_s
        write_refine_outputs(run, stage, config)
        report = json.loads(stage.path("report.json").read_text())
    return report


def write_refine_outputs(run: RefineRun, out: StagedOutputDir, config: VilmaConfig) -> dict[str, float]:
    """theta.csv, theta_paper.csv, trajectory.tum, cloud files, report.json, config.toml."""
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    write_theta(out.path("theta.csv"), run.theta)
    write_theta(out.path("theta_paper.csv"), run.estimate.theta)
    write_trajectory(out.path("trajectory.tum"), trajectory_from_theta(run.theta, config.device))
    for fmt in config.output.cloud_formats:
        write_cloud(out.path(f"cloud.{fmt.value}"), run.cloud, config.output)
    seconds["write"] = time.perf_counter() - t0
    sigma = run.theta.sigma_rad
    if sigma is not None:
        np.savetxt(
            out.path("theta_sigma.csv"),
            np.column_stack([run.theta.t_s, sigma]),
            fmt=("%.9f", "%.9f"),
            delimiter=",",
            header="t,sigma",
            comments="",
        )
    report = run.report(config)
    report["seconds"] = {**report["seconds"], **seconds}
    out.path("report.json").write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    out.path("config.toml").write_text(config_to_toml(config))
    return seconds


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value).__name__)
