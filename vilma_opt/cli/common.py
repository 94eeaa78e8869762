"""What every subcommand shares: options, config loading, error handling, summary and progress.

Heavy libraries are imported inside the commands, never here, so ``vilma-opt --help`` is instant.
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from ..config import VilmaConfig, config_to_toml, load_config
from ..errors import ConfigError, InputFileError, VilmaError

ConfigOpt = Annotated[
    Optional[Path],
    typer.Option("--config", "-c", help="TOML config (default: the paper's device, configs/vilma.toml)."),
]
SetOpt = Annotated[
    Optional[list[str]],
    typer.Option("--set", help="Override one config value: section.key=value (repeatable)."),
]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Output folder.")]
VerboseOpt = Annotated[bool, typer.Option("--verbose", "-v", help="Show tracebacks and details.")]

EXIT_INPUT = 2
EXIT_INTERNAL = 1


def err_console():
    from rich.console import Console

    return Console(stderr=True, highlight=False, soft_wrap=True)


def out_console():
    from rich.console import Console

    return Console(highlight=False)


def guarded(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn package errors into one line on stderr and a non-zero exit (traceback with -v)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        verbose = bool(kwargs.get("verbose", False))
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except VilmaError as exc:
            if verbose:
                raise
            err_console().print(f"vilma-opt: error: {_one_line(str(exc))}", markup=False)
            raise typer.Exit(EXIT_INPUT) from None
        except KeyboardInterrupt:
            err_console().print("vilma-opt: interrupted; no output was published", markup=False)
            raise typer.Exit(130) from None
        except MemoryError:
            err_console().print("vilma-opt: error: out of memory", markup=False)
            raise typer.Exit(EXIT_INTERNAL) from None
        except Exception as exc:  # noqa: BLE001 - the CLI's last line of defence
            if verbose:
                raise
            name = type(exc).__name__
            err_console().print(
                f"vilma-opt: internal error: {name}: {_one_line(str(exc))} (run with -v for the traceback)",
                markup=False,
            )
            raise typer.Exit(EXIT_INTERNAL) from None

    return wrapper


def _one_line(text: str) -> str:
    return " ".join(text.split())


def resolve_config(config: Optional[Path], sets: Optional[Sequence[str]]) -> VilmaConfig:
    return load_config(config, tuple(sets or ()))


def write_resolved_config(path: Path, config: VilmaConfig) -> None:
    """The resolved configuration beside a run's outputs, so the run can be repeated."""
    from ..io.atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(config_to_toml(config), encoding="utf-8")


def print_summary(title: str, rows: Sequence[tuple[str, Any]]) -> None:
    from rich.table import Table

    table = Table(title=title, show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    for key, value in rows:
        table.add_row(str(key), str(value))
    out_console().print(table)


@contextmanager
def progress(description: str, total: float | None = None) -> Iterator[Callable[[float, float], None]]:
    """A progress bar on stderr; yields ``update(done, total)`` for library callbacks.

    Silent when stderr is not a terminal (CI logs stay readable).
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    disable = not sys.stderr.isatty()
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console(),
        disable=disable,
        transient=True,
    ) as bar:
        task = bar.add_task(description, total=total)

        def update(done: float, total_: float) -> None:
            bar.update(task, completed=done, total=total_)

        yield update


class StageTimer:
    """Wall time per named stage, for reports."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


def fail(path: Path | str, problem: str) -> None:
    """Raise the one-line input error the CLI prints."""
    raise InputFileError(path, problem)


__all__ = [
    "ConfigOpt",
    "SetOpt",
    "OutOpt",
    "VerboseOpt",
    "ConfigError",
    "guarded",
    "resolve_config",
    "write_resolved_config",
    "print_summary",
    "progress",
    "StageTimer",
    "fail",
]
