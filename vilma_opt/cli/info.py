"""``vilma-opt info FILE``: what a capture or a cloud holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import ConfigOpt, SetOpt, VerboseOpt, guarded, print_summary, resolve_config

AsOpt = Annotated[
    Optional[str],
    typer.Option(
        "--as", help="Read the file as a 'capture' or a 'cloud' (default: from the file)."
    ),
]


@guarded
def info_command(
    file: Annotated[
        Path,
        typer.Argument(help="Capture (.e57 .npz .bag ROS2) or cloud (.las .laz .ply .e57 ...)."),
    ],
    as_: AsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Describe a capture (profiles, duration, rate, beams, field of view, invalid share) or a cloud."""
    from ..io import FileKind, guess_kind, open_source, read_cloud
    from ..summary import describe_capture, describe_cloud

    cfg = resolve_config(config, set_)
    kind = FileKind(as_) if as_ else guess_kind(file)
    if kind is FileKind.CAPTURE:
        print_summary(f"capture {file}", describe_capture(open_source(file, cfg)))
    else:
        print_summary(f"cloud {file}", describe_cloud(read_cloud(file)))
