"""Finding a campaign's captures: folders (optionally recursive), explicit paths and lists of
paths, and one output folder name for each (names that collide take their folder's)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from ..errors import InputFileError
from ..io import CAPTURE_SUFFIXES, is_capture_file, is_rosbag2_dir

LIST_SUFFIXES = {".txt", ".lst", ".list"}  # a capture list: one path a line
SUMMARY_CSV = (
    "batch_summary.csv"  # the batch's own files in OUT: no capture's folder takes their names
)
SUMMARY_MD = "batch_summary.md"


def _scan_folder(folder: Path, recursive: bool, exclude: Sequence[Path]) -> list[Path]:
    found: list[Path] = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith(".") or any(_same_or_inside(entry, x) for x in exclude):
            continue
        if is_rosbag2_dir(entry):
            found.append(entry)
        elif entry.is_dir():
            if recursive:
                found.extend(_scan_folder(entry, recursive, exclude))
        elif is_capture_file(entry):
            found.append(entry)
    return found


def _same_or_inside(path: Path, other: Path) -> bool:
    try:
        path.resolve().relative_to(other.resolve())
    except ValueError:
        return False
    return True


def read_capture_list(path: Path) -> list[Path]:
    """Paths one per line (blank lines and ``#`` comments skipped), relative to the list's folder."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(path, f"cannot read the capture list ({exc})") from None
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            p = Path(line).expanduser()
            out.append(p if p.is_absolute() else path.parent / p)
    return out


def discover_captures(
    inputs: Sequence[str | Path], *, recursive: bool = False, exclude: Sequence[str | Path] = ()
) -> list[Path]:
    """The captures named by ``inputs``, absolute, each once, in the order given.

    Each input is a capture (a file with a capture suffix, or a rosbag2 folder), a folder (its
    capture files and rosbag2 folders, sorted; with ``recursive`` also those of its subfolders;
    hidden entries, E57 files holding clouds and anything under ``exclude`` skipped), or a text
    file listing captures one per line (``@FILE``, or a file ending in .txt/.lst/.list). Listed
    captures that do not exist are kept: their runs report "file not found" as error rows.
    """
    excluded = [Path(x) for x in exclude]
    found: list[Path] = []
    for item in inputs:
        text = str(item)
        if text.startswith("@"):
            found.extend(read_capture_list(Path(text[1:])))
            continue
        path = Path(item)
        if not path.exists():
            raise InputFileError(path, "file not found")
        if is_rosbag2_dir(path):
            found.append(path)
        elif path.is_dir():
            found.extend(_scan_folder(path, recursive, excluded))
        elif path.suffix.lower() in LIST_SUFFIXES:
            found.extend(read_capture_list(path))
        elif path.suffix.lower() in CAPTURE_SUFFIXES:
            found.append(path)
        else:
            raise InputFileError(
                path, f"not a capture ({path.suffix or 'no suffix'}), folder or capture list (.txt)"
            )
    seen: set[Path] = set()
    out = []
    for p in found:
        p = Path(os.path.abspath(p.expanduser()))
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            out.append(p)
    return out


def output_names(captures: Sequence[Path]) -> list[str]:
    """One output folder name per capture: its stem, disambiguated where stems collide.

    Colliding stems take the folders between the captures' common parent and the capture
    (``day1/scan.npz`` and ``day2/scan.npz`` -> ``day1-scan``, ``day2-scan``); still colliding
    ones (``scan.npz`` beside ``scan.e57``) their suffix (``scan-npz``), and any left a number.
    The names depend only on the colliding captures, so adding an unrelated capture to a
    campaign does not rename the others' folders.
    """

    def stem(p: Path) -> str:
        return p.name if p.is_dir() or not p.suffix else p.stem

    names = [stem(p) for p in captures]
    reserved = {SUMMARY_CSV.lower(), SUMMARY_MD.lower()}

    def collisions() -> dict[str, list[int]]:
        groups: dict[str, list[int]] = {}
        for i, n in enumerate(names):
            groups.setdefault(n.lower(), []).append(i)
        return {k: v for k, v in groups.items() if len(v) > 1 or k in reserved}

    for idx in collisions().values():
        if len(idx) < 2:
            continue
        root = Path(os.path.commonpath([str(captures[i].parent) for i in idx]))
        for i in idx:
            parts = captures[i].parent.relative_to(root).parts
            names[i] = "-".join([*parts, names[i]])
    for idx in collisions().values():
        for i in idx:
            suffix = captures[i].suffix.lstrip(".").lower()
            names[i] = f"{names[i]}-{suffix}" if suffix else f"{names[i]}-capture"
    for idx in collisions().values():
        for k, i in enumerate(idx[1:], start=2):
            names[i] = f"{names[i]}-{k}"
    return names
