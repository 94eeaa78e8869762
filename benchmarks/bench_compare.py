"""Time ``compare_clouds`` on a 9 M-point cloud against a 10 M-point reference.

The clouds are the synthetic car park of vilma_opt/testing/compare_scene.py sampled densely
(two seeds, the reference in a rotated and shifted frame), so the run needs no simulator and no files. Stages
are timed by compare_clouds itself; reading such files is timed separately in bench_io_e57.py.

    python -m benchmarks.bench_compare            # writes benchmarks/results/compare.md
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np

from vilma_opt.compare import compare_clouds
from vilma_opt.compare.geometry import apply_transform, rigid_difference
from vilma_opt.config import CompareConfig
from vilma_opt.model import Cloud
from vilma_opt.testing import compare_scene as scene

ROOT = Path(__file__).resolve().parents[1]

N_CLOUD, N_REFERENCE = 9_000_000, 10_000_000
BASE_POINTS = 165_000  # points of scene.carpark() at 150 per m^2


def sample(n: int, seed: int, noise_m: float) -> np.ndarray:
    pts = scene.carpark(seed, density_per_m2=150.0 * n / BASE_POINTS, noise_m=noise_m)
    return pts[:n] if len(pts) >= n else pts


def main() -> None:
    T = scene.rigid(35.0, 0.2, (12.0, -5.0, 1.5))
    t0 = time.perf_counter()
    cloud = Cloud.from_points(sample(N_CLOUD, 1, 0.002))
    reference = Cloud.from_points(apply_transform(T, sample(N_REFERENCE, 2, 0.001)))
    made = time.perf_counter() - t0
    rows = []
    for backend in ("open3d", "both"):
        cfg = CompareConfig(backend=backend)
        t = time.perf_counter()
        result = compare_clouds(cloud, reference, cfg)
        total = time.perf_counter() - t
        dt, dr = rigid_difference(
            result.registration.T_reference_cloud, T, cloud.points_xyz.mean(axis=0)
        )
        rows.append((backend, total, result, dt, dr))
        print(backend, f"{total:.1f} s", result.timing_s, flush=True)
    lines = [
        "# compare: 9 M-point cloud against a 10 M-point reference",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"synthetic car park (vilma_opt/testing/compare_scene.py), {len(cloud):,} cloud and {len(reference):,} reference points "
        f"(made in {made:.0f} s). `python -m benchmarks.bench_compare`.",
        "",
        "| backend | total | registration | C2C (all points) | M3C2 | pillars | drift | registration error | C2C median |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for backend, total, r, dt, dr in rows:
        ts = r.timing_s
        lines.append(
            f"| {backend} | {total:.0f} s | {ts['registration']:.0f} s | {ts['distances']:.0f} s | {ts['m3c2']:.0f} s | "
            f"{ts['pillars']:.0f} s | {ts['drift']:.0f} s | {1e3 * dt:.2f} mm, {dr:.4f} deg | {1e3 * r.distances.overlap.median_m:.1f} mm |"
        )
    lines += [
        "",
        "Defaults of `[compare]`; M3C2 with py4dgeo on core points one per 0.5 m voxel.",
        "",
    ]
    out = ROOT / "benchmarks" / "results" / "compare.md"
    out.write_text("\n".join(lines), encoding="utf-8")
    print(out.read_text())


if __name__ == "__main__":
    main()
