"""``vilma-opt bench [--quick]``: run the benchmark suite (``python -m benchmarks.run``) of a source
checkout.

The suite is not part of the installed package (it needs the ``bench`` extra and writes into the
checkout's ``benchmarks/results``), so this command finds the repository that holds the imported
``vilma_opt`` (an editable install, or ``PYTHONPATH`` set to the repository) and runs the
``benchmarks`` package there in a child process.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import VerboseOpt, fail, guarded


def _checkout() -> Path:
    """The repository beside the imported ``vilma_opt``, holding the ``benchmarks`` package."""
    from .. import __file__ as package_init

    root = Path(package_init).resolve().parents[1]
    for needed in (root / "benchmarks" / "__init__.py", root / "benchmarks" / "run.py"):
        if not needed.is_file():
            fail(
                needed,
                "not found: vilma-opt bench needs a source checkout of vilma-opt "
                "(clone the repository, then pip install -e '.[bench]')",
            )
    return root


@guarded
def bench_command(
    quick: Annotated[
        bool, typer.Option("--quick", help="One seed, short captures, small sizes (minutes).")
    ] = False,
    seed: Annotated[int, typer.Option("--seed", help="Seed of every capture and problem.")] = 0,
    jobs: Annotated[
        int, typer.Option("--jobs", help="Worker processes for the accuracy suite.")
    ] = 2,
    only: Annotated[
        Optional[list[str]], typer.Option("--only", help="accuracy, stages or solver (repeatable).")
    ] = None,
    out: Annotated[
        Optional[Path],
        typer.Option("--out", "-o", help="Results folder (default: benchmarks/results)."),
    ] = None,
    verbose: VerboseOpt = False,
) -> None:
    """Accuracy of the paper's heuristic, the refinement and the peers, and the cost of every
    stage."""
    root = _checkout()
    cmd = [sys.executable, "-m", "benchmarks.run", "--seed", str(seed), "--jobs", str(jobs)]
    cmd += ["--quick"] if quick else []
    cmd += [arg for suite in only or () for arg in ("--only", suite)]
    # The runner starts in the checkout (so ``-m benchmarks.run`` imports it), so a relative
    # --out is resolved here, against the caller's folder.
    cmd += ["--out", str(out.resolve())] if out else []
    raise typer.Exit(subprocess.run(cmd, check=False, cwd=root).returncode)
