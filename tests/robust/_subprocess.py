"""The CLI in a subprocess, for the cases an in-process runner cannot show: standard streams the
caller closed or broke, resource limits, a deleted working folder, signals during imports."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import vilma_opt
from vilma_opt.io import write_capture
from vilma_opt.testing.analytic import Motion, analytic_capture, device_sets, small_device

DEVICE = small_device(601)
# The small device's geometry: a capture of it refines in about 3 s.
SETS = device_sets(DEVICE)
_MOTION = Motion(knots=((0.0, 2 * math.pi * 0.9), (3.0, 2 * math.pi * 0.7)), mass_wobble=0.15)


def write_small_capture(path: Path) -> Path:
    """A 1.6 s capture (1.4 turns) that ``refine`` accepts, with the options ``SETS``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_capture(
        path, analytic_capture(_MOTION, 1.6, device=DEVICE, noise_m=0.002, seed=8).capture
    )
    return path


def cli_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    root = str(Path(vilma_opt.__file__).resolve().parents[1])  # the vilma_opt these tests import
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    return env | extra


HELD_RUN = Path(__file__).parents[1] / "_held_run.py"


def start_cli(
    *args: str,
    env: dict[str, str] | None = None,
    preexec=None,
    hold: tuple[str, Path] | None = None,
    **popen,
) -> subprocess.Popen:
    """``python -m vilma_opt.cli.main ARGS``; ``preexec`` runs in the child before the exec.

    ``hold=(name, marker)``: the run writes ``marker`` when it first names output ``name`` and
    waits there for a signal (tests/_held_run.py).
    """
    main = ["-m", "vilma_opt.cli.main"] if hold is None else [HELD_RUN, hold[0], hold[1]]

    def child_setup() -> None:
        # A test runner may ignore SIGINT (jobs started with &); give the child the default.
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        if preexec is not None:
            preexec()

    popen.setdefault("stdout", subprocess.PIPE)
    popen.setdefault("stderr", subprocess.PIPE)
    return subprocess.Popen(
        [sys.executable, *map(str, main), *map(str, args)],
        env=env or cli_env(),
        preexec_fn=child_setup,  # noqa: PLW1509 - no threads here
        **popen,
    )


def run_cli(*args: str, timeout: float = 120, **kwargs) -> tuple[int, str, str]:
    """Run to the end; returns (exit code, stdout, stderr) as text."""
    proc = start_cli(*args, **kwargs)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()  # a hung run (a FIFO opened) must not outlive its test
        proc.communicate()
        raise
    decode = lambda b: b.decode("utf-8", "replace") if b else ""  # noqa: E731
    return proc.returncode, decode(out), decode(err)
