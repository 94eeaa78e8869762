"""A capture replaced or rewritten while a run reads it (issue 16, item 2).

``refine`` reads its capture twice (the scan pass, then the cloud pass); a file swapped in
between used to give theta from one capture and the cloud from the other, exit 0. The capture is
fingerprinted when opened (device, inode, size, mtime, a hash of its first and last chunks) and
checked before the second pass and before publishing: one error naming the capture, nothing
published.
"""

from __future__ import annotations

import math
import os
import shutil

import pytest

from vilma_opt.config import load_config
from vilma_opt.errors import InputFileError
from vilma_opt.io import write_capture
from vilma_opt.io.fingerprint import Fingerprint
from vilma_opt.run import estimate_file, reconstruct_file, refine_file
from vilma_opt.run import refine as refine_module
from vilma_opt.testing.analytic import Motion, analytic_capture, small_device

from .conftest import PUBLISHED, assert_nothing_published, invoke

BEAMS = 301
DEVICE = small_device(BEAMS)
SETS = [
    f"device.upright_down_channel_distance_m={DEVICE.upright_down_channel_distance_m}",
    f"device.beams_per_profile={BEAMS}",
]
SPEED = 2 * math.pi * 0.9  # rad/s
CHANGED = "changed while it was being processed; nothing was written"


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """Two refinable captures of the same length (different noise), and theta of the first."""
    root = tmp_path_factory.mktemp("replaced")
    paths = []
    for seed in (3, 4):
        ac = analytic_capture(
            Motion(knots=((0.0, SPEED), (1.0, SPEED))), 2.0, device=DEVICE, noise_m=0.002, seed=seed
        )
        paths.append(root / f"capture{seed}.npz")
        write_capture(paths[-1], ac.capture)
    config = load_config(None, SETS)
    refine_file(paths[0], root / "first", config)
    return paths[0], paths[1], root / "first" / "theta.csv", config


def _copy(captures, tmp_path):
    first, other, theta, config = captures
    path = tmp_path / "capture.npz"
    shutil.copyfile(first, path)
    return path, other, theta, config


def _replace_when(path, other, stage_done):
    """A progress callback replacing ``path`` by ``other`` (a new inode, as a copy-and-rename
    does) the first time ``stage_done(stage, done, total)`` holds."""
    state = {"done": False}

    def progress(stage, done, total):
        if not state["done"] and stage_done(stage, done, total):
            state["done"] = True
            tmp = path.with_name("incoming.npz")
            shutil.copyfile(other, tmp)
            os.replace(tmp, path)

    return progress


@pytest.mark.parametrize(
    "when, cloud_passes_run",
    [
        # refused before the cloud pass reads the other file
        pytest.param(lambda s, d, t: s == "scan" and d == t, 0, id="after-the-scan-pass"),
        # refused before publishing
        pytest.param(lambda s, d, t: s == "cloud", 1, id="during-the-cloud-pass"),
    ],
)
def test_refine_refuses_a_capture_replaced_between_passes(
    captures, tmp_path, monkeypatch, when, cloud_passes_run
):
    path, other, _, config = _copy(captures, tmp_path)
    out = tmp_path / "out"
    cloud_passes = []
    stream = refine_module.write_cloud_stream
    monkeypatch.setattr(
        refine_module,
        "write_cloud_stream",
        lambda *a, **k: cloud_passes.append(1) or stream(*a, **k),
    )
    with pytest.raises(InputFileError, match=CHANGED) as excinfo:
        refine_file(path, out, config, progress=_replace_when(path, other, when))
    assert excinfo.value.path == path
    assert_nothing_published(out)
    assert len(cloud_passes) == cloud_passes_run


def test_refine_refuses_a_capture_rewritten_in_place(captures, tmp_path):
    """Same inode, same size: the mtime and the hash of its ends still tell."""
    path, _, _, config = _copy(captures, tmp_path)

    def progress(stage, done, total):
        if stage == "scan" and done == total:
            with open(path, "r+b") as fh:
                fh.seek(-16, os.SEEK_END)
                tail = fh.read(16)
                fh.seek(-16, os.SEEK_END)
                fh.write(bytes(b ^ 0xFF for b in tail))

    with pytest.raises(InputFileError, match=CHANGED):
        refine_file(path, tmp_path / "out", config, progress=progress)
    assert_nothing_published(tmp_path / "out")


def test_reconstruct_and_estimate_refuse_a_capture_replaced_while_read(captures, tmp_path):
    path, other, theta, config = _copy(captures, tmp_path)
    progress = _replace_when(path, other, lambda s, d, t: d == t)
    out = tmp_path / "rec"
    with pytest.raises(InputFileError, match=CHANGED):
        reconstruct_file(path, theta, out, config, progress=lambda d, t: progress("", d, t))
    assert_nothing_published(out)
    path, other, _, config = _copy(captures, tmp_path)
    progress = _replace_when(path, other, lambda s, d, t: d == t)
    out = tmp_path / "est"
    with pytest.raises(InputFileError, match=CHANGED):
        estimate_file(path, out, config, progress=lambda d, t: progress("", d, t))
    assert_nothing_published(out)


def test_an_unchanged_capture_publishes(captures, tmp_path):
    """The checks pass on a capture left alone (also through the CLI, with its one line)."""
    path, _, _, config = _copy(captures, tmp_path)
    out = tmp_path / "out"
    result = invoke("refine", path, "--out", out, *[a for s in SETS for a in ("--set", s)])
    assert result.exit_code == 0, result.output
    assert {"theta.csv", "report.json"} <= {p.name for p in out.iterdir()} <= set(PUBLISHED) | {
        "cloud.laz",
        "cloud.ply",
        "refine.png",
    }


def test_fingerprint_of_a_bag_folder_and_a_missing_file(tmp_path):
    folder = tmp_path / "bag"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("a")
    (folder / "bag_0.db3").write_bytes(b"x" * 100)
    fp = Fingerprint.of(folder)
    fp.check()
    (folder / "bag_0.db3").write_bytes(b"y" * 100)
    with pytest.raises(InputFileError, match=CHANGED):
        fp.check()
    gone = Fingerprint.of(tmp_path / "missing.npz")
    gone.check()  # still missing: unchanged (the reader reports it missing)
    (tmp_path / "missing.npz").write_bytes(b"now here")
    with pytest.raises(InputFileError, match=CHANGED):
        gone.check()
