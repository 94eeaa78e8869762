"""The native capture format: one uncompressed ``.npz`` (a zip of ``.npy`` arrays).

Why this format: any numpy reads it (``np.load(path)``), with no extra library; arrays are stored
raw, so writing and reading run at disk speed and values round-trip bit for bit.

Layout (format ``vilma-opt-capture``, version 1). P profiles, B beams per profile:

=================  ==========  =========  ==================================================
array              dtype       shape      meaning
=================  ==========  =========  ==================================================
``header``         str (0-d)   ()         JSON: ``format``, ``version``, ``source``, ``meta``
``profile_t_s``    float64     (P,)       time of each profile's first beam, seconds
``angle_rad``      float64     (P, B)     beam angle atan2(X, Z) in the sensor frame
``range_m``        float64     (P, B)     in-plane range hypot(X, Z), metres
``intensity``      float32     (P, B)     intensity as recorded
``valid``          bool        (P, B)     usable return
``point_dt_s``     float32     (P, B)     beam time after its profile's first beam
=================  ==========  =========  ==================================================
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from ..errors import DataError, InputFileError
from ..model import Capture
from .atomic import atomic_path

FORMAT = "vilma-opt-capture"
VERSION = 1
_ARRAYS = ("profile_t_s", "angle_rad", "range_m", "intensity", "valid", "point_dt_s")


def write_native_capture(path: Path, capture: Capture) -> None:
    header = json.dumps(
        {"format": FORMAT, "version": VERSION, "source": capture.source, "meta": _jsonable(capture.meta)}
    )
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                header=np.array(header),
                **{name: np.ascontiguousarray(getattr(capture, name)) for name in _ARRAYS},
            )


def _check_members(path: Path) -> None:
    """Each member's .npy header must describe exactly the bytes the member holds.

    numpy allocates the array a header announces before reading (and before the zip CRC is
    checked at the member's end), so a damaged shape would ask for terabytes.
    """
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                else:
                    shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                if dtype.hasobject:
                    raise InputFileError(path, f"array {info.filename} holds Python objects")
                expected = fh.tell() + int(np.prod(shape, dtype=object)) * dtype.itemsize
                if expected != info.file_size:
                    raise InputFileError(
                        path,
                        f"array {info.filename} announces shape {shape} of {dtype} "
                        f"({expected} bytes) but holds {info.file_size} bytes (truncated or corrupt)",
                    )


def read_native_capture(path: Path) -> Capture:
    try:
        _check_members(path)
        with np.load(path, allow_pickle=False) as npz:
            names = set(npz.files)
            if "header" not in names:
                raise InputFileError(path, f"not a {FORMAT} file (no header array)")
            header = json.loads(str(npz["header"]))
            if not isinstance(header, dict):
                raise InputFileError(path, f"not a {FORMAT} file (header is not a JSON object)")
            if header.get("format") != FORMAT:
                raise InputFileError(path, f"not a {FORMAT} file (format {header.get('format')!r})")
            if int(header.get("version", 0)) > VERSION:
                raise InputFileError(
                    path, f"written by a newer vilma-opt (format version {header['version']})"
                )
            missing = [n for n in _ARRAYS if n not in names]
            if missing:
                raise InputFileError(path, f"missing arrays: {', '.join(missing)}")
            arrays = {name: npz[name] for name in _ARRAYS}
    except InputFileError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError, TypeError, OSError,
            KeyError, NotImplementedError, RuntimeError, json.JSONDecodeError) as exc:
        text = " ".join(str(exc).split())[:200]
        raise InputFileError(path, f"not a readable .npz capture (truncated or corrupt?): {text}") from None
    meta = header.get("meta", {})
    if not isinstance(meta, dict):
        raise InputFileError(path, f"not a {FORMAT} file (header is not a JSON object with meta)")
    try:
        capture = Capture(**arrays, source=str(path), meta=meta)
    except (DataError, ValueError, TypeError) as exc:
        raise InputFileError(path, str(exc)) from None
    if capture.n_valid == 0:  # as the E57 and bag readers: nothing to work with
        raise InputFileError(path, f"the capture's {capture.n_profiles} profiles hold no valid beams")
    return capture


def _jsonable(meta: object) -> object:
    try:
        json.dumps(meta)
        return meta
    except TypeError:
        return {str(k): str(v) for k, v in dict(meta).items()}  # type: ignore[call-overload]
