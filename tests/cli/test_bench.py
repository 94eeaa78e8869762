"""``vilma-opt bench``: the CLI finds the checkout's benchmark runner and passes its options on.

The suite itself takes minutes (``vilma-opt bench --quick``), so it is not run here; these tests
check the command's wiring: its help, that a bad option reaches the runner's own check, and the
one-line error when no source checkout holds the ``benchmarks`` package.
"""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from vilma_opt.cli import bench
from vilma_opt.cli.main import app

runner = CliRunner()


def test_bench_is_a_command_with_its_options():
    result = runner.invoke(app, ["bench", "--help"])
    assert result.exit_code == 0
    for option in ("--quick", "--seed", "--only", "--out"):
        assert option in result.output


def test_bench_passes_its_options_to_the_runner(tmp_path):
    # An unknown suite is refused by benchmarks.run's own argument check (exit 2), before
    # anything is simulated: the command ran the checkout's runner with --only.
    result = runner.invoke(app, ["bench", "--only", "nonsense", "--out", str(tmp_path)])
    assert result.exit_code == 2


def test_bench_without_a_checkout_says_so(monkeypatch, tmp_path):
    monkeypatch.setattr(
        "vilma_opt.__file__", str(tmp_path / "site-packages" / "vilma_opt" / "__init__.py")
    )
    result = runner.invoke(app, ["bench", "--quick"])
    assert result.exit_code == 2
    assert "needs a source checkout" in result.output


def test_the_checkout_is_found_beside_the_package():
    assert bench._checkout() == Path(__file__).resolve().parents[2]
