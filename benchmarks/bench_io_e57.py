"""E57 capture I/O at full resolution: a 30 s capture, 2850 profiles x 8534 beams (24.3 M points).

Writes it with ``write_e57_capture``, then reads it with ``read_e57_capture`` in a fresh Python
process, so the read's wall time and peak resident memory (``ru_maxrss``) are its own. That
process is started before the capture is built: Linux keeps ``ru_maxrss`` across fork and exec,
so a reader forked from the big benchmark process would report the parent's memory. Prints a
table and writes it to ``benchmarks/results/io_e57.md``.

    python -m benchmarks.bench_io_e57 [--profiles 2850] [--beams 8534]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vilma_opt.config import DeviceConfig
from vilma_opt.io.e57_writer import write_e57_capture
from vilma_opt.model import Capture

RESULTS = Path(__file__).resolve().parent / "results" / "io_e57.md"

_READ_IN_CHILD = """
import json, resource, sys, time
from pathlib import Path
from vilma_opt.config import DeviceConfig, InputConfig
from vilma_opt.io.e57 import read_e57_capture
base_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
path = Path(sys.stdin.readline().strip())  # the parent sends it once the file is written
start = time.perf_counter()
capture = read_e57_capture(path, DeviceConfig(), InputConfig())
seconds = time.perf_counter() - start
print(json.dumps({
    "seconds": seconds,
    "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    "base_mb": base_mb,
    "shape": list(capture.range_m.shape),
    "n_valid": capture.n_valid,
}))
"""


def synthetic_capture(n_profiles: int, n_beams: int, device: DeviceConfig) -> Capture:
    """A corridor-like capture: smooth ranges with noise, 5 % dropouts, per-beam times."""
    rng = np.random.default_rng(0)
    half_fov = np.deg2rad(device.field_of_view_deg) / 2
    angle_row = np.linspace(-half_fov, half_fov, n_beams)
    rate = device.profile_rate_hz
    share = device.field_of_view_deg / 360.0
    phase = np.linspace(0, 60 * np.pi, n_profiles)[:, None]
    range_m = 2.0 + 0.8 * np.cos(angle_row[None, :] * 2 + phase)
    range_m += rng.normal(0, 0.003, range_m.shape)
    return Capture(
        profile_t_s=np.arange(n_profiles) / rate,
        angle_rad=np.broadcast_to(angle_row, range_m.shape),
        range_m=range_m,
        intensity=rng.random(range_m.shape, np.float32) * 2000,
        valid=rng.random(range_m.shape) > 0.05,
        point_dt_s=np.broadcast_to(
            (np.arange(n_beams) * share / (rate * n_beams)).astype(np.float32), range_m.shape
        ),
        source="benchmark",
    )


def start_reader() -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", _READ_IN_CHILD],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def read_in_child(reader: subprocess.Popen, path: Path) -> dict:
    out, err = reader.communicate(f"{path}\n")
    if reader.returncode != 0:
        raise RuntimeError(f"the reader process failed:\n{err}")
    return json.loads(out.strip().splitlines()[-1])


def run(n_profiles: int, n_beams: int) -> str:
    reader = start_reader()  # before the capture exists: see the module docstring
    device = DeviceConfig()
    capture = synthetic_capture(n_profiles, n_beams, device)
    n_points = capture.range_m.size
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "capture.e57"
        start = time.perf_counter()
        write_e57_capture(path, capture)
        write_s = time.perf_counter() - start
        size_mb = path.stat().st_size / 1e6
        del capture
        read = read_in_child(reader, path)
    read_s = read["seconds"]
    rows = [
        ("points", f"{n_points / 1e6:.1f} M ({n_profiles} profiles x {n_beams} beams)"),
        ("file size", f"{size_mb:.0f} MB"),
        ("write time", f"{write_s:.1f} s ({n_points / write_s / 1e6:.2f} M points/s)"),
        ("read time", f"{read_s:.1f} s ({n_points / read_s / 1e6:.2f} M points/s)"),
        ("read peak RSS", f"{read['peak_mb']:.0f} MB (after imports: {read['base_mb']:.0f} MB)"),
    ]
    table = ["| measure | value |", "| --- | --- |", *(f"| {k} | {v} |" for k, v in rows)]
    return "\n".join(
        [
            "# E57 capture I/O benchmark",
            "",
            f"`python -m benchmarks.bench_io_e57`, {time.strftime('%Y-%m-%d')}, Python "
            f"{platform.python_version()}, {platform.machine()}; read in a fresh process.",
            "",
            *table,
            "",
        ]
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profiles", type=int, default=2850)
    parser.add_argument("--beams", type=int, default=8534)
    args = parser.parse_args(argv)
    report = run(args.profiles, args.beams)
    print(report)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(report, encoding="utf-8")


if __name__ == "__main__":
    main()
