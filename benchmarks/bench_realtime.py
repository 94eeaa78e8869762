"""Is the pipeline faster than the scanner? A 30 s capture at full resolution through ``refine``.

``vilma-opt simulate --scene hallway --duration 30 --beams 8534`` makes the capture (not timed),
then ``vilma-opt refine`` runs on it as a user runs it, in a subprocess: read, the scan pass, the
start and the refinement, then the cloud pass (Eq. 8, the sin(theta) filter, the tiled statistical
outlier filter with the paper's rule, the LAZ writer), writing cloud.laz only
(``output.cloud_formats = ["laz"]``). Reported: the wall time against the capture's 30 s, the
stages' times from report.json, the peak resident memory (the child's ru_maxrss) and the outlier
filter's summary. Writes ``benchmarks/results/realtime_30s_8534.md`` and ``.json``. Run:
``python -m benchmarks.bench_realtime [--capture capture.npz] [--repeat 2]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DURATION_S = 30.0
BEAMS = 8534


def _cli() -> list[str]:
    return [sys.executable, "-m", "vilma_opt.cli.main"]


def simulate(out: Path) -> Path:
    subprocess.run(
        [*_cli(), "simulate", "--scene", "hallway", "--duration", str(DURATION_S), "--beams",
         str(BEAMS), "--capture-format", "npz", "--cloud-format", "laz", "-o", str(out)],
        check=True, capture_output=True,
    )
    return out / "capture.npz"


def refine(capture: Path, out: Path) -> dict[str, Any]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    done = subprocess.run(
        [*_cli(), "refine", str(capture), "-o", str(out), "--set", 'output.cloud_formats=["laz"]'],
        capture_output=True, text=True,
    )
    wall = time.perf_counter() - t
    if done.returncode != 0:
        raise RuntimeError(f"refine failed (exit {done.returncode}): {done.stderr[-500:]}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    report = json.loads((out / "report.json").read_text())
    return {
        "wall_s": wall,
        "cpu_s": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
        "peak_rss_mb": after.ru_maxrss / 1024.0,  # the largest child so far
        "report": report,
        "laz_bytes": (out / "cloud.laz").stat().st_size,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capture", type=Path, help="an existing 30 s capture (default: simulate)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS / "realtime_30s_8534")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="vilma-realtime-") as tmp:
        work = Path(tmp)
        capture = args.capture or simulate(work / "sim")
        runs = [refine(capture, work / f"refine{i}") for i in range(args.repeat)]
    walls = [r["wall_s"] for r in runs]
    last = runs[-1]
    rep = last["report"]
    result = {
        "capture_s": DURATION_S,
        "beams": BEAMS,
        "walls_s": walls,
        "wall_s": statistics.median(walls),
        "cpu_s": last["cpu_s"],
        "peak_rss_mb": last["peak_rss_mb"],
        "laz_mb": last["laz_bytes"] / 1e6,
        "valid_points": rep["capture"]["valid_points"],
        "cloud_points": rep["cloud"]["points"],
        "outlier_filter": rep["cloud"]["outlier_filter"],
        "stage_s": rep["seconds"],
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_average": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d"),
    }
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1, default=str) + "\n")
    args.out.with_suffix(".md").write_text(report(result))
    print(report(result))
    return 0


def report(r: dict[str, Any]) -> str:
    sor = r["outlier_filter"]
    ratio = r["wall_s"] / r["capture_s"]
    lines = [
        "# A 30 s capture at full resolution through refine, filters included",
        "",
        f"Written by `benchmarks/bench_realtime.py` on {r['date']}: `vilma-opt refine` on a "
        f"simulated hallway capture of {r['capture_s']:.0f} s at {r['beams']} beams (95 Hz), "
        "cloud.laz only. Machine: "
        f"{r['machine']}; load average at the end "
        + " / ".join(f"{v:.1f}" for v in r["load_average"])
        + ".",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| wall time, read to LAZ (median of {len(r['walls_s'])}) | {r['wall_s']:.1f} s "
        f"({ratio:.2f} x the capture's {r['capture_s']:.0f} s) |",
        "| runs | " + ", ".join(f"{w:.1f} s" for w in r["walls_s"]) + " |",
        f"| CPU time (last run) | {r['cpu_s']:.1f} s |",
        f"| peak resident memory | {r['peak_rss_mb']:.0f} MB |",
        f"| valid returns / kept by the sin filter / written | {r['valid_points']:,} / "
        f"{sor['points_in']:,} / {r['cloud_points']:,} |",
        f"| outlier filter (tiled, {sor['engine']} engine) | {sor['tiles']} tiles, "
        f"{sor['points_recomputed']:,} points searched again, search {sor['seconds_search']:.1f} s, "
        f"spill {sor['seconds_add']:.1f} s |",
        f"| LAZ | {r['laz_mb']:.0f} MB |",
        "| stages (report.json) | "
        + ", ".join(f"{k} {v:.1f} s" for k, v in r["stage_s"].items())
        + " |",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
