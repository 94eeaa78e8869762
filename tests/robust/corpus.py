"""The bad-input corpus, generated: small valid files of every format and seeded mutations of them.

Nothing here is stored on disk between runs: every valid file is written by vilma-opt's own
writers (which the round-trip tests check against the readers) into a folder the caller gives,
and every broken file is derived from one by a mutation drawn from a seeded generator, so a case
is fully described by (format, seed, case number).

Formats (``FORMATS``): the key names the file kind and what reads it.

=============  ==================  ==========================================================
key            file                read by
=============  ==================  ==========================================================
``e57``        capture ``.e57``    :func:`vilma_opt.io.read_capture`
``e57-cloud``  cloud ``.e57``      :func:`vilma_opt.io.read_cloud`
``las``        ``.las``            :func:`vilma_opt.io.read_cloud`
``laz``        ``.laz``            :func:`vilma_opt.io.read_cloud`
``ply``        ``.ply``            :func:`vilma_opt.io.read_cloud`
``pcd``        ``.pcd``            :func:`vilma_opt.io.read_cloud`
``bag``        ROS1 ``.bag``       :func:`vilma_opt.io.read_capture`
``db3``        ROS2 sqlite3 bag    :func:`vilma_opt.io.read_capture` (folder with metadata.yaml)
``mcap``       ROS2 MCAP bag       :func:`vilma_opt.io.read_capture` (folder with metadata.yaml)
``npz``        native ``.npz``     :func:`vilma_opt.io.read_capture`
``tum``        TUM trajectory      :func:`vilma_opt.io.read_trajectory`
``theta``      theta CSV           :func:`vilma_opt.io.read_theta`
=============  ==================  ==========================================================
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vilma_opt.model import Capture, Cloud, ThetaSeries, Trajectory

FORMATS = (
    "e57",
    "e57-cloud",
    "las",
    "laz",
    "ply",
    "pcd",
    "bag",
    "db3",
    "mcap",
    "npz",
    "tum",
    "theta",
)
CAPTURE_FORMATS = ("e57", "bag", "db3", "mcap", "npz")
CLOUD_FORMATS = ("e57-cloud", "las", "laz", "ply", "pcd")
# Formats whose every byte is covered by a checksum (E57 pages, zip members): a read that
# succeeds must give back exactly what was written, unless the mutation kept the checksums.
CHECKSUMMED = ("e57", "e57-cloud")
_FILE_NAMES = {
    "e57": "capture.e57",
    "e57-cloud": "cloud.e57",
    "las": "cloud.las",
    "laz": "cloud.laz",
    "ply": "cloud.ply",
    "pcd": "cloud.pcd",
    "bag": "capture.bag",
    "db3": "capture.db3",
    "mcap": "capture.mcap",
    "npz": "capture.npz",
    "tum": "trajectory.tum",
    "theta": "theta.csv",
}


# ------------------------------------------------------------------------------- valid data


def sample_capture(n_profiles: int = 12, n_beams: int = 24, seed: int = 0) -> Capture:
    """A small capture every capture writer can hold (equal angle and time steps, t > 0)."""
    rng = np.random.default_rng(seed)
    fov = math.radians(300.0)
    angles = -fov / 2 + (np.arange(n_beams) + 0.5) * fov / n_beams
    dt = np.arange(n_beams) * (300.0 / 360.0) / (95.0 * n_beams)
    valid = rng.random((n_profiles, n_beams)) > 0.15
    return Capture(
        profile_t_s=10.0 + np.arange(n_profiles) / 95.0,
        angle_rad=np.broadcast_to(angles, (n_profiles, n_beams)),
        range_m=np.where(valid, rng.uniform(0.3, 20.0, (n_profiles, n_beams)), np.nan),
        intensity=rng.uniform(0, 1, (n_profiles, n_beams)).astype(np.float32),
        valid=valid,
        point_dt_s=np.broadcast_to(dt, (n_profiles, n_beams)),
        source="robust corpus",
    )


def sample_cloud(n: int = 300, seed: int = 0) -> Cloud:
    rng = np.random.default_rng(seed)
    return Cloud(
        points_xyz=rng.uniform(-10, 10, (n, 3)),
        t_s=np.sort(rng.uniform(0, 5, n)),
        intensity=rng.uniform(0, 1, n).astype(np.float32),
        profile_index=rng.integers(0, 500, n),
        beam_index=rng.integers(0, 1000, n).astype(np.int32),
    )


def sample_trajectory(n: int = 40) -> Trajectory:
    t = 10.0 + np.arange(n) / 95.0
    half = 0.5 * np.linspace(0, 3.0, n)
    quat = np.column_stack([np.sin(half), np.zeros(n), np.zeros(n), np.cos(half)])
    pos = np.column_stack([np.zeros(n), np.linspace(0, 1, n), np.full(n, 0.25)])
    return Trajectory(t_s=t, positions_xyz=pos, quat_xyzw=quat)


def sample_theta(n: int = 40) -> ThetaSeries:
    t = 10.0 + np.arange(n) / 95.0
    return ThetaSeries(t_s=t, theta_rad=np.linspace(0.0, 3.0, n))


@dataclass(frozen=True)
class Sample:
    """A valid file (or bag folder) of one format, and the object it holds."""

    fmt: str
    root: Path  # the file, or the bag folder, to copy for a case
    target: str  # what the reader is given, relative to root's parent
    mutable: tuple[str, ...]  # files that mutations touch, relative to root's parent
    value: object  # what the reader returned for the valid file

    @property
    def kind(self) -> str:
        if self.fmt in CAPTURE_FORMATS:
            return "capture"
        if self.fmt in CLOUD_FORMATS:
            return "cloud"
        return "trajectory" if self.fmt == "tum" else "theta"


def write_sample(fmt: str, folder: Path, seed: int = 0) -> Sample:
    """Write the valid sample of ``fmt`` into ``folder`` (created) and read it back."""
    from vilma_opt import io

    folder.mkdir(parents=True, exist_ok=True)
    name = _FILE_NAMES[fmt]
    path = folder / name
    if fmt in CAPTURE_FORMATS:
        io.write_capture(path, sample_capture(seed=seed))
    elif fmt in CLOUD_FORMATS:
        io.write_cloud(path, sample_cloud(seed=seed))
    elif fmt == "tum":
        io.write_trajectory(path, sample_trajectory())
    else:
        io.write_theta(path, sample_theta())
    if fmt in ("db3", "mcap"):  # a rosbag2 folder: dir/capture/{capture.db3, metadata.yaml}
        root = path.with_suffix("")
        storage = next(p for p in root.iterdir() if p.suffix == f".{fmt}")
        target = f"{root.name}/{storage.name}"
        mutable = (target, f"{root.name}/metadata.yaml")
    else:
        root, target, mutable = path, name, (name,)
    value = read_format(fmt, folder / target)
    return Sample(fmt, root, target, mutable, value)


def read_format(fmt: str, path: Path, config=None):
    """The library reader of ``fmt`` (through vilma_opt.io's dispatch, as the CLI reads)."""
    from vilma_opt import io

    if fmt in CAPTURE_FORMATS:
        return io.read_capture(path, config)
    if fmt in CLOUD_FORMATS:
        return io.read_cloud(path)
    if fmt == "tum":
        return io.read_trajectory(path)
    return io.read_theta(path)


def copy_sample(sample: Sample, folder: Path) -> Path:
    """Copy the sample's file or folder into ``folder``; return the path to read."""
    folder.mkdir(parents=True, exist_ok=True)
    dest = folder / sample.root.name
    if sample.root.is_dir():
        shutil.copytree(sample.root, dest)
    else:
        shutil.copyfile(sample.root, dest)
    return folder / sample.target


# ------------------------------------------------------------------------------- mutations


def truncate(data: bytes, rng: np.random.Generator, donor: bytes) -> tuple[bytes, str]:
    where = rng.choice(["header", "anywhere", "last"], p=[0.3, 0.6, 0.1])
    if where == "last" or len(data) < 2:
        cut = max(len(data) - 1, 0)
    elif where == "header":
        cut = int(rng.integers(0, min(len(data), 256)))
    else:
        cut = int(rng.integers(0, len(data)))
    return data[:cut], f"truncate at {cut} of {len(data)}"


def flip_bits(data: bytes, rng: np.random.Generator, donor: bytes) -> tuple[bytes, str]:
    if not data:
        return data, "flip nothing (empty)"
    out = bytearray(data)
    count = int(rng.integers(1, 9))
    places = rng.integers(0, len(out), count)
    bits = rng.integers(0, 8, count)
    for p, b in zip(places, bits):
        out[p] ^= 1 << int(b)
    return bytes(out), f"flip {count} bits at {sorted(int(p) for p in places)}"


def splice(data: bytes, rng: np.random.Generator, donor: bytes) -> tuple[bytes, str]:
    """Replace a span with a span of another valid file of the same format (or of itself)."""
    source = donor if donor and rng.random() < 0.5 else data
    if not data or not source:
        return data, "splice nothing (empty)"
    n = int(rng.integers(1, max(2, min(len(data), len(source), 4096))))
    a = int(rng.integers(0, max(1, len(data) - n + 1)))
    b = int(rng.integers(0, max(1, len(source) - n + 1)))
    what = "donor" if source is donor else "itself"
    return data[:a] + source[b : b + n] + data[a + n :], f"splice {n} bytes of {what}@{b} at {a}"


def zero_block(data: bytes, rng: np.random.Generator, donor: bytes) -> tuple[bytes, str]:
    if not data:
        return data, "zero nothing (empty)"
    n = int(rng.integers(1, min(len(data), 4096) + 1))
    a = int(rng.integers(0, len(data) - n + 1))
    fill = 0xFF if rng.random() < 0.2 else 0x00
    return data[:a] + bytes([fill]) * n + data[a + n :], f"fill {n} bytes at {a} with {fill:#04x}"


def duplicate_chunk(data: bytes, rng: np.random.Generator, donor: bytes) -> tuple[bytes, str]:
    """Insert a copy of a chunk elsewhere (the file grows), sometimes page-aligned for E57."""
    if not data:
        return data, "duplicate nothing (empty)"
    if rng.random() < 0.3 and len(data) >= 2048:  # whole 1 KiB pages: E57 page CRCs stay valid
        pages = len(data) // 1024
        k = int(rng.integers(1, min(pages, 4) + 1))
        a = 1024 * int(rng.integers(0, pages - k + 1))
        at = 1024 * int(rng.integers(0, pages + 1))
        return data[:at] + data[a : a + 1024 * k] + data[at:], f"duplicate pages {a}+{k}K at {at}"
    n = int(rng.integers(1, min(len(data), 4096) + 1))
    a = int(rng.integers(0, len(data) - n + 1))
    at = int(rng.integers(0, len(data) + 1))
    return data[:at] + data[a : a + n] + data[at:], f"duplicate {n} bytes@{a} at {at}"


def garbage(data: bytes, rng: np.random.Generator, donor: bytes) -> tuple[bytes, str]:
    """Random bytes, sometimes behind the file's own first bytes (a valid-looking magic)."""
    n = int(rng.integers(0, 8192))
    noise = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    if rng.random() < 0.5:
        keep = int(rng.integers(1, min(len(data), 512) + 1)) if data else 0
        return data[:keep] + noise, f"keep {keep} bytes then {n} random bytes"
    return noise, f"{n} random bytes"


# --- E57 with the page checksums recomputed: damage that libE57's CRC check cannot see


def _crc32c_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_CRC_TABLE = _crc32c_table()
E57_PAGE = 1024


def crc32c(data: bytes) -> int:
    c = 0xFFFFFFFF
    table = _CRC_TABLE
    for x in data:
        c = table[(c ^ x) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def e57_logical(data: bytes) -> bytearray:
    """The E57 file's bytes without the 4-byte CRC that ends each 1 KiB page."""
    out = bytearray()
    for start in range(0, len(data) - len(data) % E57_PAGE, E57_PAGE):
        out += data[start : start + E57_PAGE - 4]
    return out


def e57_physical(logical: bytes) -> bytes:
    """Pages of 1020 logical bytes, each followed by its CRC-32C (big-endian), as libE57 does."""
    body = E57_PAGE - 4
    out = bytearray()
    for start in range(0, len(logical), body):
        page = bytes(logical[start : start + body])
        out += page + crc32c(page).to_bytes(4, "big")
    return bytes(out)


def e57_xml_span(logical: bytes) -> tuple[int, int]:
    """(logical start, length) of the XML section, from the file header."""
    import struct

    _, _, _, xml_offset, xml_length, _ = struct.unpack_from("<IIQQQQ", logical, 8)
    start = xml_offset - 4 * (xml_offset // E57_PAGE)  # physical to logical offset
    return start, xml_length


def e57_crc_kept(data: bytes, rng: np.random.Generator, donor: bytes) -> tuple[bytes, str]:
    """Damage an E57 file, then recompute every page CRC so libE57 parses what it finds.

    Either a number in the XML header is replaced by another of the same length (a record
    count, a file offset, an index bound, a field's limits, ...), or bytes anywhere (header,
    XML, binary sections) are flipped or zeroed.
    """
    import re

    if len(data) < E57_PAGE or len(data) % E57_PAGE:
        return flip_bits(data, rng, donor)
    logical = e57_logical(data)
    start, length = e57_xml_span(logical)
    xml = bytes(logical[start : start + length])
    numbers = [m.span() for m in re.finditer(rb"-?\d+", xml)]
    choice = rng.random()
    if choice < 0.5 and numbers:
        a, b = numbers[int(rng.integers(0, len(numbers)))]
        width = b - a
        style = rng.choice(["max", "zero", "negative", "random"])
        if style == "max":
            new = b"9" * width
        elif style == "zero":
            new = b"0".rjust(width, b"0")
        elif style == "negative" and width >= 2:
            new = b"-" + b"9" * (width - 1)
        else:
            new = b"".join(bytes([48 + int(d)]) for d in rng.integers(0, 10, width))
        logical[start + a : start + b] = new
        what = f"XML number {xml[a:b].decode()} -> {new.decode()} at XML byte {a}"
    elif choice < 0.8:
        out, what = flip_bits(bytes(logical), rng, donor)
        logical = bytearray(out)
    else:
        out, what = zero_block(bytes(logical), rng, donor)
        logical = bytearray(out)
    return e57_physical(logical), f"{what}, CRCs recomputed"


MUTATIONS: dict[str, Callable[[bytes, np.random.Generator, bytes], tuple[bytes, str]]] = {
    "truncate": truncate,
    "flip": flip_bits,
    "splice": splice,
    "zero": zero_block,
    "duplicate": duplicate_chunk,
    "garbage": garbage,
}


def mutate_sample(
    sample: Sample,
    folder: Path,
    rng: np.random.Generator,
    donor: bytes = b"",
    mutation: str | None = None,
) -> tuple[Path, str]:
    """Copy ``sample`` into ``folder`` and damage one of its files; return (path to read, what)."""
    path = copy_sample(sample, folder)
    names = sample.mutable
    # The storage file of a bag folder takes most of the damage; its metadata.yaml some.
    rel = (
        names[0]
        if len(names) == 1 or rng.random() < 0.8
        else names[int(rng.integers(1, len(names)))]
    )
    victim = folder / rel
    if mutation is None:
        choices = list(MUTATIONS) + (["e57-crc"] * 3 if sample.fmt in CHECKSUMMED else [])
        mutation = str(rng.choice(choices))
    mutate = e57_crc_kept if mutation == "e57-crc" else MUTATIONS[mutation]
    data, what = mutate(victim.read_bytes(), rng, donor)
    victim.write_bytes(data)
    return path, f"{rel}: {what}"


# ------------------------------------------------------------------------------- checking


def _same_arrays(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))


def same_value(a: object, b: object) -> bool:
    """Equal data objects (NaN equal to NaN)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, Capture):
        names = ("profile_t_s", "angle_rad", "range_m", "intensity", "valid", "point_dt_s")
    elif isinstance(a, Cloud):
        names = ("points_xyz", "t_s", "intensity", "profile_index", "beam_index")
    elif isinstance(a, Trajectory):
        names = ("t_s", "positions_xyz", "quat_xyzw")
    else:
        names = ("t_s", "theta_rad")
    return all(_same_arrays(getattr(a, n), getattr(b, n)) for n in names)


def must_be_exact(sample: Sample, what: str) -> bool:
    """Whether a successful read after mutation ``what`` must give the original back."""
    return sample.fmt in CHECKSUMMED and "CRCs recomputed" not in what and "pages" not in what


def check_result(sample: Sample, value: object, file_bytes: int, exact: bool = False) -> str | None:
    """None when a successful read of a damaged file is acceptable, else what is wrong.

    Acceptable: an object of the right type that keeps its own invariants (the constructors
    check them) and is no larger than the file can hold; for E57 files (every page under a
    CRC) exactly the original, unless whole pages were duplicated (their CRCs stay right).
    """
    expected = {"capture": Capture, "cloud": Cloud, "trajectory": Trajectory, "theta": ThetaSeries}
    kind = expected[sample.kind]
    if not isinstance(value, kind):
        return f"returned a {type(value).__name__}, not a {kind.__name__}"
    if isinstance(value, Capture):
        size = value.n_valid
    elif isinstance(value, Cloud):
        size = len(value)
    else:
        size = len(value)
    if size > 64 * max(file_bytes, 1):
        return f"holds {size} items, more than a {file_bytes}-byte file can"
    if exact and not same_value(value, sample.value):
        return "the values differ from the valid file's, though every checksum matched"
    return None


def e57_edit_xml(data: bytes, old: bytes, new: bytes, count: int = 1) -> bytes:
    """The E57 file with ``old`` replaced by ``new`` in its XML section and every CRC right.

    The XML section ends the file (libE57 writes it last), so it may grow or shrink: the file
    header's XML length and physical file length are rewritten to match.
    """
    import struct

    logical = e57_logical(data)
    start, length = e57_xml_span(logical)
    xml = bytes(logical[start : start + length])
    if old not in xml:
        raise ValueError(f"{old!r} not in the XML section")
    xml = xml.replace(old, new, count)
    body = E57_PAGE - 4
    logical = logical[:start] + xml
    logical += bytes(-len(logical) % body)
    pages = len(logical) // body
    major, minor, _, xml_offset, _, page_size = struct.unpack_from("<IIQQQQ", logical, 8)
    struct.pack_into(
        "<IIQQQQ", logical, 8, major, minor, pages * E57_PAGE, xml_offset, len(xml), page_size
    )
    return e57_physical(logical)
