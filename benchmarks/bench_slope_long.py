"""The slope-heading model on a long capture: windows, time and memory as the path grows.

    python -m benchmarks.bench_slope_long                     # 2 min, ~110 m in an 8 m wide corridor, 267 beams
    python -m benchmarks.bench_slope_long --duration 60 --beams 1067

A capture of ``--duration`` seconds is simulated in the stretched hallway
(``benchmarks/scenes.py``: doors every 6.5 m, a light every 3 m, a push every 6 s), widened to
8 m (``--half-width``: the simulator's heading drift of the paper's size, 0.1 m per 10 m, is a
random walk that nobody steers back, so it walks the wheel ~1 m sideways in 50 m: in the
built-in 2.2 m corridor it would scrape the wall), with the floor's texture; then the 1-DoF
refine and ``--model slope-heading`` on top of it, through :func:`vilma_opt.run.refine_source`
(what ``vilma-opt refine`` runs). Paths longer than ``slope.window_m`` + 2 ``window_overlap_m``
(46 m) are solved in overlapping windows; this measures that the joined solution keeps its
accuracy over the whole path and that time grows linearly.

Measured: theta error against the floor-relative truth (1-DoF and slope-heading); the recovered
heading and lateral drift against the simulator's path as the paper measures drift, the largest
change of the error over 10 m travelled (cm per 10 m; the issue's target 2), after removing a
constant heading (a rigid rotation of the whole cloud); pitch, roll and elevation errors
(the corridor is flat: the truth is zero up to the floor's texture); the cloud's median distance
to the truth cloud (a subset); seconds per stage; peak resident memory (ru_maxrss of this process,
the simulation included). Writes ``results/slope_long_<duration>s_<beams>.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _max_change_10m(s: np.ndarray, e: np.ndarray) -> float:
    later = np.interp(s + 10.0, s, e, right=np.nan)
    return float(np.nanmax(np.abs(later - e)))


def _rms(e) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


def run(
    duration_s: float, beams: int, seed: int, half_width_m: float = 4.0, sets=(), log=print
) -> dict:
    from benchmarks.scenes import long_hallway_toml, steady_pushes
    from vilma_opt.config import load_config
    from vilma_opt.reconstruct import place
    from vilma_opt.run import refine_source
    from vilma_opt.simulate import simulate

    work = Path(tempfile.mkdtemp(prefix="slope-long-"))
    scene = long_hallway_toml(
        work / "hallway.toml", 1.0 * duration_s + 10.0, half_width_m=half_width_m
    )
    overrides = [
        f"simulate.scene={str(scene)!r}",
        f"simulate.duration_s={duration_s}",
        f"simulate.seed={seed}",
        f"device.beams_per_profile={beams}",
        "simulate.tls.stations=1",
        "simulate.tls.angular_step_deg=5.0",
        *steady_pushes(duration_s),
        "simulate.motion.heading_drift_m_per_10m=0.1",
        *sets,
    ]
    cfg = load_config(None, overrides)
    cfg_slope = load_config(None, [*overrides, "refine.model='slope-heading'"])
    t0 = time.perf_counter()
    sim = simulate(cfg.simulate, cfg.device)
    t_sim = time.perf_counter() - t0
    log(f"simulated {duration_s:g} s x {beams} beams in {t_sim:.0f} s")
    t0 = time.perf_counter()
    run1 = refine_source(sim.capture, cfg)
    t_1dof = time.perf_counter() - t0
    t0 = time.perf_counter()
    run2 = refine_source(sim.capture, cfg_slope)
    t_both = time.perf_counter() - t0
    res = run2.placement
    truth = sim.theta_floor_truth
    path = sim.motion.path
    s_true = sim.motion.rolling_radius_m * path.rolled_rad
    lo, hi = res.seen_range_m()
    s = np.linspace(lo + 0.5, hi - 0.5, 2000)

    def along(v):
        return np.interp(s, s_true, v)

    out = {
        "duration_s": duration_s,
        "beams": beams,
        "seed": seed,
        "half_width_m": half_width_m,
        "profiles": sim.capture.n_profiles,
        "distance_rolled_m": hi - lo,
        "windows": res.counts.get("windows", 1),
        "status": res.status,
        "seconds": {
            "simulate": t_sim,
            "refine_1dof": t_1dof,
            "refine_1dof_plus_slope": t_both,
            **{f"slope_{k}": v for k, v in res.seconds.items()},
        },
    }
    for name, th in (("1dof", run1.theta), ("slope", res.theta)):
        e = th.theta_rad - truth.interpolate(th.t_s)
        out[f"theta_rms_mrad_{name}"] = 1e3 * _rms(e)
        out[f"theta_p95_mrad_{name}"] = 1e3 * float(np.percentile(np.abs(e), 95))
    lat_err = res.state("lateral", s) - along(path.contact_xyz[:, 0])
    A = np.column_stack([s, np.ones_like(s)])
    lat_err -= A @ np.linalg.lstsq(A, lat_err, rcond=None)[0]
    out["lateral_err_change_10m_cm"] = 100 * _max_change_10m(s, lat_err)
    lat_true = along(path.contact_xyz[:, 0])
    out["lateral_true_change_10m_cm"] = 100 * _max_change_10m(s, lat_true - lat_true[0])
    head_err = res.state("heading", s) - along(path.heading_rad)
    out["heading_err_std_mrad"] = 1e3 * float(np.std(head_err))
    for name, truth_v in (
        ("pitch", path.tilt_rad),
        ("roll", path.roll_rad),
        ("elevation", path.contact_xyz[:, 2]),
    ):
        e = res.state(name, s) - along(truth_v)
        scale = 1e3
        out[f"{name}_err_rms_{'mm' if name == 'elevation' else 'mrad'}"] = scale * _rms(e)
        out[f"{name}_err_max_{'mm' if name == 'elevation' else 'mrad'}"] = scale * float(
            np.max(np.abs(e))
        )
    from scipy.spatial import cKDTree

    tree = cKDTree(sim.truth_cloud.points_xyz)
    cloud = place(sim.capture, res, chunk_profiles=2048)
    pick = np.random.default_rng(seed).choice(len(cloud), min(50_000, len(cloud)), replace=False)
    d, _ = tree.query(cloud.points_xyz[pick])
    out["cloud_to_truth_median_mm"] = 1e3 * float(np.median(d))
    out["cloud_to_truth_p95_mm"] = 1e3 * float(np.percentile(d, 95))
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def markdown(r: dict, header: list[str]) -> str:
    sec = r["seconds"]
    slope_s = sec["refine_1dof_plus_slope"] - sec["refine_1dof"]
    return "\n".join(
        [
            f"# The slope-heading model on a long capture ({r['duration_s']:g} s, {r['beams']} beams)",
            "",
            *header,
            "",
            f"Stretched hallway {2 * r['half_width_m']:g} m wide, a push every 6 s, heading drift 0.1 m per 10 m, seed {r['seed']}: {r['profiles']:,} profiles, "
            f"{r['distance_rolled_m']:.0f} m rolled, solved in {r['windows']} windows ({r['status']}).",
            "",
            "| quantity | value |",
            "|---|---|",
            f"| theta RMS / p95, 1-DoF refine (mrad) | {r['theta_rms_mrad_1dof']:.2f} / {r['theta_p95_mrad_1dof']:.2f} |",
            f"| theta RMS / p95, slope-heading (mrad) | {r['theta_rms_mrad_slope']:.2f} / {r['theta_p95_mrad_slope']:.2f} |",
            f"| injected lateral drift, max change per 10 m (cm) | {r['lateral_true_change_10m_cm']:.1f} |",
            f"| lateral error, max change per 10 m (cm; target 2) | {r['lateral_err_change_10m_cm']:.2f} |",
            f"| heading error, std over the path (mrad) | {r['heading_err_std_mrad']:.2f} |",
            f"| pitch error RMS / max (mrad) | {r['pitch_err_rms_mrad']:.2f} / {r['pitch_err_max_mrad']:.2f} |",
            f"| roll error RMS / max (mrad) | {r['roll_err_rms_mrad']:.2f} / {r['roll_err_max_mrad']:.2f} |",
            f"| elevation error RMS / max (mm) | {r['elevation_err_rms_mm']:.2f} / {r['elevation_err_max_mm']:.2f} |",
            f"| cloud to truth median / p95 (mm) | {r['cloud_to_truth_median_mm']:.1f} / {r['cloud_to_truth_p95_mm']:.1f} |",
            f"| seconds: simulate / 1-DoF refine / slope-heading | {sec['simulate']:.0f} / {sec['refine_1dof']:.0f} / {slope_s:.0f} |",
            "| slope stages (s) | "
            + ", ".join(f"{k[6:]} {v:.0f}" for k, v in sec.items() if k.startswith("slope_"))
            + " |",
            f"| slope-heading per metre rolled (s) | {slope_s / r['distance_rolled_m']:.2f} |",
            f"| peak resident memory, whole run (MB) | {r['peak_rss_mb']:.0f} |",
            "",
        ]
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--half-width", type=float, default=4.0, help="corridor half width (m)")
    ap.add_argument("--beams", type=int, default=267)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        help="config override, e.g. slope.window_m=20",
    )
    ap.add_argument(
        "--name", default=None, help="output file stem (default slope_long_<duration>s_<beams>)"
    )
    args = ap.parse_args(argv)
    start = time.perf_counter()
    r = run(args.duration, args.beams, args.seed, args.half_width, args.sets)
    r["sets"] = args.sets
    from benchmarks import report

    info = report.machine()
    header = report.machine_lines(
        info,
        command="python -m benchmarks.bench_slope_long "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        seconds=time.perf_counter() - start,
    )
    stem = args.name or f"slope_long_{args.duration:g}s_{args.beams}"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{stem}.json").write_text(
        json.dumps({"machine": info, **r}, indent=1, default=float) + "\n"
    )
    (args.out / f"{stem}.md").write_text(markdown(r, header))
    print(markdown(r, header))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
