"""``vilma-opt bench [--quick]``: run the benchmark suite (``benchmarks/run.py``) of a source checkout.

The suite is not part of the package (it needs the simulator's scenes, the test suite's analytic
captures and the ``bench`` extra), so this command finds ``benchmarks/run.py`` beside the
installed package (an editable install of the repository) and runs it in a child process.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import VerboseOpt, fail, guarded


def _runner() -> Path:
    from .. import __file__ as package_init

    path = Path(package_init).resolve().parents[1] / "benchmarks" / "run.py"
    if not path.is_file():
        fail(path, "vilma-opt bench needs a source checkout of vilma-opt (pip install -e '.[bench]')")
    return path


@guarded
def bench_command(
    quick: Annotated[bool, typer.Option("--quick", help="One seed, short captures, small sizes (minutes).")] = False,
    seed: Annotated[int, typer.Option("--seed", help="Seed of every capture and problem.")] = 0,
    jobs: Annotated[int, typer.Option("--jobs", help="Worker processes for the accuracy suite.")] = 2,
    only: Annotated[
        Optional[list[str]], typer.Option("--only", help="accuracy, stages or solver (repeatable).")
    ] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Results folder (default: benchmarks/results).")] = None,
    verbose: VerboseOpt = False,
) -> None:
    """Accuracy of the paper's heuristic, the refinement and the peers, and the cost of every stage."""
    cmd = [sys.executable, str(_runner()), "--seed", str(seed), "--jobs", str(jobs)]
    cmd += ["--quick"] if quick else []
    cmd += [arg for suite in only or () for arg in ("--only", suite)]
    cmd += ["--out", str(out)] if out else []
    raise typer.Exit(subprocess.run(cmd, check=False).returncode)
