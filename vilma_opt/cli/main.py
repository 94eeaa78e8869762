"""The ``vilma-opt`` command line: parses, calls one library function per command, renders.

Each subcommand lives in its own module of this package and is registered here.
"""

from __future__ import annotations

import contextlib
import os
import sys

import typer

from .. import __version__
from . import batch, bench, compare, convert, demo, estimate, info, refine, simulate

app = typer.Typer(
    name="vilma-opt",
    help=(
        "Intrinsic localization of a 2D laser scanner rolling in a wheel (VILMA): "
        "theta(t) from the scan data alone, and the 3D cloud it gives."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

app.command("info")(info.info_command)
app.command("convert")(convert.convert_command)
app.command("refine")(refine.refine_command)
app.command("demo")(demo.demo_command)
app.command("simulate")(simulate.simulate_command)
app.command("estimate")(estimate.estimate_command)
app.command("reconstruct")(estimate.reconstruct_command)
app.command("compare")(compare.compare_command)
app.command("bench")(bench.bench_command)
app.command("batch")(batch.batch_command)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"vilma-opt {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Show the version."
    ),
) -> None:
    """vilma-opt: turn rolling 2D scanner captures into 3D clouds without IMU or odometry."""


def main() -> None:
    from .common import interrupted_exit_code, interruptions

    before = interruptions()
    try:
        app()
    except SystemExit:
        code = interrupted_exit_code(since=before)
        if code is None:
            raise
        # An interrupted run has already removed its staged outputs and printed its line; leave
        # without C++ static destructors: open3d interrupted mid-import prints "leaks" and forces
        # exit status 1 over 130/143.
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code)


if __name__ == "__main__":
    main()
