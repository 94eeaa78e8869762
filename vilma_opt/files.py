"""What an input path must be before it is opened: a regular file (or a folder where a folder
is the format), of a plausible size.

Opening anything else goes wrong in ways that name no file: ``/dev/zero`` (or a link to it) is
read until the memory runs out, a FIFO blocks for ever on open, a folder fails deep inside a
reader. :func:`os.stat` follows links and never blocks, so the check costs one system call.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

_KINDS = (
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def input_problem(
    path: str | Path, *, max_bytes: int | None = None, folder_ok: bool = False
) -> str | None:
    """Why ``path`` cannot be read as an input (None when it can): missing, a folder (unless
    ``folder_ok``), a FIFO, device or socket (directly or through a link), or over ``max_bytes``."""
    try:
        info = os.stat(path)
    except FileNotFoundError:
        return "file not found"
    except OSError as exc:  # a link loop, a name too long, no permission on a folder above
        return f"cannot read ({exc.strerror or exc})"
    if stat.S_ISDIR(info.st_mode):
        return None if folder_ok else "is a folder, not a file"
    if not stat.S_ISREG(info.st_mode):
        kind = next((name for test, name in _KINDS if test(info.st_mode)), "not a file")
        target = f" at {os.path.realpath(path)}" if os.path.islink(path) else ""
        return f"not a regular file ({kind}{target}); give the file itself"
    if max_bytes is not None and info.st_size > max_bytes:
        return f"{info.st_size:,} bytes, more than the {max_bytes:,} a file of this kind can hold"
    return None
