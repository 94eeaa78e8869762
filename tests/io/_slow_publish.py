"""The CLI with each rename of a set's publishing delayed, for tests/io/test_atomic.py.

    python tests/io/_slow_publish.py SECONDS vilma-opt-arguments...

Sleeps ``SECONDS`` before every rename that moves a file out of a staging folder into its
output folder (the renames of :meth:`vilma_opt.io.atomic.StagedOutputDir._publish`), so a test
can kill the run between two of them. Other renames (single files written in place, the owner
record inside the staging folder) are not delayed.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]  # run as a script: this folder's modules must not shadow installed ones


class _SlowReplace:
    """The ``os`` module as :mod:`vilma_opt.io.atomic` sees it, with ``replace`` delayed."""

    def __init__(self, os_module, pause_s: float, staging_prefix: str):
        self._os, self._pause_s, self._prefix = os_module, pause_s, staging_prefix

    def __getattr__(self, name: str):
        return getattr(self._os, name)

    def replace(self, src, dst, **kwargs) -> None:
        src, dst = Path(src), Path(dst)
        if src.parent.name.startswith(self._prefix) and dst.parent != src.parent:
            time.sleep(self._pause_s)
        self._os.replace(src, dst, **kwargs)


def main() -> None:
    pause_s = max(0.0, min(float(sys.argv[1]), 60.0))
    from vilma_opt.cli import main as cli
    from vilma_opt.io import atomic

    atomic.os = _SlowReplace(atomic.os, pause_s, atomic.STAGING_PREFIX)
    sys.argv = [cli.__file__, *sys.argv[2:]]
    cli.main()


if __name__ == "__main__":
    main()
