"""Atomic outputs: a failed or killed run never leaves a file that looks complete.

Every writer writes to a hidden temporary file beside its target and renames it into place only
after the last byte is flushed (``os.replace`` is atomic on one file system). A run that writes
several files stages them in a hidden folder and moves them into the output folder only when
the whole run succeeded.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

from ..errors import OutputError


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it to ``target`` if the block succeeds."""
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{target.parent}: cannot create output folder ({exc.strerror})") from None
    # Keep the target's suffix: libE57 and laspy pick the format from it.
    tmp = target.with_name(f".{target.stem}.{uuid.uuid4().hex[:8]}.partial{target.suffix}")
    try:
        yield tmp
        if not tmp.exists():
            raise OutputError(f"{target}: the writer produced no file")
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


class StagedOutputDir:
    """Collect a run's outputs in a hidden staging folder; publish them together on success.

    Use as a context manager; write files to ``stage.path(name)``. On an exception nothing is
    published and the staging folder is removed. Files already in the output folder from an
    earlier run are only replaced by complete new ones.
    """

    def __init__(self, out_dir: str | Path):
        self.out_dir = Path(out_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise OutputError(f"{self.out_dir}: exists and is not a folder")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{self.out_dir}: cannot create output folder ({exc.strerror})") from None
        self._stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=self.out_dir))
        self._names: list[str] = []

    def path(self, name: str) -> Path:
        """Where to write output ``name`` while the run is in progress."""
        if name not in self._names:
            self._names.append(name)
        return self._stage / name

    def final_path(self, name: str) -> Path:
        return self.out_dir / name

    def __enter__(self) -> StagedOutputDir:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self._publish()
        finally:
            shutil.rmtree(self._stage, ignore_errors=True)

    def _publish(self) -> None:
        missing = [n for n in self._names if not (self._stage / n).exists()]
        if missing:
            raise OutputError(f"{self.out_dir}: outputs not produced: {', '.join(missing)}")
        for name in self._names:
            os.replace(self._stage / name, self.out_dir / name)
