"""Inputs that are not regular files: a FIFO, /dev/zero (directly or through a link), a folder
that is no capture, a config far too large. Each is refused by name before it is opened: no
hang, no memory exhausted, one line, exit 2.

Run in a subprocess under a memory limit and a timeout: without the checks these cases hang or
read until the memory runs out, and must fail the test rather than the machine."""

from __future__ import annotations

import os
import resource
import sys
from pathlib import Path

import pytest

from ._subprocess import run_cli

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="FIFOs and /dev/zero")

ZERO = Path("/dev/zero")


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))


def _refused(*args, names=(), phrase: str = "") -> str:
    rc, _, stderr = run_cli(*args, preexec=_limited, timeout=60)
    lines = stderr.splitlines()
    assert rc == 2 and len(lines) == 1, stderr
    line = lines[0]
    assert line.startswith("vilma-opt: error: "), line
    for name in names:
        assert str(name) in line, line
    assert phrase in line, line
    return line


@pytest.fixture
def fifo(tmp_path) -> Path:
    path = tmp_path / "pipe.npz"
    os.mkfifo(path)
    return path


@pytest.fixture
def zero_link(tmp_path) -> Path:
    if not ZERO.exists():
        pytest.skip("no /dev/zero")
    link = tmp_path / "capture.npz"
    link.symlink_to(ZERO)
    return link


@pytest.fixture
def capture(samples) -> Path:
    return samples["npz"].root


def test_config_dev_zero(capture):
    if not ZERO.exists():
        pytest.skip("no /dev/zero")
    _refused("info", capture, "--config", ZERO, names=[ZERO], phrase="a character device")


def test_config_linked_to_dev_zero(capture, zero_link):
    link = zero_link.rename(zero_link.with_suffix(".toml"))
    _refused("info", capture, "--config", link, names=[link, ZERO], phrase="not a regular file")


def test_config_fifo(capture, fifo):
    _refused("info", capture, "--config", fifo, names=[fifo], phrase="(a FIFO)")


def test_config_too_large(capture, tmp_path):
    big = tmp_path / "config.toml"
    big.write_text("# padding\n" * 200_000)  # 2 MB of valid TOML
    _refused("info", capture, "--config", big, names=[big], phrase="1,000,000")


def test_capture_fifo(fifo):
    _refused("info", fifo, names=[fifo], phrase="not a regular file (a FIFO)")


def test_capture_linked_to_dev_zero(zero_link):
    _refused("info", zero_link, names=[zero_link, ZERO], phrase="a character device")


def test_capture_folder_that_is_no_bag(tmp_path):
    folder = tmp_path / "capture.npz"
    folder.mkdir()
    _refused("info", folder, names=[folder], phrase="is a folder, not a file")


def test_cloud_folder(tmp_path):
    folder = tmp_path / "cloud.las"
    folder.mkdir()
    _refused("info", folder, names=[folder], phrase="is a folder, not a file")


def test_initial_theta_fifo(capture, tmp_path):
    pipe = tmp_path / "theta.csv"
    os.mkfifo(pipe)
    out = tmp_path / "out"
    _refused("refine", capture, "--initial", pipe, "--out", out, names=[pipe], phrase="FIFO")
    assert not out.exists() or list(out.iterdir()) == []
