"""The command line as a new user meets it: help pages, usage errors, option spellings, the
output folders' defaults (issue 17, items 8, 10 and 12)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from vilma_opt.cli.main import app
from vilma_opt.io import write_capture, write_cloud

runner = CliRunner()
COMMANDS = [
    "info",
    "convert",
    "refine",
    "demo",
    "simulate",
    "estimate",
    "reconstruct",
    "compare",
    "bench",
    "batch",
]
# the commands that write a run's folder (bench writes the checkout's benchmarks/results)
FOLDER_COMMANDS = ["refine", "demo", "simulate", "estimate", "reconstruct", "compare", "batch"]


def _invoke(*args: str | Path):
    return runner.invoke(app, [str(a) for a in args])


def _one_usage_line(result, command: str) -> str:
    """Exit 2 and exactly one line, ``vilma-opt: error: ... (see vilma-opt CMD --help)``: no
    click box (Usage / Try / Error) around it."""
    assert result.exit_code == 2, f"exit {result.exit_code}: {result.output}"
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    line = lines[0]
    assert line.startswith("vilma-opt: error: "), line
    assert line.endswith(f"(see vilma-opt {command} --help)".replace("  ", " ")), line
    assert "Traceback" not in result.output and "internal error" not in line
    return line


@pytest.fixture
def capture_file(tmp_path, grid_capture):
    path = tmp_path / "day1.npz"
    write_capture(path, grid_capture)
    return path


@pytest.mark.parametrize("command", ["info", "convert"])
def test_a_bad_as_names_the_choices_and_the_closest(tmp_path, capture_file, command):
    extra = [tmp_path / "copy.npz"] if command == "convert" else []
    line = _one_usage_line(_invoke(command, "--as", "clod", capture_file, *extra), command)
    assert (
        "--as: unknown format 'clod' (did you mean 'cloud'?); choose from: capture, cloud" in line
    )
    assert not (tmp_path / "copy.npz").exists()


@pytest.mark.parametrize("command", ["info", "convert"])
def test_help_of_as_lists_its_choices(command):
    result = _invoke(command, "--help")
    assert result.exit_code == 0
    assert re.search(r"--as capture\|cloud\s", result.output), result.output


def test_as_still_reads_a_file_as_the_kind_named(capture_file):
    result = _invoke("info", "--as", "capture", capture_file)
    assert result.exit_code == 0, result.output
    assert "capture" in result.output


@pytest.mark.parametrize(
    ("args", "command", "phrase"),
    [
        (["refine"], "refine", "missing argument 'CAPTURE'"),
        (["info"], "info", "missing argument 'FILE'"),
        (["refine", "x.npz", "--bogus"], "refine", "no such option: --bogus"),
        (["compare", "--theta", "a.csv"], "compare", "option '--theta' requires 2 arguments"),
        (["refin"], "", "no such command 'refin'"),
        (["refine", "x.npz", "--model", "slop-heading"], "refine", "did you mean 'slope-heading'"),
        (["compare", "--backend", "open3", "x.ply"], "compare", "did you mean 'open3d'"),
        (["simulate", "--seed", "many"], "simulate", "--seed"),
    ],
)
def test_every_usage_error_is_one_line_in_the_house_style(args, command, phrase):
    line = _one_usage_line(_invoke(*args), command)
    assert phrase in line, line


@pytest.mark.parametrize("command", COMMANDS)
def test_h_is_help_everywhere(command):
    result = _invoke(command, "-h")
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"Usage: vilma-opt {command} ")
    assert "-h, --help" in result.output


# What typer writes when a parameter has no placeholder of its own: Python types in angle
# brackets, required arguments in braces, tuples as "Path,Path".
TYPE_PLACEHOLDER = re.compile(
    r"<(path|Path|str|int|float|list\[[^>]*\]|[a-z]+ range)>|\{\w+\}|,Path"
)


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_plain_placeholders(command):
    text = _invoke(command, "--help").output
    found = TYPE_PLACEHOLDER.findall(text)
    assert not TYPE_PLACEHOLDER.search(text), f"vilma-opt {command} --help shows {found}:\n{text}"
    assert "--set KEY=VALUE" in text or command == "bench"


def test_pairs_show_what_they_take():
    text = _invoke("compare", "--help").output
    assert "--theta A.csv B.csv" in text and "--trajectory A.tum B.tum" in text


@pytest.mark.parametrize(
    ("args", "label"),
    [
        (["simulate", "--duration", "-3"], "--duration -3: simulate.duration_s"),
        (["simulate", "--beams", "0"], "--beams 0: device.beams_per_profile"),
        (["simulate", "--set", "simulate.foo=1"], "--set simulate.foo=1: unknown key"),
        (["demo", "--duration", "-3"], "--duration -3: simulate.duration_s"),
    ],
)
def test_config_errors_name_the_option_that_carried_the_value(tmp_path, args, label):
    result = _invoke(*args, "--out", tmp_path / "out")
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.output.splitlines() if ln.startswith("vilma-opt: error: ")]
    assert lines and lines[0].startswith(f"vilma-opt: error: {label}"), result.output
    assert not (tmp_path / "out").exists()


def test_r_means_recursive_only():
    """One meaning of -r: batch's --recursive (grep -r, cp -r). compare's reference is
    --reference (or --ref); the old ``compare -r`` is read but not shown."""
    assert re.search(r"-r, --recursive", _invoke("batch", "--help").output)
    compare_help = _invoke("compare", "--help").output
    assert "--reference, --ref REF" in compare_help
    assert not re.search(r"(^|\s)-r[,\s]", compare_help), compare_help


def test_compare_r_still_reads_the_reference_with_a_note(tmp_path):
    missing = tmp_path / "a.csv"
    result = _invoke("compare", "--theta", missing, missing, "-r", tmp_path / "truth.csv")
    assert result.exit_code == 2
    assert "-r is the old spelling of --reference" in result.output
    assert "no such option" not in result.output


@pytest.mark.parametrize("command", FOLDER_COMMANDS)
def test_out_is_optional_with_its_default_in_the_help(command):
    text = _invoke(command, "--help").output
    entry = re.search(r"-o, --out DIR\s+(.*?)(?=\n  -)", text, re.S)
    assert entry, text
    described = " ".join(entry.group(1).split())
    assert f"default: vilma-out/NAME-{command}" in described.replace("- ", "-"), described
    assert "required" not in described


def test_default_out_names_the_input_and_the_command():
    from vilma_opt.cli.common import default_out

    assert default_out(None, "refine", Path("site/day1.e57")) == Path("vilma-out/day1-refine")
    assert default_out(None, "simulate", "carpark") == Path("vilma-out/carpark-simulate")
    assert default_out(Path("mine"), "refine", Path("day1.e57")) == Path("mine")


def test_estimate_without_out_writes_the_default_folder(tmp_path, monkeypatch):
    """estimate (and reconstruct) required --out; now every command has a default."""
    from vilma_opt.testing.analytic import analytic_capture, pushed_motion, small_device

    dev = small_device(beams=301)
    ac = analytic_capture(pushed_motion(), 3.0, device=dev, noise_m=0.001)
    write_capture(tmp_path / "hall.npz", ac.capture)
    monkeypatch.chdir(tmp_path)
    sets = [
        "--set",
        f"device.upright_down_channel_distance_m={dev.upright_down_channel_distance_m}",
        "--set",
        "device.beams_per_profile=301",
    ]
    result = _invoke("estimate", "hall.npz", *sets)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "vilma-out" / "hall-estimate" / "theta.csv").is_file()


@pytest.mark.parametrize(
    "command, suffix",
    [("refine", ".e57"), ("refine", ".ply"), ("refine", ".laz"), ("calibrate", ".ply")],
)
def test_a_cloud_given_as_a_capture_is_called_a_cloud(tmp_path, cloud, command, suffix):
    """refine (and calibrate) given a point cloud says it is one (an E57 cloud had "far too
    sparse profiles" or "the points lie off the X-Z scan plane"; a PLY "not a capture format")."""
    path = tmp_path / f"scan{suffix}"
    write_cloud(path, cloud)
    result = _invoke(command, path, "--out", tmp_path / "out")
    assert result.exit_code == 2, result.output
    line = result.output.strip().splitlines()[-1]
    assert line.startswith(f"vilma-opt: error: {path}: a point cloud"), line
    assert "not a capture of profiles" in line and "raw profiles" in line
