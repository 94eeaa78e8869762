"""Whole-capture pipelines: the stages chained as the commands run them.

``run_refine``: the paper's estimate as the initial guess, the CasADi refinement, per-point
reconstruction (Eq. 8 at every beam's own time) and the Sec. 3.3 filters. Library code: no
printing; progress through a callback, timings in the result.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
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
    seconds["estimate"] = time.perf_counter() - t0
    guess = estimate.theta if initial is None else ThetaSeries(
        t_s=estimate.theta.t_s, theta_rad=initial.interpolate(estimate.theta.t_s)
    )
    t0 = time.perf_counter()
    refined = refine_theta(
        capture,
        guess,
        config.device,
        config.refine,
        start_upright=config.estimate.initial_phase is InitialPhase.ZERO,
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
    return RefineRun(capture, estimate, refined, cloud, filtered, seconds)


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
