"""Statistical outlier removal side by side: our exact engines and the peers, one cloud, one run.

The cloud is what the pipeline's SOR step receives: the analytic corridor (vilma_opt/testing/
analytic.py) at the Faro's 8534 beams and 95 Hz, a push-and-roll motion with an off-centre
mass, 1 mm range noise, rebuilt per point with the true theta (Eq. 8), then the paper's
sin(theta) filter (Sec. 3.3, |sin| score). 1061 profiles (11.2 s) give ~3.5 M points, the size
of the issue's refined cloud. Every row runs on those same points in this one run, k = 50:

* the paper's rule (``mu_p + sigma_p > mu + 0.15 sigma`` rejected) with each exact engine of
  :func:`vilma_opt.filtering.knn_distance_stats_kdtree`: ``octree`` (the default), ``open3d``
  (the previous default) and ``scipy`` (cKDTree, float64, the reference);
* Open3D's ``remove_statistical_outlier(50, 0.15)`` (its own rule: mean distance only, the
  point among its neighbours);
* scipy's cKDTree k = 51 query alone on both cores (no rule: the search a hand-written filter
  would start from);
* PCL 1.13's ``pcl_outlier_removal -method statistical -mean_k 50 -std_dev_mul 0.15`` and
  CloudCompare 2.11's ``-SOR 50 0.15`` (Debian's pcl-tools and cloudcompare), on a PCD and a
  PLY of the points; their wall time includes reading and writing the files (measured alone
  for PCL: ``pcl_outlier_removal -method radius`` with a radius no point reaches), and each is
  stopped at ``--cap`` seconds.

The octree and Open3D's filter, the ratio the issue sets (>= 3x), are timed ``--repeat`` times
each, interleaved, and their medians compared, so a change in the machine's speed during the
run falls on both. "same decisions" is the fraction of points decided as the exact rule decides
(scipy's): 1 for our engines; for the peers' rules a measure of how much the rules differ, not
an error. Writes ``benchmarks/results/sor.md`` and ``.json``. Run:
``python -m benchmarks.bench_sor [--profiles 1061] [--repeat 3] [--cap 300] [--no-clients]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

from vilma_opt.config import ReconstructMode, SinScore
from vilma_opt.filtering import knn_distance_stats_kdtree, paper_outlier_rule, sin_theta_filter
from vilma_opt.model import Cloud, ThetaSeries
from vilma_opt.reconstruct import reconstruct
from vilma_opt.testing.analytic import Motion, analytic_capture, small_device

MOTION = Motion(
    knots=((0.0, 0.0), (0.3, 0.0), (0.6, 6.5), (5.5, 3.5), (5.8, 6.5), (11.5, 3.0)),
    mass_wobble=0.25,
)
K = 50
M_SD = 0.15


def make_cloud(n_profiles: int) -> Cloud:
    """The corridor's points after the sin(theta) filter (the input of the SOR step)."""
    device = small_device(beams=8534)
    ac = analytic_capture(MOTION, n_profiles / device.profile_rate_hz, device=device, noise_m=0.001)
    cloud = reconstruct(ac.capture, ac.truth(), device, ReconstructMode.PER_POINT)
    del ac
    t = np.linspace(cloud.t_s.min() - 0.01, cloud.t_s.max() + 0.01, 200_000)
    truth = ThetaSeries(t_s=t, theta_rad=MOTION.theta(t))
    return cloud.select(sin_theta_filter(cloud, truth, score=SinScore.ABS))


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _timed(fn) -> tuple[Any, float, float]:
    """(result, wall s, CPU s of this process's threads)."""
    c, t = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def paper_rule(points: np.ndarray, engine: str) -> np.ndarray:
    mean, std = knn_distance_stats_kdtree(points, K, engine=engine)
    return paper_outlier_rule(mean, std, M_SD)[0]


def open3d_filter(points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, kept = pc.remove_statistical_outlier(nb_neighbors=K, std_ratio=M_SD)
    keep = np.zeros(points.shape[0], bool)
    keep[np.asarray(kept, np.int64)] = True
    return keep


def scipy_query(points: np.ndarray) -> None:
    from scipy.spatial import cKDTree

    cKDTree(points).query(points, k=K + 1, workers=-1)


def _client(args: list[str], cap_s: float) -> tuple[float | None, float, str]:
    """(wall s or None if stopped at the cap, CPU s, last output line) of a command-line peer."""
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    cpu = _children_cpu_s()
    t = time.perf_counter()
    try:
        done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=cap_s)
    except subprocess.TimeoutExpired:
        return None, _children_cpu_s() - cpu, f"stopped at {cap_s:.0f} s"
    wall = time.perf_counter() - t
    text = (done.stdout + done.stderr).strip().splitlines()
    if done.returncode != 0:
        raise RuntimeError(f"{args[0]} failed (exit {done.returncode}): {' '.join(text[-3:])}")
    return wall, _children_cpu_s() - cpu, text[-1] if text else ""


def run_clients(points: np.ndarray, cap_s: float, work: Path) -> list[dict[str, Any]]:
    from vilma_opt.io.pcd import write_pcd_cloud
    from vilma_opt.io.ply import write_o3d_cloud

    rows: list[dict[str, Any]] = []
    cloud = Cloud.from_points(points)
    pcd = work / "cloud.pcd"
    write_pcd_cloud(pcd, cloud)
    pcl = shutil.which("pcl_outlier_removal")
    if pcl:
        io_wall, _, _ = _client(
            [pcl, str(pcd), str(work / "io.pcd"), "-method", "radius", "-radius", "1e-9",
             "-min_pts", "0"],
            cap_s,
        )
        wall, cpu, _ = _client(
            [pcl, str(pcd), str(work / "pcl.pcd"), "-method", "statistical", "-mean_k", str(K),
             "-std_dev_mul", str(M_SD)],
            cap_s,
        )
        rows.append(
            {"name": "PCL 1.13 pcl_outlier_removal -method statistical -mean_k 50",
             "wall_s": wall, "cpu_s": cpu, "io_s": io_wall, "cap_s": cap_s}
        )
    cc = shutil.which("CloudCompare")
    if cc:
        ply = work / "cloud.ply"
        write_o3d_cloud(ply, cloud)
        wall, cpu, _ = _client(
            [cc, "-SILENT", "-AUTO_SAVE", "OFF", "-O", str(ply), "-SOR", str(K), str(M_SD)], cap_s
        )
        rows.append(
            {"name": "CloudCompare 2.11 -SOR 50 0.15", "wall_s": wall, "cpu_s": cpu,
             "cap_s": cap_s}
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", type=int, default=1061)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cap", type=float, default=300.0, help="seconds before a CLI peer is stopped")
    ap.add_argument("--no-clients", action="store_true", help="skip PCL and CloudCompare")
    ap.add_argument("--out", type=Path, default=RESULTS / "sor")
    ap.add_argument("--report", action="store_true", help="rewrite the .md from the .json only")
    args = ap.parse_args(argv)
    if args.report:
        result = json.loads(args.out.with_suffix(".json").read_text())
        args.out.with_suffix(".md").write_text(report(result))
        return 0

    t = time.perf_counter()
    cloud = make_cloud(args.profiles)
    points = np.array(cloud.points_xyz, np.float64)  # writeable: Open3D needs it
    n = points.shape[0]
    print(f"{n:,} points in {time.perf_counter() - t:.1f} s", flush=True)
    paper_rule(points[:20_000], "octree")  # compile or load the kernels outside the timing

    exact, scipy_wall, scipy_cpu = _timed(lambda: paper_rule(points, "scipy"))
    print(f"scipy paper rule: {scipy_wall:.1f} s", flush=True)
    runs: dict[str, list[tuple[float, float]]] = {"octree": [], "open3d-sor": []}
    decisions: dict[str, np.ndarray] = {}
    for _ in range(args.repeat):  # interleaved: a slower machine slows both
        keep, wall, cpu = _timed(lambda: paper_rule(points, "octree"))
        runs["octree"].append((wall, cpu))
        decisions["octree"] = keep
        keep, wall, cpu = _timed(lambda: open3d_filter(points))
        runs["open3d-sor"].append((wall, cpu))
        decisions["open3d-sor"] = keep
        print(f"octree {runs['octree'][-1][0]:.2f} s, open3d {wall:.2f} s", flush=True)
    keep, o3d_engine_wall, o3d_engine_cpu = _timed(lambda: paper_rule(points, "open3d"))
    decisions["open3d-engine"] = keep
    _, query_wall, query_cpu = _timed(lambda: scipy_query(points))

    def median(name: str, i: int) -> float:
        return statistics.median(r[i] for r in runs[name])

    octree_wall = median("octree", 0)
    o3d_wall = median("open3d-sor", 0)
    rows = [
        {"name": "vilma-opt paper rule, octree engine (default, exact)", "wall_s": octree_wall,
         "cpu_s": median("octree", 1), "walls": [r[0] for r in runs["octree"]],
         "same": float(np.mean(decisions["octree"] == exact)), "kept": float(exact.mean())},
        {"name": "vilma-opt paper rule, open3d engine (previous default, exact)",
         "wall_s": o3d_engine_wall, "cpu_s": o3d_engine_cpu,
         "same": float(np.mean(decisions["open3d-engine"] == exact)),
         "kept": float(decisions["open3d-engine"].mean())},
        {"name": "vilma-opt paper rule, scipy cKDTree engine (float64 reference)",
         "wall_s": scipy_wall, "cpu_s": scipy_cpu, "same": 1.0, "kept": float(exact.mean())},
        {"name": "Open3D remove_statistical_outlier(50, 0.15) (its own rule)", "wall_s": o3d_wall,
         "cpu_s": median("open3d-sor", 1), "walls": [r[0] for r in runs["open3d-sor"]],
         "same": float(np.mean(decisions["open3d-sor"] == exact)),
         "kept": float(decisions["open3d-sor"].mean())},
        {"name": "scipy cKDTree k=51 query alone, both cores (no rule)", "wall_s": query_wall,
         "cpu_s": query_cpu},
    ]
    if not args.no_clients:
        with tempfile.TemporaryDirectory(prefix="vilma-sor-") as tmp:
            rows += run_clients(points, args.cap, Path(tmp))
    result = {
        "points": n,
        "profiles": args.profiles,
        "beams": 8534,
        "neighbors": K,
        "std_multiplier": M_SD,
        "repeat": args.repeat,
        "ratio_open3d_over_octree": o3d_wall / octree_wall,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_average": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d"),
        "rows": rows,
    }
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(report(result))
    print(report(result))
    return 0


def _seconds(row: dict[str, Any]) -> str:
    if row.get("wall_s") is None:
        return f"> {row['cap_s']:.0f} (stopped)"
    return f"{row['wall_s']:.2f}"


def report(result: dict[str, Any]) -> str:
    octree = result["rows"][0]["wall_s"]
    lines = [
        "# Statistical outlier removal: exact engines and peers on one cloud",
        "",
        f"Written by `benchmarks/bench_sor.py` on {result['date']}. Cloud: "
        f"{result['points']:,} points, the analytic corridor at {result['beams']} beams x "
        f"{result['profiles']} profiles (95 Hz), push-and-roll with an off-centre mass, 1 mm range "
        "noise, Eq. 8 per point with the true theta, then the sin(theta) filter (|sin| score): "
        f"the SOR step's input. k = {result['neighbors']}, m_sd = std_ratio = "
        f"{result['std_multiplier']}. Machine: {result['machine']}; load average at the end "
        + " / ".join(f"{v:.1f}" for v in result["load_average"])
        + ". All rows in one run, on the same points.",
        "",
        "| SOR implementation | wall s | CPU s | x octree's wall | kept | same decisions as "
        "the exact rule |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in result["rows"]:
        wall = row.get("wall_s")
        ratio = f"{wall / octree:.1f}" if wall is not None else "-"
        kept = f"{row['kept']:.4f}" if "kept" in row else "-"
        same = f"{row['same']:.5f}" if "same" in row else "-"
        cpu = f"{row['cpu_s']:.1f}" if row.get("cpu_s") is not None else "-"
        lines.append(f"| {row['name']} | {_seconds(row)} | {cpu} | {ratio} | {kept} | {same} |")
    first = result["rows"][0]
    o3d = result["rows"][3]
    differ = [round((1 - row["same"]) * result["points"]) for row in result["rows"][:2]]
    lines += [
        "",
        f"Decisions that differ from the exact rule's (scipy's): octree {differ[0]}, open3d "
        f"engine {differ[1]}, of {result['points']:,}.",
        "",
        f"**Octree vs Open3D's filter: {result['ratio_open3d_over_octree']:.2f}x** (median wall of "
        f"{result['repeat']} interleaved runs each: octree "
        + ", ".join(f"{v:.2f}" for v in first["walls"])
        + " s; Open3D "
        + ", ".join(f"{v:.2f}" for v in o3d["walls"])
        + " s).",
        "",
        "CPU s: the process's threads for in-process rows, the child's for the command-line "
        "peers. The command-line peers' wall includes reading the file"
        + (
            f" (PCL's reading and writing alone: {result['rows'][5]['io_s']:.1f} s, a radius "
            "filter no point passes)"
            if len(result["rows"]) > 5 and result["rows"][5].get("io_s") is not None
            else ""
        )
        + ". Open3D's, PCL's and CloudCompare's rules are not the paper's (mean distance only, "
        "and Open3D counts the point among its neighbours), so their 'same decisions' measure "
        "how the rules differ, not an error.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
