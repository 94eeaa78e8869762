"""What every command's output folder shares: the resolved config, stage timings."""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from ..config import CloudFormat, VilmaConfig, config_to_toml
from ..io import CAPTURE_SUFFIXES
from ..io.atomic import StagedOutputDir, atomic_path

SET_MARKERS = {
    "refine": "report.json",
    "estimate": "estimate.json",
    "reconstruct": "reconstruct.json",
    "compare": "metrics.json",
    "simulate": "simulation.json",
    "calibrate": "calibration.json",
}
"""Each command's report: published last, it says the folder holds that command's complete set."""

_CLOUDS = sorted({f.value for f in CloudFormat} | {"pcd"})  # every cloud format we write
SET_OUTPUTS: dict[str, frozenset[str]] = {
    "refine": frozenset(
        {
            "report.json",
            "config.toml",
            "theta.csv",
            "theta_paper.csv",
            "theta_sigma.csv",
            "trajectory.tum",
            "slope_states.csv",
            "refine.png",
            "slope.png",
            "calibration.png",
            *(f"cloud.{ext}" for ext in _CLOUDS),
        }
    ),
    "estimate": frozenset({"estimate.json", "config.toml", "theta.csv"}),
    "calibrate": frozenset({"calibration.json", "device.toml", "theta.csv", "calibration.png"}),
    "reconstruct": frozenset(
        {"reconstruct.json", "config.toml", "trajectory.tum", *(f"cloud.{e}" for e in _CLOUDS)}
    ),
    "compare": frozenset(
        {
            "metrics.json",
            "config.toml",
            "report.md",
            "report.html",
            "T_reference_cloud.txt",
            "overlay_top.png",
            "drift.png",
            "distance_histogram.png",
            "distance_top.png",
            "pillars.png",
            "theta.png",
            "trajectory.png",
        }
    ),
    "simulate": frozenset(
        {
            "simulation.json",
            "config.toml",
            "truth_theta.csv",
            "truth_theta_floor.csv",
            "truth_theta_full.csv",
            "truth_trajectory.tum",
            "tls_transform.txt",
            "tls_transform.json",
            *(f"capture{suffix}" for suffix in CAPTURE_SUFFIXES),
            *(f"{stem}.{e}" for stem in ("truth_cloud", "tls_reference") for e in _CLOUDS),
        }
    ),
}
"""Every name a command's set can hold (any options): publishing a set removes those of them it
does not write, so a reused --out holds one set, never the files of an earlier run beside it
(``slope.png`` beside a 1-DoF refine, ``pillars.png`` beside ``compare --theta``). A file of
any other name (the user's) is never touched. A new output must be listed here (tested)."""

Inputs = Mapping[str, "str | Path | None"]
"""The files a run reads, by role ("the capture", "--config"): no output may replace one."""


def output_dir(
    out_dir: str | Path,
    command: str | None,
    inputs: Inputs | None = None,
    outputs: Iterable[str] = (),
) -> StagedOutputDir:
    """The staged output folder of ``command`` (a key of :data:`SET_MARKERS`; None: a set with
    no report of its own, the demo's capture). It refuses a folder holding another command's
    report (one command's set per folder, so a report present still means its set is complete
    and from one run) and any output that would replace one of ``inputs``; ``outputs``: the
    names known before the run, checked at once. Publishing removes the files an earlier run
    of ``command`` left there that this run does not write (:data:`SET_OUTPUTS`)."""
    return StagedOutputDir(
        out_dir,
        marker=SET_MARKERS[command] if command else None,
        inputs=inputs,
        outputs=outputs,
        foreign_markers=SET_MARKERS.values(),
        family=sorted(SET_OUTPUTS[command]) if command else (),
    )


def write_resolved_config(path: Path, config: VilmaConfig) -> None:
    """The resolved configuration beside a run's outputs, so the run can be repeated."""
    with atomic_path(path) as tmp:
        tmp.write_text(config_to_toml(config), encoding="utf-8")


class StageTimer:
    """Wall time per named stage, for reports."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start
