"""What every command's output folder shares: the resolved config, stage timings."""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from ..config import VilmaConfig, config_to_toml
from ..io.atomic import StagedOutputDir, atomic_path

SET_MARKERS = {
    "refine": "report.json",
    "estimate": "estimate.json",
    "reconstruct": "reconstruct.json",
    "compare": "metrics.json",
    "simulate": "simulation.json",
}
"""Each command's report: published last, it says the folder holds that command's complete set."""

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
    names known before the run, checked at once."""
    return StagedOutputDir(
        out_dir,
        marker=SET_MARKERS[command] if command else None,
        inputs=inputs,
        outputs=outputs,
        foreign_markers=SET_MARKERS.values(),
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
