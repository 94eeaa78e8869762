"""What every command's output folder shares: the resolved config, stage timings."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..config import VilmaConfig, config_to_toml
from ..io.atomic import atomic_path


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
