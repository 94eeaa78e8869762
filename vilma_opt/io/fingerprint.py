"""A cheap fingerprint of an input, to notice it being replaced or rewritten during a run.

A run reads its capture twice (the scan pass, then the cloud pass): a file swapped in between
would give theta from one capture and the cloud from another. The fingerprint is taken when the
input is opened and checked again before the second pass and before publishing.
"""

from __future__ import annotations

import hashlib
import os
import stat
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputFileError

_CHUNK = 1 << 16  # bytes hashed at each end of a file: catches an edit that keeps size and mtime

# One file's identity: (name, device, inode, size, mtime_ns, hash of its first and last chunks)
_Entry = tuple[str, int, int, int, int, str]


def _ends_hash(path: Path, size: int) -> str:
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as fh:
        digest.update(fh.read(_CHUNK))
        if size > _CHUNK:
            fh.seek(max(_CHUNK, size - _CHUNK))
            digest.update(fh.read(_CHUNK))
    return digest.hexdigest()


def _entry(path: Path) -> _Entry | None:
    """None when it cannot be seen (the reader reports why); only regular files are read: a FIFO
    or a device would block or never end."""
    try:
        st = os.stat(path)
        regular = stat.S_ISREG(st.st_mode)
        digest = _ends_hash(path, st.st_size) if regular else ""
    except OSError:
        return None
    return (path.name, st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, digest)


def _entries(path: Path) -> tuple[_Entry | None, ...]:
    if path.is_dir():  # a rosbag2 folder: its metadata and every storage file
        return tuple(_entry(p) for p in sorted(path.iterdir()) if p.is_file())
    return (_entry(path),)


@dataclass(frozen=True)
class Fingerprint:
    """An input as it was when opened: :meth:`check` raises if it is no longer that."""

    path: Path
    entries: tuple[_Entry | None, ...]

    @classmethod
    def of(cls, path: str | Path) -> Fingerprint:
        path = Path(path)
        return cls(path, _entries(path))

    def check(self) -> None:
        if _entries(self.path) != self.entries:
            raise InputFileError(
                self.path, "changed while it was being processed; nothing was written"
            )
