"""Standard streams a caller closed, broke or cannot encode for: a finished, published run exits
0 (its summary is printed best effort) and a failed one still says so in its exit code."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from ._subprocess import SETS, cli_env, run_cli, start_cli, write_small_capture

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX descriptors and /dev/full")


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    # A folder name the ascii codec cannot encode: the summary names it.
    return write_small_capture(tmp_path_factory.mktemp("streams") / "café" / "capture.npz")


def _published(out: Path) -> bool:
    return (out / "report.json").is_file() and (out / "theta.csv").is_file()


def _close_stderr() -> None:
    os.close(2)


def test_stderr_closed_success_exits_0(capture, tmp_path):
    out = tmp_path / "out"
    rc, stdout, _ = run_cli("refine", capture, "--out", out, *SETS, preexec=_close_stderr)
    assert rc == 0 and _published(out)
    assert "cloud points" in stdout


def test_stderr_closed_error_exits_2(tmp_path):
    rc, _, _ = run_cli("info", tmp_path / "missing.npz", preexec=_close_stderr)
    assert rc == 2


def test_stdout_reader_gone_success_exits_0(capture, tmp_path):
    out = tmp_path / "out"
    proc = start_cli("refine", capture, "--out", out, *SETS)
    proc.stdout.close()  # `| true`: the reader left before the summary
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert _published(out)
    assert b"Traceback" not in stderr and b"error" not in stderr


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
def test_stdout_on_a_full_device_success_exits_0(capture, tmp_path):
    out = tmp_path / "out"
    with open("/dev/full", "wb") as full:
        rc, _, stderr = run_cli("refine", capture, "--out", out, *SETS, stdout=full)
    assert rc == 0, stderr
    assert _published(out)


def test_ascii_stdout_with_a_unicode_path_exits_0(capture, tmp_path):
    out = tmp_path / "out"
    rc, stdout, stderr = run_cli(
        "refine", capture, "--out", out, *SETS, env=cli_env(PYTHONIOENCODING="ascii")
    )
    assert rc == 0, stderr
    assert _published(out)
    assert "caf\\xe9" in stdout  # escaped, not raised


def test_ascii_stderr_with_a_unicode_path_error_is_one_line(tmp_path):
    missing = tmp_path / "café.npz"
    rc, _, stderr = run_cli("info", missing, env=cli_env(PYTHONIOENCODING="ascii"))
    assert rc == 2
    assert stderr.splitlines() == [f"vilma-opt: error: {tmp_path}/caf\\xe9.npz: file not found"]

