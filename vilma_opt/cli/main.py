"""The ``vilma-opt`` command line: parses, calls one library function per command, renders.

Each subcommand lives in its own module of this package and is registered here.
"""

from __future__ import annotations

import os
import signal
from typing import Any


def _leave_on_interrupt(signum: int, frame: Any) -> None:
    """Ctrl-C before a command has set its own handlers (the imports take a few tenths of a
    second): nothing has been read or written yet, so leave at once with one line instead of
    the traceback of whichever import was running."""
    try:
        os.write(2, b"vilma-opt: interrupted; no output was published\n")
    except OSError:
        pass
    os._exit(130)


def _set_startup_interrupt() -> Any:
    """Install :func:`_leave_on_interrupt`; returns the handler it replaced (None: not set, an
    inherited "ignore" is respected, and only the main thread may set handlers)."""
    try:
        previous = signal.getsignal(signal.SIGINT)
        if previous is signal.SIG_IGN:
            return None
        signal.signal(signal.SIGINT, _leave_on_interrupt)
    except ValueError:  # imported by a worker thread
        return None
    return signal.SIG_DFL if previous is None else previous


def _restore_interrupt(previous: Any) -> None:
    if previous is not None:
        signal.signal(signal.SIGINT, previous)


_importer_interrupt = _set_startup_interrupt()

import contextlib  # noqa: E402 - after the handler: the imports below are the slow part
import sys  # noqa: E402

import typer  # noqa: E402

from .. import __version__  # noqa: E402
from . import (  # noqa: E402
    batch,
    bench,
    calibrate,
    compare,
    convert,
    demo,
    estimate,
    info,
    refine,
    simulate,
)
from .usage import HELP_OPTIONS, PROG, Command, Group  # noqa: E402

# The imports are done: the importer (a test runner, a program embedding the app) gets its
# handler back; main() sets the startup one again until a command sets its own.
_restore_interrupt(_importer_interrupt)

app = typer.Typer(
    name=PROG,
    cls=Group,
    context_settings=HELP_OPTIONS,
    help=(
        "Intrinsic localization of a 2D laser scanner rolling in a wheel (VILMA): "
        "theta(t) from the scan data alone, and the 3D cloud it gives."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

app.command("info", cls=Command)(info.info_command)
app.command("convert", cls=Command)(convert.convert_command)
app.command("refine", cls=Command)(refine.refine_command)
app.command("calibrate", cls=Command)(calibrate.calibrate_command)
app.command("demo", cls=Command)(demo.demo_command)
app.command("simulate", cls=Command)(simulate.simulate_command)
app.command("estimate", cls=Command)(estimate.estimate_command)
app.command("reconstruct", cls=Command)(estimate.reconstruct_command)
app.command("compare", cls=Command)(compare.compare_command)
app.command("bench", cls=Command)(bench.bench_command)
app.command("batch", cls=Command)(batch.batch_command)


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


def _open_standard_streams() -> None:
    """Standard streams a run can always write to, whatever the caller left it.

    A closed descriptor (``2>&-``) is opened on /dev/null: else the first file the run opens
    would get descriptor 2 and every library warning would land in an output. A character the
    stream's encoding cannot show (``PYTHONIOENCODING=ascii`` and a name with an accent) is
    escaped rather than raised.
    """
    for fd, name, mode in ((0, "stdin", "r"), (1, "stdout", "w"), (2, "stderr", "w")):
        try:
            os.fstat(fd)
        except OSError:
            null = os.open(os.devnull, os.O_RDWR)  # the lowest free descriptor: ``fd``
            if null != fd:
                os.dup2(null, fd)
                os.close(null)
        if getattr(sys, name) is None:
            setattr(sys, name, open(fd, mode, closefd=False))  # noqa: SIM115 - lives as long as sys
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.reconfigure(errors="backslashreplace")


def _flush_standard_streams() -> None:
    """Flush stdout and stderr now, best effort: the exit status says whether the run
    succeeded, not whether anyone was still reading."""
    from .common import drop_stream

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a reader gone, a full device
            drop_stream(stream)


def main() -> None:
    previous = _set_startup_interrupt()  # parsing and kernel loading, before guarded's own
    _open_standard_streams()
    from .common import interrupted_exit_code, interruptions

    before = interruptions()
    try:
        app(prog_name=PROG)
    except SystemExit:
        _restore_interrupt(previous)
        code = interrupted_exit_code(since=before)
        if code is None:
            _flush_standard_streams()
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
