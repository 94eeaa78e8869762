"""Shared by the robustness tests: the valid samples, the CLI runner and the error contract."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from .corpus import FORMATS, Sample, write_sample

runner = CliRunner()

# Files a run publishes; none may appear (nor a partial file of any name) when it fails.
PUBLISHED = (
    "theta.csv",
    "theta_paper.csv",
    "theta_sigma.csv",
    "trajectory.tum",
    "report.json",
    "config.toml",
    "metrics.json",
    "estimate.json",
    "reconstruct.json",
    "report.md",
)


@pytest.fixture(scope="session")
def samples(tmp_path_factory) -> dict[str, Sample]:
    """One valid sample file (or bag folder) per format, written once per test session."""
    root = tmp_path_factory.mktemp("valid-samples")
    return {fmt: write_sample(fmt, root / fmt) for fmt in FORMATS}


def invoke(*args: str):
    """Run the CLI in-process, as a user would (no -v)."""
    from vilma_opt.cli.main import app

    return runner.invoke(app, [str(a) for a in args])


def assert_one_line_error(result, *names: str, code: int = 2) -> str:
    """Non-zero exit, exactly one line ``vilma-opt: error: ...`` naming every ``names``, no
    traceback. Returns the line."""
    output = result.output
    assert result.exit_code == code, f"exit {result.exit_code}: {output}"
    assert "Traceback" not in output, output
    assert "internal error" not in output, output
    stderr_lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(stderr_lines) == 1, stderr_lines
    line = stderr_lines[0]
    assert line.startswith("vilma-opt: error: "), line
    errors = [ln for ln in output.splitlines() if ln.startswith("vilma-opt: error:")]
    assert errors == [line], output
    for name in names:
        assert str(name) in line, f"{name!r} not named in: {line}"
    return line


def assert_nothing_published(out: Path) -> None:
    """The output folder is absent or empty: no published file, no partial or staging file."""
    if out.exists():
        left = sorted(p.name for p in out.iterdir())
        assert left == [], f"left behind in {out}: {left}"


def assert_no_file(target: Path) -> None:
    """Neither ``target`` nor a partial file beside it exists."""
    assert not target.exists(), f"{target} was written"
    if target.parent.exists():
        partial = [p.name for p in target.parent.iterdir() if target.stem in p.name]
        assert partial == [], f"partial files left: {partial}"
