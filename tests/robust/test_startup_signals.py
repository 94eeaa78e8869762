"""Signals the first round left out: Ctrl-C while the CLI is still importing (one line, exit
130, no traceback) and SIGHUP / SIGQUIT mid-run (handled like SIGTERM: staging removed, nothing
published, exit 128 + signal number)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ._subprocess import SETS, cli_env, start_cli, write_small_capture
from .conftest import assert_nothing_published

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")

ONE_LINE = "vilma-opt: interrupted; no output was published"


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    return write_small_capture(tmp_path_factory.mktemp("signals") / "capture.npz")


def _signal_after(proc, sig: int, seconds: float) -> tuple[int, str]:
    time.sleep(seconds)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    return proc.returncode, stderr.decode("utf-8", "replace")


# The interpreter starts in about 0.03 s (more on a loaded machine; no vilma-opt code can run
# before that), then the CLI imports typer, pydantic and numpy and loads its kernels for a few
# tenths of a second.
@pytest.mark.parametrize("seconds", [0.25, 0.45])
def test_ctrl_c_during_the_imports_is_one_line(capture, tmp_path, seconds):
    out = tmp_path / "out"
    proc = start_cli("refine", capture, "--out", out, *SETS)
    rc, stderr = _signal_after(proc, signal.SIGINT, seconds)
    assert rc == 130, stderr
    assert "Traceback" not in stderr
    assert stderr.splitlines() == [ONE_LINE]
    assert_nothing_published(out)


def _wait_for(marker: Path, proc, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if marker.exists():
            return
        if proc.poll() is not None:
            pytest.fail(f"the run ended (rc {proc.returncode}) before it was held mid-run")
        time.sleep(0.005)
    proc.kill()
    pytest.fail("timed out waiting for the run to be held mid-run")


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGHUP, 129), (signal.SIGQUIT, 131)])
def test_sighup_and_sigquit_mid_run_clean_up_like_sigterm(capture, tmp_path, sig, code):
    out = tmp_path / "out"
    # Held once its theta files are staged (tests/_held_run.py): mid-run on any machine.
    proc = start_cli("refine", capture, "--out", out, *SETS, hold=("cloud.laz", tmp_path / "held"))
    _wait_for(tmp_path / "held", proc)
    [stage] = [p for p in out.iterdir() if p.name.startswith(".staging-")]
    assert "theta.csv" in {p.name for p in stage.iterdir()}
    rc, stderr = _signal_after(proc, sig, 0.0)
    assert rc == code, stderr
    assert stderr.splitlines() == [ONE_LINE]
    assert_nothing_published(out)


def test_importing_the_cli_leaves_the_importers_handler():
    # In-process users (CliRunner, a program embedding the app) keep their own Ctrl-C.
    code = (
        "import signal\n"
        "mine = lambda signum, frame: None\n"
        "signal.signal(signal.SIGINT, mine)\n"
        "import vilma_opt.cli.main\n"
        "assert signal.getsignal(signal.SIGINT) is mine\n"
    )
    subprocess.run([sys.executable, "-c", code], env=cli_env(), check=True, timeout=60)
