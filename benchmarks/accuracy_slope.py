"""Accuracy of the slope-heading model (issue 9) beside the 1-DoF refine, on the accuracy suite's scenes.

    python -m benchmarks.accuracy_slope            # 3 scenes x 3 seeds, 30 s captures (~30 min on 2 cores)
    python -m benchmarks.accuracy_slope --quick    # 3 scenes x 1 seed (~10 min)

Every case: a simulated 30 s capture (1067 beams, 2 mm range noise, pushes and an off-centre
mass, the heading drift of the paper's size, 0.1 m per 10 m) with a TLS survey of 4 stations;
the 1-DoF refine (``vilma-opt refine``'s default, ``refine.model = "theta"``) and the
slope-heading model on top of it (``refine.model = "slope-heading"``); both clouds per point.
Measured, in the columns of ``accuracy.md`` (theta error against the floor-relative truth,
along-track error, drift per 10 m, cloud to truth, pillar distances against the truth cloud,
seconds of the refine stage), plus the issue's targets through the compare machinery
(:func:`vilma_opt.compare.compare_clouds` against the TLS reference, M3C2 off, fine registration
from the simulator's T_tls_world as with ``vilma-opt compare --initial-transform``):

* **tilt**: RMS difference of the cloud's pillar-face tilts to the reference's (deg; target 0.1);
* **dz**: range of the elevation error dz(y) along the path (cm; target 1), the drift slices
  inside the rolled distance only (slices beyond the path's end hold a few far points);
* **lateral**: the paper's measure, the largest change of dx(y) over 10 m along the path (cm;
  target 2 per 10 m);
* **pillars**: 1:N of the pillar-to-pillar distances against the reference (target 1:2000).

Writes ``accuracy_slope.md`` (same row format as ``accuracy.md``) and ``accuracy_slope.json``.
Seeded: the same seed gives the same captures.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

SCENES = {
    "hallway": ("hallway", 0.0),
    "car park, flat": ("carpark", 0.0),
    "car park, sloped": ("carpark", 1.0),
}
ONE_DOF = "refine (theta, 1-DoF: default)"
SLOPE = "refine --model slope-heading"
TRUTH = "truth trajectory (floor of the cloud metrics)"
CLOUD_SUBSET = 20_000
COMPARE_POINTS = 1_500_000
PILLAR_CORRIDOR_M = 5.0


@dataclass(frozen=True)
class Case:
    scene_label: str
    seed: int
    duration_s: float = 30.0
    beams: int = 1067
    noise_m: float = 0.002

    def overrides(self) -> list[str]:
        scene, relief = SCENES[self.scene_label]
        return [
            f"simulate.scene={scene!r}",
            f"simulate.floor_relief_scale={relief}",
            f"simulate.duration_s={self.duration_s}",
            f"simulate.seed={self.seed}",
            f"simulate.sensor.range_noise_m={self.noise_m}",
            f"device.beams_per_profile={self.beams}",
            "simulate.tls.stations=4",
            "simulate.tls.angular_step_deg=0.5",
        ]


def cases(
    *, quick: bool, seed: int = 0, scenes=None, duration_s: float = 30.0, beams: int = 1067
) -> list[Case]:
    seeds = [seed] if quick else [seed, seed + 1, seed + 2]
    return [Case(label, s, duration_s, beams) for label in (scenes or SCENES) for s in seeds]


def run_case(case: Case, log=print) -> list[dict]:
    from vilma_opt.config import ReconstructMode, load_config
    from vilma_opt.reconstruct import place, reconstruct
    from vilma_opt.run import refine_source
    from vilma_opt.simulate import simulate
    from vilma_opt.slope import refine_slope_heading

    cfg = load_config(None, case.overrides())
    sim = simulate(cfg.simulate, cfg.device)
    t0 = time.perf_counter()
    run = refine_source(sim.capture, cfg)
    t_1dof = run.seconds.get("refine", time.perf_counter() - t0)
    t0 = time.perf_counter()
    res = refine_slope_heading(
        sim.capture,
        run.theta,
        cfg.device,
        cfg.slope,
        refine_config=cfg.refine,
        start_upright=run.start_upright,
    )
    t_slope = time.perf_counter() - t0
    clouds = {
        ONE_DOF: (
            run.theta,
            reconstruct(sim.capture, run.theta, cfg.device, ReconstructMode.PER_POINT),
            t_1dof,
            "ok",
        ),
        SLOPE: (res.theta, place(sim.capture, res, chunk_profiles=2048), t_slope, res.status),
        TRUTH: (None, sim.truth_cloud, 0.0, "ok"),
    }
    rows = []
    scorer = _Scorer(sim, cfg, case)
    for method, (theta, cloud, seconds, status) in clouds.items():
        t0 = time.perf_counter()
        row = {**asdict(case), "method": method, "seconds": seconds, "status": status}
        if theta is not None:
            row.update(scorer.theta_metrics(theta))
        row.update(scorer.cloud_metrics(cloud))
        if method == SLOPE:
            row.update(_state_errors(sim, res))
            row["contributions"] = res.contributions
        rows.append(row)
        log(
            f"    {method}: theta {row.get('theta_rms_mrad', float('nan')):.2f} mrad, tilt "
            f"{row.get('tilt_rms_deg', float('nan')):.3f} deg, dz {row.get('dz_range_cm', float('nan')):.2f} cm, "
            f"lateral {row.get('lateral_10m_cm', float('nan')):.2f} cm/10 m, pillars 1:{row.get('pillar_ratio', float('nan')):.0f}"
            f" ({time.perf_counter() - t0:.0f} s to score)"
        )
    return rows


def _state_errors(sim, res) -> dict[str, float]:
    """The recovered states against the simulator's path (inside the rolled distance)."""
    path = sim.motion.path
    s_true = sim.motion.rolling_radius_m * path.rolled_rad
    lo, hi = res.seen_range_m()
    s = np.linspace(lo + 0.5, hi - 0.5, 400)
    out = {}
    for name, truth, unit in (
        ("pitch", path.tilt_rad, 1e3),
        ("roll", path.roll_rad, 1e3),
        ("heading", path.heading_rad, 1e3),
        ("elevation", path.contact_xyz[:, 2], 1e3),
    ):
        err = res.state(name, s) - np.interp(s, s_true, truth)
        if name == "heading":
            err = err - err.mean()  # the start's heading is a gauge
        out[f"{name}_err_rms"] = unit * float(np.sqrt(np.mean(err**2)))
        out[f"{name}_err_max"] = unit * float(np.max(np.abs(err)))
        out[f"{name}_sigma_median"] = unit * float(np.median(res.state_sigma(name, s)))
    # changes over 10 m (what 'per 10 m' is about): actual error against the reported sigma
    s10 = s[s + 10.0 <= s[-1]]
    for name, truth, key in (
        ("heading", path.heading_rad, "heading_change_10m_rad"),
        ("lateral", path.contact_xyz[:, 0], "lateral_change_10m_m"),
    ):
        if s10.size:
            est = res.state(name, s10 + 10.0) - res.state(name, s10)
            tru = np.interp(s10 + 10.0, s_true, truth) - np.interp(s10, s_true, truth)
            out[f"{name}_change_10m_err_rms"] = 1e3 * _rms(est - tru)
        out[f"{name}_change_10m_sigma"] = 1e3 * res.change_sigmas.get(key, math.nan)
    return out


class _Scorer:
    def __init__(self, sim, cfg, case: Case):
        from scipy.spatial import cKDTree

        self.sim, self.cfg, self.case = sim, cfg, case
        truth = sim.truth_cloud.points_xyz
        self.tree = cKDTree(truth)
        rng = np.random.default_rng(case.seed)
        self.subset = np.sort(rng.choice(len(truth), min(CLOUD_SUBSET, len(truth)), replace=False))
        self.truth_corridor = (
            truth[np.abs(truth[:, 0]) < PILLAR_CORRIDOR_M]
            if case.scene_label != "hallway"
            else None
        )

    def theta_metrics(self, theta) -> dict[str, float]:
        from vilma_opt.compare.trajectory import theta_errors
        from vilma_opt.reconstruct import sensor_position_yz

        floor = self.sim.theta_floor_truth.interpolate(theta.t_s)
        e = theta.theta_rad - floor
        along = (
            sensor_position_yz(theta.theta_rad, self.cfg.device)[0]
            - sensor_position_yz(floor, self.cfg.device)[0]
        )
        drift = theta_errors(
            self.sim.theta_floor_truth,
            theta,
            rolling_radius_m=self.cfg.device.rolling_radius_m,
            delta_m=10.0,
        ).drift_m
        return {
            "theta_rms_mrad": 1e3 * _rms(e),
            "theta_p95_mrad": 1e3 * float(np.percentile(np.abs(e), 95)),
            "theta_max_mrad": 1e3 * float(np.max(np.abs(e))),
            "along_track_rms_mm": 1e3 * _rms(along),
            "along_track_max_mm": 1e3 * float(np.max(np.abs(along))),
            "drift_10m_rms_mm": 1e3 * drift.rmse,
            "drift_10m_max_mm": 1e3 * drift.max,
        }

    def cloud_metrics(self, cloud) -> dict[str, float]:
        from vilma_opt.compare import compare_clouds
        from vilma_opt.compare.pillars import compare_pillars
        from vilma_opt.config import CompareConfig

        xyz = cloud.points_xyz
        d, _ = self.tree.query(xyz[self.subset[self.subset < len(xyz)]])
        out = {
            "cloud_median_mm": 1e3 * float(np.median(d)),
            "cloud_p95_mm": 1e3 * float(np.percentile(d, 95)),
        }
        if self.truth_corridor is not None:
            summary = compare_pillars(
                xyz[np.abs(xyz[:, 0]) < PILLAR_CORRIDOR_M], self.truth_corridor, CompareConfig()
            ).summary
            out.update(
                {"pillar_pairs": float(summary.n_pairs), "pillar_rms_mm": 1e3 * summary.rms_error_m}
            )
        from vilma_opt.model import Cloud

        pick = np.random.default_rng(self.case.seed + 1).choice(
            len(xyz), min(COMPARE_POINTS, len(xyz)), replace=False
        )
        # Fine registration starts from the simulator's known T_tls_world (as compare's
        # --initial-transform): the car park's pillar grid repeats every 7.81 m, and FPFH + RANSAC
        # coarse alignment can lock onto a bay or two off (or the 180 deg turn), which would
        # measure the aligner, not the cloud.
        c = compare_clouds(
            Cloud.from_points(xyz[np.sort(pick)]),
            self.sim.tls_reference,
            CompareConfig(m3c2=False),
            initial_transform=self.sim.T_tls_world,
        )
        out.update(_target_metrics(c, self.sim.distance_rolled_m))
        return out


def _target_metrics(c, rolled_m: float) -> dict[str, float]:
    """The issue's targets from one comparison (module docstring)."""
    ts, ps, prof = c.pillars.tilt_summary, c.pillars.summary, c.drift.profile
    half = prof.slice_m / 2
    inside = (prof.y_m - half >= -1.0) & (prof.y_m + half <= rolled_m + 1.0)
    y, dx, dz = prof.y_m[inside], prof.dx_m[inside], prof.dz_m[inside]
    ok = np.isfinite(dx)
    change = math.nan
    if ok.sum() >= 2 and np.ptp(y[ok]) >= 10.0:
        later = np.interp(y[ok] + 10.0, y[ok], dx[ok], right=np.nan)
        change = float(np.nanmax(np.abs(later - dx[ok])))
    zf = dz[np.isfinite(dz)]
    return {
        "tilt_rms_deg": ts.difference_rms_deg,
        "tilt_max_deg": ts.difference_max_deg,
        "tilt_faces": float(ts.n_faces),
        "dz_range_cm": 100 * float(np.ptp(zf)) if zf.size else math.nan,
        "lateral_10m_cm": 100 * change,
        "pillar_ratio": ps.ratio_n,
        "pillar_tls_pairs": float(ps.n_pairs),
        "c2c_tls_median_mm": 1e3 * c.distances.all.median_m,
    }


def _rms(e) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


# ------------------------------------------------------------------------------ report


def _median(rows, key) -> float:
    v = [r.get(key) for r in rows]
    v = [x for x in v if isinstance(x, (int, float)) and math.isfinite(x)]
    return float(np.median(v)) if v else math.nan


def _fmt(x: float, digits: int = 1) -> str:
    if x is None or not isinstance(x, (int, float)) or not math.isfinite(x):
        return "-"
    if abs(x) >= 100:
        return f"{x:.0f}"
    return f"{x:.{digits}f}" if abs(x) >= 1 else f"{x:.2g}"


def markdown(rows: list[dict], header: list[str], *, quick: bool) -> str:
    scenes = [sc for sc in SCENES if any(r["scene_label"] == sc for r in rows)]
    methods = [ONE_DOF, SLOPE]
    dur = "/".join(f"{d:g} s" for d in sorted({r["duration_s"] for r in rows}))
    beams = "/".join(f"{b}" for b in sorted({r["beams"] for r in rows}))
    n_seeds = len({r["seed"] for r in rows})
    lines = [
        "# Accuracy: the slope-heading model (issue 9) beside the 1-DoF refine",
        "",
        *header,
        "",
        f"{len(rows) // 3} simulated captures: {', '.join(scenes)}; {n_seeds} seed(s); {dur}, {beams} beams per "
        "profile at 95 Hz, 2 mm range noise, pushes and an off-centre mass, heading drift 0.1 m per 10 m (the "
        "paper's size; the car park's cross slopes steer it further). Every cell is the median over the "
        "captures of that scene. theta errors are against the floor-relative truth; the targets (tilt, dz, "
        "lateral, pillars) come from `compare_clouds` against a simulated 4-station TLS survey (see the "
        "docstring of `benchmarks/accuracy_slope.py`).",
        "",
        "## theta error, RMS / p95 (mrad)",
        "",
        "| method | " + " | ".join(scenes) + " |",
        "|---|" + "---|" * len(scenes),
    ]
    for m in methods:
        cells = []
        for sc in scenes:
            sel = [r for r in rows if r["scene_label"] == sc and r["method"] == m]
            cells.append(
                f"{_fmt(_median(sel, 'theta_rms_mrad'))} / {_fmt(_median(sel, 'theta_p95_mrad'))}"
            )
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## The issue's targets (compare against the TLS reference)",
        "",
        "| scene | model | tilt of vertical faces, RMS (deg) | dz along the path (cm) | lateral, max change per 10 m (cm) | pillar distances 1:N | theta RMS (mrad) |",
        "|---|---|---|---|---|---|---|",
        "| target | | <= 0.1 | <= 1 | <= 2 | >= 2000 | not worse than 1-DoF on flat |",
    ]
    for sc in scenes:
        for m in (*methods, TRUTH):
            sel = [r for r in rows if r["scene_label"] == sc and r["method"] == m]
            lines.append(
                f"| {sc} | {m} | {_fmt(_median(sel, 'tilt_rms_deg'), 3)} | {_fmt(_median(sel, 'dz_range_cm'), 2)} | "
                f"{_fmt(_median(sel, 'lateral_10m_cm'), 2)} | {_fmt(_median(sel, 'pillar_ratio'), 0)} | "
                f"{_fmt(_median(sel, 'theta_rms_mrad'), 2)} |"
            )
    lines += [
        "",
        "The hallway has no pillars (tilt and pillar cells empty). The truth rows place the measured ranges "
        "with the true poses: the floor of what compare can resolve.",
        "",
    ]
    for sc in scenes:
        lines += [
            f"## {sc}",
            "",
            "| method | theta RMS / p95 / max (mrad) | along-track RMS / max (mm) | drift per 10 m "
            "RMS / max (mm) | cloud to truth median / p95 (mm) | pillar distance RMS error (mm) [pairs] | seconds |",
            "|---|---|---|---|---|---|---|",
        ]
        for m in methods:
            sel = [r for r in rows if r["scene_label"] == sc and r["method"] == m]

            def g(k, d=1, sel=sel):
                return _fmt(_median(sel, k), d)

            pillar = f"{g('pillar_rms_mm')} [{g('pillar_pairs', 0)}]" if sc != "hallway" else "-"
            lines.append(
                f"| {m} | {g('theta_rms_mrad')} / {g('theta_p95_mrad')} / {g('theta_max_mrad')} | "
                f"{g('along_track_rms_mm')} / {g('along_track_max_mm')} | {g('drift_10m_rms_mm')} / "
                f"{g('drift_10m_max_mm')} | {g('cloud_median_mm')} / {g('cloud_p95_mm')} | {pillar} | {g('seconds')} |"
            )
        sel = [r for r in rows if r["scene_label"] == sc and r["method"] == SLOPE]
        if sel:

            def g(k, d=2, sel=sel):
                return _fmt(_median(sel, k), d)

            lines += [
                "",
                f"Recovered states against the simulator's path (error RMS / max, median reported sigma): pitch "
                f"{g('pitch_err_rms')} / {g('pitch_err_max')} mrad (sigma {g('pitch_sigma_median')}), roll "
                f"{g('roll_err_rms')} / {g('roll_err_max')} mrad (sigma {g('roll_sigma_median')}), heading "
                f"{g('heading_err_rms')} / {g('heading_err_max')} mrad (sigma {g('heading_sigma_median')}, "
                f"absolute from the start), elevation {g('elevation_err_rms')} / {g('elevation_err_max')} mm "
                f"(sigma {g('elevation_sigma_median')}). Over 10 m: heading change error RMS "
                f"{g('heading_change_10m_err_rms')} mrad (sigma {g('heading_change_10m_sigma')}), lateral change "
                f"error RMS {g('lateral_change_10m_err_rms')} mm (sigma {g('lateral_change_10m_sigma')}).",
                "",
            ]
            contrib = sel[0].get("contributions", {})
            if contrib:
                lines += [
                    "What each source contributed (first capture: factor by which each state's median sigma "
                    "grows when the source is left out):",
                    "",
                    "| source | pitch | roll | heading | lateral | elevation |",
                    "|---|---|---|---|---|---|",
                ]
                for src, v in contrib.items():
                    lines.append(
                        f"| {src} | "
                        + " | ".join(
                            _fmt(v.get(k), 2)
                            for k in ("pitch", "roll", "heading", "lateral", "elevation")
                        )
                        + " |"
                    )
                lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument(
        "--scene", action="append", choices=list(SCENES), help="only these scenes (repeatable)"
    )
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per capture (default 30)")
    ap.add_argument(
        "--beams",
        type=int,
        default=1067,
        help="beams per profile (8534: the Faro's full resolution)",
    )
    ap.add_argument("--name", default="accuracy_slope", help="output file stem in --out")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    rows = []
    grid = cases(
        quick=args.quick,
        seed=args.seed,
        scenes=args.scene,
        duration_s=args.duration,
        beams=args.beams,
    )
    for i, case in enumerate(grid):
        print(f"[{i + 1}/{len(grid)}] {case.scene_label}, seed {case.seed}", flush=True)
        rows.extend(run_case(case, log=lambda m: print(m, flush=True)))
    try:
        from benchmarks import report

        info = report.machine()
        header = report.machine_lines(
            info,
            command="python -m benchmarks.accuracy_slope "
            + " ".join(argv if argv is not None else sys.argv[1:]),
            seconds=time.perf_counter() - start,
        )
    except Exception:  # noqa: BLE001 - the header is a courtesy
        info, header = {}, []
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(
        json.dumps({"machine": info, "rows": rows}, indent=1, default=float) + "\n"
    )
    (args.out / f"{args.name}.md").write_text(markdown(rows, header, quick=args.quick))
    print(f"wrote {args.out / (args.name + '.md')} in {(time.perf_counter() - start) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
