"""Time a 30 s full-resolution car-park simulation and render its cloud like the paper's Fig. 3b.

Runs the real command, ``vilma-opt simulate --scene carpark`` (8534 beams at 95 Hz for 30 s),
in a child process and records its wall time, its peak resident memory and the per-stage times
it reports; then renders the truth cloud (roof removed, grey by intensity) to
``benchmarks/results/carpark_cloud.png`` and writes ``benchmarks/results/simulate.md``.

    python -m benchmarks.bench_simulate [--out DIR] [--duration 30] [--beams 8534]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def run_simulation(
    out: Path, duration_s: float, beams: int, extra: list[str]
) -> tuple[float, float, float]:
    """(wall seconds, CPU seconds, peak RSS in GB) of one ``vilma-opt simulate`` run."""
    cmd = [
        sys.executable, "-m", "vilma_opt.cli.main", "simulate", "--scene", "carpark",
        "--duration", str(duration_s), "--beams", str(beams), "--out", str(out), *extra,
    ]  # fmt: skip
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024**2


def render(points: np.ndarray, intensity: np.ndarray, path: Path, *, roof_z_m: float = 2.2) -> None:
    """An oblique perspective view, z-buffered 2x2 splats, grey by intensity (paper Fig. 3b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keep = points[:, 2] < roof_z_m  # the roof removed, as in the paper
    p, inten = points[keep], intensity[keep]
    eye = np.array([-13.0, -12.0, 17.0])
    target = np.array([0.0, 17.0, -2.0])
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = p - eye
    depth = rel @ forward
    width, height, focal = 1600, 1000, 1150.0
    u = (rel @ right) / np.maximum(depth, 1e-3) * focal + width / 2
    v = height / 2 - (rel @ up) / np.maximum(depth, 1e-3) * focal
    ok = (depth > 0.5) & (u >= 0) & (u < width - 1) & (v >= 0) & (v < height - 1)
    u, v, depth, inten = u[ok].astype(np.int64), v[ok].astype(np.int64), depth[ok], inten[ok]
    order = np.argsort(-depth)  # far first: the nearest point of a pixel is written last
    u, v, inten = u[order], v[order], inten[order]
    image = np.full((height, width), np.nan, np.float32)
    for du in (0, 1):
        for dv in (0, 1):
            image[v + dv, u + du] = inten
    fig = plt.figure(figsize=(width / 200, height / 200), dpi=200)
    ax = fig.add_axes([0, 0, 1, 1])
    lo, hi = np.nanpercentile(image, [0.5, 99.5])
    shown = np.where(np.isnan(image), 0.0, 0.08 + 0.92 * np.clip((image - lo) / (hi - lo), 0, 1))
    ax.imshow(shown, cmap="gray", vmin=0.0, vmax=1.0, interpolation="antialiased")
    ax.set_axis_off()
    ax.text(
        0.01,
        0.98,
        "simulated VILMA capture, car park, 30 s; roof removed; grey = intensity",
        transform=ax.transAxes,
        va="top",
        fontsize=7,
        color="white",
    )
    fig.savefig(path)
    plt.close(fig)


def write_report(
    path: Path, report: dict, measured: tuple[float, float, float, float], args: argparse.Namespace
) -> None:
    wall, cpu, peak_gb, load = measured
    t = report["timing_s"]
    lines = [
        "# Simulator benchmark: 30 s car park at full resolution",
        "",
        (
            f"`vilma-opt simulate --scene carpark --duration {args.duration} --beams {args.beams}` "
            f"(default outputs: capture .npz and .e57, truth theta/trajectory, truth cloud and TLS "
            f"reference as PLY) on {platform.machine()} with {_cores()} cores, Python {platform.python_version()}."
        ),
        "",
        "| measure | value |",
        "| --- | --- |",
        f"| wall time (whole command, incl. start-up) | {wall:.1f} s |",
        f"| CPU time (user + system, all threads) | {cpu:.1f} s |",
        f"| peak resident memory | {peak_gb:.2f} GB |",
        f"| 1-min load average before the run | {load:.2f} (other work on the machine slows it) |",
        f"| profiles x beams | {report['profiles']:,} x {report['beams_per_profile']:,} |",
        f"| valid beams (truth cloud points) | {report['valid_beams']:,} |",
        f"| mixed pixels | {report['mixed_pixels']:,} |",
        f"| TLS reference | {report['tls_points']:,} points, {report['tls_stations']} stations |",
        f"| rolled | {report['distance_rolled_m']:.2f} m, {report['turns']:.2f} turns |",
        "",
        "| stage | seconds |",
        "| --- | --- |",
        *[f"| {k} | {v:.2f} |" for k, v in t.items()],
        f"| total of stages | {sum(t.values()):.2f} |",
        "",
        "![car park](carpark_cloud.png)",
        "",
    ]
    path.write_text("\n".join(lines), encoding="utf-8")


def _cores() -> int:
    return len(os.sched_getaffinity(0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="Keep the outputs here (default: a temporary folder).",
    )
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--beams", type=int, default=8534)
    args, extra = parser.parse_known_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "carpark"
        load = os.getloadavg()[0]
        wall, cpu, peak_gb = run_simulation(out, args.duration, args.beams, extra)
        report = json.loads((out / "simulation.json").read_text())
        from vilma_opt.io import read_cloud

        cloud = read_cloud(out / "truth_cloud.ply")
        render(cloud.points_xyz, cloud.intensity, RESULTS / "carpark_cloud.png")
    write_report(RESULTS / "simulate.md", report, (wall, cpu, peak_gb, load), args)
    print(f"wall {wall:.1f} s, CPU {cpu:.1f} s, peak RSS {peak_gb:.2f} GB, load {load:.2f}")


if __name__ == "__main__":
    main()
