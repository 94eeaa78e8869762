"""Captures as a stream of profile chunks: how the pipeline reads its input in bounded memory.

An hour at full Faro resolution is ~342,000 profiles x 8534 beams = 2.9 billion beams, some
50 GB as a :class:`~vilma_opt.model.Capture` grid, which does not fit in RAM. The pipeline
therefore never needs the whole grid: every stage that touches beams (the paper's channel
distances, floor candidates, reconstruction) runs over consecutive chunks of profiles, and only
per-profile quantities (times, theta, floor observations) are held for the whole capture.

A :class:`CaptureSource` is what those stages read: its per-profile times in memory, and its
beams chunk by chunk. Sources:

- :class:`MemorySource`: a capture already in memory (E57 and bag files are read whole);
- :class:`NativeSource`: the native ``.npz`` (stored uncompressed) read member by member at
  file offsets, so a capture of any length is read chunk by chunk straight from the file;
- anything else with the same attributes (the streaming benchmark generates its capture chunk
  by chunk and never holds it whole).
"""

from __future__ import annotations

import json
import tokenize
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from .errors import DataError, InputFileError
from .model import Capture


@runtime_checkable
class CaptureSource(Protocol):
    """A capture read as consecutive chunks of profiles (see the module docstring)."""

    source: str
    n_profiles: int
    n_beams: int
    profile_t_s: np.ndarray  # (P,) float64, strictly increasing

    def chunk(self, start: int, stop: int) -> Capture:
        """Profiles [start, stop) as a capture (their times are the source's)."""
        ...


class MemorySource:
    """A :class:`Capture` in memory, seen as a source."""

    def __init__(self, capture: Capture):
        self.capture = capture
        self.source = capture.source
        self.n_profiles = capture.n_profiles
        self.n_beams = capture.n_beams
        self.profile_t_s = capture.profile_t_s

    def chunk(self, start: int, stop: int) -> Capture:
        if start == 0 and stop >= self.n_profiles:
            return self.capture
        return self.capture.select_profiles(slice(start, stop))


def usable_beams(chunk: Capture, device) -> Capture:
    """``chunk`` with returns outside the device's range limits marked invalid.

    A return nearer than ``device.min_range_m`` or farther than ``max_range_m`` is not one the
    scanner can measure (a glitch, or a placeholder such as 1e9); the bag reader applies the
    same limits from the messages. Every pipeline stage sees the beams through this.
    """
    with np.errstate(invalid="ignore"):
        outside = chunk.valid & ((chunk.range_m < device.min_range_m) | (chunk.range_m > device.max_range_m))
    if not outside.any():
        return chunk
    return Capture(
        profile_t_s=chunk.profile_t_s, angle_rad=chunk.angle_rad, range_m=chunk.range_m,
        intensity=chunk.intensity, valid=chunk.valid & ~outside, point_dt_s=chunk.point_dt_s,
        source=chunk.source, meta=chunk.meta,
    )


def as_source(capture: Capture | CaptureSource) -> CaptureSource:
    return MemorySource(capture) if isinstance(capture, Capture) else capture


def iter_chunks(
    source: CaptureSource, chunk_profiles: int, start: int = 0, stop: int | None = None, *, device=None
) -> Iterator[tuple[int, Capture]]:
    """(first profile, chunk) over profiles [start, stop) in chunks of ``chunk_profiles``;
    with ``device``, through :func:`usable_beams`."""
    stop = source.n_profiles if stop is None else min(stop, source.n_profiles)
    for a in range(start, stop, chunk_profiles):
        chunk = source.chunk(a, min(a + chunk_profiles, stop))
        yield a, chunk if device is None else usable_beams(chunk, device)


class NativeSource:
    """A native ``.npz`` capture whose beams are read from the file chunk by chunk.

    Only ``profile_t_s`` is loaded whole. The file must store its members uncompressed (ours
    always do: :func:`vilma_opt.io.native.write_native_capture` uses ``np.savez``); a
    compressed file is refused with a clear error by :func:`open_native_source`.
    """

    _BEAM_ARRAYS = ("angle_rad", "range_m", "intensity", "valid", "point_dt_s")

    def __init__(self, path: Path, header: dict, profile_t_s: np.ndarray, arrays: dict[str, np.ndarray]):
        self.path = path
        self.source = str(path)
        self.meta = header.get("meta", {})
        self.profile_t_s = profile_t_s
        self.n_profiles = int(profile_t_s.size)
        self._arrays = arrays
        self.n_beams = int(arrays["range_m"].shape[1])

    def chunk(self, start: int, stop: int) -> Capture:
        try:
            parts = {name: np.array(self._arrays[name][start:stop]) for name in self._BEAM_ARRAYS}
            return Capture(
                profile_t_s=self.profile_t_s[start:stop], **parts, source=self.source, meta=self.meta
            )
        except DataError as exc:
            raise InputFileError(self.path, f"profiles {start}-{stop - 1}: {exc}") from None
        except (OSError, ValueError) as exc:  # a file truncated after it was opened
            raise InputFileError(self.path, f"cannot read profiles {start}-{stop - 1}: {exc}") from None


def open_native_source(path: str | Path) -> NativeSource:
    """Open a native ``.npz`` capture for chunked reading (see :class:`NativeSource`).

    Raises :class:`InputFileError` naming the file for anything that is not a complete,
    uncompressed ``vilma-opt-capture`` file.
    """
    from .io.native import FORMAT, VERSION

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = {info.filename.removesuffix(".npy"): info for info in zf.infolist()}
            if "header" not in infos:
                raise InputFileError(path, f"not a {FORMAT} file (no header array)")
            header = json.loads(str(np.load(zf.open(infos["header"]), allow_pickle=False)))
            if not isinstance(header, dict):
                raise InputFileError(path, f"not a {FORMAT} file (its header is not a JSON object)")
            if header.get("format") != FORMAT:
                raise InputFileError(path, f"not a {FORMAT} file (format {header.get('format')!r})")
            if int(header.get("version", 0)) > VERSION:
                raise InputFileError(path, f"written by a newer vilma-opt (format version {header['version']})")
            needed = ("profile_t_s", *NativeSource._BEAM_ARRAYS)
            missing = [n for n in needed if n not in infos]
            if missing:
                raise InputFileError(path, f"missing arrays: {', '.join(missing)}")
            profile_t = np.load(zf.open(infos["profile_t_s"]), allow_pickle=False)
            arrays = {name: _map_member(path, zf, infos[name]) for name in NativeSource._BEAM_ARRAYS}
    except InputFileError:
        raise
    except (zipfile.BadZipFile, EOFError, ValueError, OSError, KeyError, TypeError, AttributeError,
            SyntaxError, tokenize.TokenError, json.JSONDecodeError) as exc:
        # (np.lib.format parses .npy headers with ast/tokenize: a damaged one raises those)
        raise InputFileError(path, f"not a readable .npz capture (truncated or corrupt?): {exc}") from None
    if profile_t.dtype.kind not in "fiu":
        raise InputFileError(path, f"profile_t_s holds {profile_t.dtype}, not numbers")
    profile_t = np.asarray(profile_t, np.float64)
    shape = arrays["range_m"].shape
    for name, arr in arrays.items():
        if arr.ndim != 2 or arr.shape != shape:
            raise InputFileError(path, f"{name} has shape {arr.shape}, range_m has {shape}")
    if profile_t.ndim != 1 or profile_t.size != shape[0]:
        raise InputFileError(path, f"{profile_t.size} profile times but {shape[0]} profiles of ranges")
    if profile_t.size == 0 or shape[1] == 0:
        raise InputFileError(path, "capture holds no profiles")
    if not np.all(np.isfinite(profile_t)) or np.any(np.diff(profile_t) <= 0):
        raise InputFileError(path, "profile times must be finite and increase strictly")
    return NativeSource(path, header, profile_t, arrays)


def _map_member(path: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
    """One stored (uncompressed) ``.npy`` member of the zip, for reading rows at its offset."""
    if info.compress_type != zipfile.ZIP_STORED:
        raise InputFileError(
            path, f"array {info.filename} is compressed; write the capture uncompressed (np.savez) to stream it"
        )
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        local = fh.read(30)
        if len(local) < 30 or local[:4] != b"PK\x03\x04":
            raise InputFileError(path, f"corrupt zip entry for {info.filename}")
        name_len = int.from_bytes(local[26:28], "little")
        extra_len = int.from_bytes(local[28:30], "little")
        fh.seek(info.header_offset + 30 + name_len + extra_len)
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        offset = fh.tell()
    if dtype.hasobject:
        raise InputFileError(path, f"array {info.filename} holds Python objects, not numbers")
    if fortran:  # column-major (not written by vilma-opt): rows are not contiguous, read it whole
        return np.load(zf.open(info), allow_pickle=False)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    if offset + nbytes > path.stat().st_size:
        raise InputFileError(path, f"array {info.filename} is truncated")
    return _Member(path, offset, dtype, tuple(int(n) for n in shape))


class _Member:
    """One stored ``.npy`` member of a zip, read by row ranges with ``pread``-style file reads.

    Not a memory map on purpose: pages of a map stay in the process's resident set as they are
    touched, so a pass over a 50 GB capture would report (and, under pressure, hold) gigabytes;
    plain reads keep the resident set at one chunk.
    """

    def __init__(self, path: Path, offset: int, dtype: np.dtype, shape: tuple[int, ...]):
        self.path, self.offset, self.dtype, self.shape = path, offset, np.dtype(dtype), shape
        self.ndim = len(shape)
        self._row = int(np.prod(shape[1:])) if len(shape) > 1 else 1

    def __getitem__(self, rows: slice) -> np.ndarray:
        start, stop, _ = rows.indices(self.shape[0])
        count = max(stop - start, 0) * self._row
        with open(self.path, "rb") as fh:
            data = np.fromfile(fh, dtype=self.dtype, count=count, offset=self.offset + start * self._row * self.dtype.itemsize)
        if data.size != count:
            raise OSError(f"file ends inside array data (rows {start}-{stop - 1})")
        return data.reshape((max(stop - start, 0), *self.shape[1:]))


# E57 captures with more points than this are read chunk by chunk (vilma_opt.io.e57_stream);
# smaller ones are read whole, which decodes the file once instead of two or three times.
E57_STREAM_MIN_POINTS = 20_000_000


def open_source(path: str | Path, config=None) -> CaptureSource:
    """The capture at ``path`` as a source: native files and large E57 captures chunk by chunk,
    others read whole."""
    path = Path(path)
    if path.suffix.lower() == ".npz" and path.is_file():
        return open_native_source(path)
    if path.suffix.lower() == ".e57" and path.is_file():
        from .config import VilmaConfig
        from .io.e57_stream import e57_point_count, open_e57_source

        cfg = config or VilmaConfig()
        count = e57_point_count(path, cfg.input)
        if count is not None and count > E57_STREAM_MIN_POINTS:
            return open_e57_source(path, cfg.device, cfg.input)
    from .io import read_capture

    return MemorySource(read_capture(path, config))
