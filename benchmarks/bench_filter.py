"""Sec. 3.3 filters on a 9 M-point cloud: the paper's outlier rule with scan-grid and k-d tree
neighbours, against Open3D's remove_statistical_outlier; writes benchmarks/results/filter.md.

The cloud: an analytic corridor capture (vilma_opt/testing/analytic.py) at the paper's 8534
beams per profile and 95 Hz, a push-and-roll motion with an off-centre mass, 1 mm range noise, rebuilt
per point with the true theta. Run: ``python -m benchmarks.bench_filter [n_profiles]``.
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from vilma_opt.config import OutlierMethod, ReconstructMode, SinScore
from vilma_opt.filtering import (
    knn_distance_stats_kdtree,
    paper_outlier_rule,
    sin_theta_filter,
    statistical_outlier_filter,
)
from vilma_opt.reconstruct import reconstruct
from vilma_opt.testing.analytic import Motion, analytic_capture, small_device


def main(n_profiles: int = 1061) -> None:
    device = small_device(beams=8534)
    motion = Motion(
        knots=((0.0, 0.0), (0.3, 0.0), (0.6, 6.5), (5.5, 3.5), (5.8, 6.5), (11.5, 3.0)),
        mass_wobble=0.25,
    )
    t = time.perf_counter()
    ac = analytic_capture(motion, n_profiles / device.profile_rate_hz, device=device, noise_m=0.001)
    cloud = reconstruct(ac.capture, ac.truth(), device, ReconstructMode.PER_POINT)
    del ac
    n = len(cloud)
    print(f"{n:,} points in {time.perf_counter() - t:.1f} s", flush=True)

    rows = []
    results = {}

    def timed(name, fn):
        t = time.perf_counter()
        keep, mean = fn()
        seconds = time.perf_counter() - t
        results[name] = (keep, mean)
        rows.append((name, seconds, keep.mean()))
        print(f"{name}: {seconds:.1f} s, keeps {keep.mean():.4f}", flush=True)

    def paper(method):
        res = statistical_outlier_filter(cloud, method=method, neighbors=50, std_multiplier=0.15)
        return res.keep, res.mean_distance_m

    def scipy_exact():
        mean, std = knn_distance_stats_kdtree(cloud.points_xyz, 50, engine="scipy")
        return paper_outlier_rule(mean, std, 0.15)[0], mean

    timed(
        "paper-kdtree (default: Open3D k-d tree candidates, float64 distances)",
        lambda: paper(OutlierMethod.PAPER_KDTREE),
    )
    timed("scipy cKDTree, float64, paper rule (exact reference)", scipy_exact)
    timed("paper-grid (scan-grid candidates)", lambda: paper(OutlierMethod.PAPER_GRID))
    timed("Open3D remove_statistical_outlier (its own rule)", lambda: paper(OutlierMethod.OPEN3D))
    exact_keep, exact_mean = results["scipy cKDTree, float64, paper rule (exact reference)"]
    grid_mean = results["paper-grid (scan-grid candidates)"][1]
    fast_mean = results["paper-kdtree (default: Open3D k-d tree candidates, float64 distances)"][1]
    ratio = grid_mean / exact_mean

    t = time.perf_counter()
    keep = sin_theta_filter(cloud, _truth(cloud, motion), score=SinScore.ABS)
    sin_seconds = time.perf_counter() - t

    lines = [
        "# Sec. 3.3 filters on 9 M points",
        "",
        (
            f"Cloud: {n:,} points, analytic corridor, 8534 beams x {n_profiles} profiles at 95 Hz, "
            "push-and-roll with an off-centre mass, 1 mm range noise, per-point Eq. 8 with the true theta."
        ),
        f"Machine: {platform.processor() or platform.machine()}, 2 cores; numpy {np.__version__}.",
        "",
        "| outlier removal (50 neighbours, m_sd = std_ratio = 0.15) | seconds | kept | same decision as exact |",
        "| --- | ---: | ---: | ---: |",
    ]
    for name, seconds, kept in rows:
        agree = (results[name][0] == exact_keep).mean()
        lines.append(f"| {name} | {seconds:.1f} | {kept:.4f} | {agree:.5f} |")
    lines += [
        "",
        (
            "open3d's rule differs (mean distance only, the point counts as its own neighbour, keep "
            "mu_p < mu + std_ratio * sigma), so its agreement is not an error measure."
        ),
        "",
        (
            "paper-kdtree mu_p vs exact: max relative difference "
            f"{np.max(np.abs(fast_mean / exact_mean - 1)):.2e} (float32 search, float64 distances "
            "of the candidates, float32 near-ties re-asked: exact)."
        ),
        "",
        (
            f"paper-grid mu_p / exact mu_p: median {np.median(ratio):.3f}, 90th percentile "
            f"{np.percentile(ratio, 90):.3f}, 99th {np.percentile(ratio, 99):.3f} "
            "(the grid candidates are a subset, so the ratio is >= 1)."
        ),
        "",
        f"sin(theta) score (abs): {sin_seconds:.1f} s, keeps {keep.mean():.4f}.",
        "",
    ]
    out = ROOT / "benchmarks" / "results" / "filter.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    old = out.read_text(encoding="utf-8") if out.exists() else ""
    tiled = "## Tiled (out-of-core) outlier removal"  # benchmarks/bench_filter_tiled.py's section
    keep = "\n" + old[old.index(tiled) :] if tiled in old else ""
    out.write_text("\n".join(lines) + keep, encoding="utf-8")
    print("\n".join(lines))


def _truth(cloud, motion):
    from vilma_opt.model import ThetaSeries

    t = np.linspace(cloud.t_s.min() - 0.01, cloud.t_s.max() + 0.01, 200_000)
    return ThetaSeries(t_s=t, theta_rad=motion.theta(t))


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
