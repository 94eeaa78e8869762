"""The CLI held mid-run until a signal ends it, for the signal tests (tests/io/test_atomic.py,
tests/robust/test_startup_signals.py).

    python tests/_held_run.py NAME MARKER vilma-opt-arguments...

When the run first asks its staging folder for output ``NAME`` (:meth:`StagedOutputDir.path`),
the files named before it are already staged: this writes its pid to ``MARKER`` and sleeps for
up to 60 s, so a test can signal a run that is known to be mid-way instead of guessing how long
the run takes (a loaded machine made such a guess late: the run had ended). After the sleep the
run goes on as usual.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]  # run as a script: this folder's modules must not shadow installed ones

HOLD_S = 60.0


def main() -> None:
    name, marker = sys.argv[1], Path(sys.argv[2])
    from vilma_opt.cli import main as cli
    from vilma_opt.io import atomic

    named = atomic.StagedOutputDir.path
    held = []

    def path(self, output: str) -> Path:
        if output == name and not held:
            held.append(output)
            marker.write_text(f"{os.getpid()}\n")
            time.sleep(HOLD_S)  # a Python-level sleep: the CLI's handlers interrupt it
        return named(self, output)

    atomic.StagedOutputDir.path = path
    sys.argv = [cli.__file__, *sys.argv[3:]]
    cli.main()


if __name__ == "__main__":
    main()
