"""Outputs never replace inputs; one command's set per folder; no empty --out left behind.

Each run names its inputs (the capture, --initial, --theta, --states, --config, --reference,
--initial-transform) and refuses, before any write and again while publishing, an output that
would replace one of them (the same resolved path, or the same device and inode: a hard link).
A folder holding another command's report is refused (its report would still say its set is
complete). ``--out ""`` is an error, and a run that fails leaves no folder it created.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest

from vilma_opt.errors import OutputError
from vilma_opt.io import write_capture
from vilma_opt.io.atomic import StagedOutputDir
from vilma_opt.testing.analytic import Motion, analytic_capture, device_sets, small_device

from .conftest import assert_one_line_error, invoke

BEAMS = 301
DEVICE = small_device(BEAMS)
SETS = list(device_sets(DEVICE))
MOTION = Motion(knots=((0.0, 5.0), (2.0, 4.5)))


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A short analytic capture as .npz and .e57, and one refine of it (its theta.csv)."""
    d = tmp_path_factory.mktemp("capture")
    ac = analytic_capture(MOTION, 2.0, device=DEVICE, noise_m=0.002, seed=4)
    paths = {"npz": d / "capture.npz", "e57": d / "capture.e57"}
    for path in paths.values():
        write_capture(path, ac.capture)
    result = invoke("refine", paths["npz"], "--out", d / "refined", *SETS)
    assert result.exit_code == 0, result.output
    paths["theta"] = d / "refined" / "theta.csv"
    return paths


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _assert_refused(result, folder, before, *names):
    assert_one_line_error(result, *names, "is an input of this run", "choose another --out")
    assert _snapshot(folder) == before  # the input untouched (bytes equal), nothing added


def test_refine_does_not_replace_its_capture(capture, tmp_path):
    d = tmp_path / "D"
    d.mkdir()
    shutil.copy(capture["e57"], d / "cloud.e57")
    before = _snapshot(d)
    result = invoke(
        "refine", d / "cloud.e57", "--out", d, *SETS, "--set", "output.cloud_formats=['e57']"
    )
    _assert_refused(result, d, before, d / "cloud.e57", "the capture")


def test_refine_does_not_replace_its_initial_theta(capture, tmp_path):
    d = tmp_path / "D"
    d.mkdir()
    shutil.copy(capture["theta"], d / "theta.csv")
    before = _snapshot(d)
    result = invoke("refine", capture["npz"], "--initial", d / "theta.csv", "--out", d, *SETS)
    _assert_refused(result, d, before, d / "theta.csv", "--initial")


def test_refine_does_not_replace_its_config(capture, tmp_path):
    d = tmp_path / "D"
    d.mkdir()
    (d / "config.toml").write_text("# mine\n[refine]\nouter_iterations = 2\n")
    before = _snapshot(d)
    result = invoke("refine", capture["npz"], "--config", d / "config.toml", "--out", d, *SETS)
    _assert_refused(result, d, before, d / "config.toml", "--config")


def test_an_output_hard_linked_to_the_input_is_refused(capture, tmp_path):
    """A hard link of the capture under an output's name: another path, the same inode."""
    src, d = tmp_path / "in", tmp_path / "D"
    src.mkdir(), d.mkdir()
    shutil.copy(capture["e57"], src / "scan.e57")
    os.link(src / "scan.e57", d / "cloud.e57")
    before = _snapshot(d)
    result = invoke(
        "refine", src / "scan.e57", "--out", d, *SETS, "--set", "output.cloud_formats=['e57']"
    )
    _assert_refused(result, d, before, d / "cloud.e57", "the capture")
    assert (src / "scan.e57").read_bytes() == capture["e57"].read_bytes()


def test_reconstruct_does_not_replace_its_theta(capture, tmp_path):
    d = tmp_path / "D"
    d.mkdir()
    shutil.copy(capture["theta"], d / "trajectory.tum")  # a theta under an output's name
    before = _snapshot(d)
    result = invoke(
        "reconstruct", capture["npz"], "--theta", d / "trajectory.tum", "--out", d, *SETS
    )
    _assert_refused(result, d, before, d / "trajectory.tum", "--theta")


def test_estimate_does_not_replace_its_config(capture, tmp_path):
    d = tmp_path / "D"
    d.mkdir()
    (d / "config.toml").write_text("[refine]\nouter_iterations = 2\n")
    before = _snapshot(d)
    result = invoke("estimate", capture["npz"], "--config", d / "config.toml", "--out", d, *SETS)
    _assert_refused(result, d, before, d / "config.toml", "--config")


def test_a_published_file_is_checked_again_at_publish_time(tmp_path):
    """An input that appears in the folder under an output's name while the run works."""
    src, d = tmp_path / "in.csv", tmp_path / "D"
    src.write_text("t,theta\n")
    with pytest.raises(OutputError, match="is an input of this run"):
        with StagedOutputDir(d, inputs={"--initial": src}) as stage:
            stage.path("theta.csv").write_text("new\n")
            os.link(src, d / "theta.csv")
    assert (d / "theta.csv").read_text() == "t,theta\n"


# ----------------------------------------------------------------------- one set per folder


def test_reconstruct_refuses_a_folder_holding_refines_set(capture, tmp_path):
    d = tmp_path / "D"
    assert invoke("refine", capture["npz"], "--out", d, *SETS).exit_code == 0
    before = _snapshot(d)
    result = invoke("reconstruct", capture["npz"], "--theta", capture["theta"], "--out", d, *SETS)
    assert_one_line_error(result, str(d), "report.json", "another command", "--out")
    assert _snapshot(d) == before
    assert invoke("refine", capture["npz"], "--out", d, *SETS).exit_code == 0  # its own: fine


def test_refine_refuses_a_folder_holding_reconstructs_set(capture, tmp_path):
    d = tmp_path / "D"
    result = invoke("reconstruct", capture["npz"], "--theta", capture["theta"], "--out", d, *SETS)
    assert result.exit_code == 0, result.output
    before = _snapshot(d)
    assert_one_line_error(
        invoke("refine", capture["npz"], "--out", d, *SETS), str(d), "reconstruct.json"
    )
    assert _snapshot(d) == before
    assert json.loads((d / "reconstruct.json").read_text())["theta"] == str(capture["theta"])


# ----------------------------------------------------------------------- the --out folder


def test_an_empty_out_is_an_error(capture, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = invoke("refine", capture["npz"], "--out", "", *SETS)
    assert_one_line_error(result, "--out is empty")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(OutputError, match="--out is empty"):
        StagedOutputDir("")


def test_an_input_error_leaves_no_out_folder(tmp_path):
    out = tmp_path / "new" / "out"
    result = invoke("refine", tmp_path / "missing.npz", "--out", out, *SETS)
    assert_one_line_error(result, "missing.npz")
    assert not (tmp_path / "new").exists()
    result = invoke("estimate", tmp_path / "missing.npz", "--out", out, *SETS)
    assert_one_line_error(result, "missing.npz")
    assert not (tmp_path / "new").exists()


def test_an_existing_out_folder_is_kept_on_error(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    assert_one_line_error(invoke("refine", tmp_path / "missing.npz", "--out", out, *SETS))
    assert out.is_dir() and list(out.iterdir()) == []


def test_batch_with_an_empty_out_is_an_error(capture, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert_one_line_error(invoke("batch", capture["npz"], "--out", "", *SETS), "--out is empty")
    assert list(tmp_path.iterdir()) == []


def test_batch_runs_do_not_replace_the_config(capture, tmp_path):
    """The batch passes --config to each capture's run: OUT/<name>/config.toml is refused."""
    from vilma_opt.config import load_config
    from vilma_opt.run.batch import plan_batch, run_capture

    out = tmp_path / "out"
    (out / "capture").mkdir(parents=True)
    config = out / "capture" / "config.toml"
    config.write_text("[refine]\nouter_iterations = 2\n")
    cfg = load_config(config, SETS[1::2])
    plan = plan_batch([capture["npz"]], out, cfg, extra_inputs={"--config": config})
    row = run_capture(plan.jobs[0])
    assert row["status"] == "error" and "is an input of this run (--config)" in row["message"]
    assert config.read_text() == "[refine]\nouter_iterations = 2\n"


def test_compare_does_not_replace_its_config(capture, tmp_path):
    d = tmp_path / "D"
    d.mkdir()
    shutil.copy(capture["theta"], d / "b.csv")
    (d / "config.toml").write_text("[refine]\nouter_iterations = 2\n")
    before = _snapshot(d)
    result = invoke(
        "compare", "--theta", capture["theta"], d / "b.csv", "--config", d / "config.toml",
        "--out", d,
    )  # fmt: skip
    _assert_refused(result, d, before, d / "config.toml", "--config")
