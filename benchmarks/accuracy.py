"""Accuracy suite: every theta method on the same simulated captures, against their truth.

A case is one simulated capture (scene, range noise, seed, length). On it run

* the paper's heuristic (:func:`vilma_opt.estimate.estimate_theta`);
* the CasADi refinement with every loss choice kept, as ``vilma-opt refine`` runs it
  (:func:`vilma_opt.run.refine_file`): the captures are written to a folder and every
  variant runs over them as one :mod:`vilma_opt.run.batch` run on the suite's Dask cluster
  (:func:`refine_all`); the metrics are computed from the outputs (``theta.csv``, ``report.json``);
* the same heuristic with R2 (the down channel's upright floor range) calibrated on the capture
  itself, as a practitioner would: the median down-channel d_m of the first 20 profiles, where
  the wheel stands upright at rest (the paper's theta(0) = 0). The simulated device's true R2 is
  ~0.427 m, not the paper's 0.42 m, and Eq. 6's arccos is so steep at the vertical that those
  7 mm read as 0.25 rad at rest;
* the peers of :mod:`benchmarks.peers`, each on the calibrated heuristic's raw per-profile theta
  (Eq. 7 with phase tracking, before its noise treatment: on the development capture every peer
  did better on it than on the treated series, whose interpolated patches are not data, and on
  the calibrated than on the nominal R2);
* two references that are not methods: the Whittaker peer with its smoothness picked on the
  truth (an oracle: the best any setting of that smoother reaches), and the truth itself (the
  floor of the cloud metrics: what heading drift and the floor's relief leave, which no theta
  can fix).

Metrics per method: theta error against the floor-relative truth (RMS, 95th percentile, max),
against the world truth (on a sloped floor they differ by the floor's tilt), the along-track
position error (Eq. 5 with the estimate against Eq. 5 with the floor-relative truth, the
rolled distance, about R0 times the theta error), the drift per 10 m rolled (R0 times the
change of the theta error over 10 m, :func:`vilma_opt.compare.trajectory.theta_errors`, in
captures that roll 10 m), the cloud-to-truth distance (a fixed random
subset of the per-point reconstruction, nearest neighbours in the simulation's truth cloud),
and, in car-park captures, the pillar-distance error (:func:`vilma_opt.compare.pillars.compare_pillars`
against the truth cloud, both cropped to the pillar rows beside the aisle).
"""

from __future__ import annotations

import json
import re
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

SCENES = {  # label: (scene, floor relief scale)
    "hallway": ("hallway", 0.0),
    "car park, flat": ("carpark", 0.0),
    "car park, sloped": ("carpark", 1.0),
}
SLOPE_HEADING = "refine --model slope-heading"
REFINE_VARIANTS = {  # label: RefineConfig changes
    "refine: jerk huber, data cauchy (default)": {},
    "refine: jerk quadratic, data cauchy": {"jerk_loss": "quadratic"},
    "refine: jerk l1 (IPOPT), data cauchy": {"jerk_loss": "l1"},
    "refine: jerk huber, data huber": {"data_loss": "huber"},
    # issue 9: theta jointly with the floor's pitch and roll, heading, drift and elevation; its
    # cloud is placed by those states (slope_states.csv), not by Eq. 8
    SLOPE_HEADING: {"model": "slope-heading"},
}
PAPER = "paper's heuristic (R2 = 0.42 m, the paper's)"
PAPER_CAL = "paper's heuristic, R2 calibrated at rest"
CALIBRATION_PROFILES = 20
ORACLE = "oracle: Whittaker, smoothness tuned on the truth"
TRUTH = "truth theta (floor of the cloud metrics)"
ORACLE_JERK_SCALES = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)
# See refine_config. One cloud format, not none: refine_file's report fails with
# output.cloud_formats=[] (it divides the points written, None without a writer, by those made).
BATCH_SETS = ("filter.enabled=false", 'output.cloud_formats=["ply"]')
CLOUD_SUBSET = 20_000
PILLAR_CORRIDOR_M = 5.0


@dataclass(frozen=True)
class Case:
    scene_label: str
    noise_m: float
    seed: int
    duration_s: float
    beams: int
    pillars: bool  # also measure pillar distances (slow: a few seconds per cloud)

    @property
    def name(self) -> str:
        """File name of the case's capture: ``car-park-sloped-2mm-s0-10s-1067``."""
        scene = re.sub(r"[^a-z0-9]+", "-", self.scene_label.lower()).strip("-")
        return f"{scene}-{1e3 * self.noise_m:g}mm-s{self.seed}-{self.duration_s:g}s-{self.beams}"

    def overrides(self) -> list[str]:
        scene, relief = SCENES[self.scene_label]
        return [
            f"simulate.scene={scene!r}",
            f"simulate.floor_relief_scale={relief}",
            f"simulate.duration_s={self.duration_s}",
            f"simulate.seed={self.seed}",
            f"simulate.sensor.range_noise_m={self.noise_m}",
            f"device.beams_per_profile={self.beams}",
            "simulate.tls.stations=1",  # the survey is not used here: keep it cheap
            "simulate.tls.angular_step_deg=5.0",
        ]


def cases(*, quick: bool, seed: int = 0) -> list[Case]:
    """The grid: quick = one seed, one noise level, 10 s; full = 3 seeds x 2 noise x 2 lengths."""
    seeds = [seed] if quick else [seed, seed + 1, seed + 2]
    noises = [0.002] if quick else [0.002, 0.005]
    lengths = [10.0] if quick else [10.0, 30.0]
    out = []
    for label in SCENES:
        for noise in noises:
            for s in seeds:
                for length in lengths:
                    # pillars are 7.81 m apart: a pair needs a 30 s capture; they cost seconds per cloud
                    pillars = (
                        label.startswith("car park")
                        and s == seed
                        and length >= 30
                        and noise == noises[0]
                    )
                    out.append(Case(label, noise, s, length, 1067, pillars))
    return out


EXAMPLE_METHODS = (
    PAPER,
    PAPER_CAL,
    "refine: jerk huber, data cauchy (default)",
    "isotonic + spline (GCV)",
    "Whittaker-Eilers + clamp",
    "RTS const. accel. + clamp",
    "l1 trend filter (trendfilter)",
)


def prepare_case(case: Case, folder: str) -> str:
    """Simulate one case into ``folder``: its capture (``captures/NAME.npz``, what the refine
    batch runs on) and the truth the scorer needs (``truth/NAME.npz``); returns the capture's path."""
    from vilma_opt.config import load_config
    from vilma_opt.io import write_capture
    from vilma_opt.simulate import simulate

    cfg = load_config(None, case.overrides())
    sim = simulate(cfg.simulate, cfg.device)
    capture = Path(folder) / "captures" / f"{case.name}.npz"
    write_capture(capture, sim.capture)
    truth = Path(folder) / "truth" / f"{case.name}.npz"
    truth.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        truth,
        theta_t_s=sim.theta_truth.t_s,
        theta_rad=sim.theta_truth.theta_rad,
        floor_t_s=sim.theta_floor_truth.t_s,
        floor_rad=sim.theta_floor_truth.theta_rad,
        truth_xyz=sim.truth_cloud.points_xyz,
    )
    return str(capture)


def refine_config(changes: dict, beams: int):
    """The config of one refine variant's batch: the shipped defaults, the variant's changes,
    and no Sec. 3.3 filter or cloud files (the suite scores theta and reconstructs its own
    unfiltered cloud from it, as for every other method)."""
    from vilma_opt.config import load_config

    return load_config(
        None,
        [
            f"device.beams_per_profile={beams}",
            *BATCH_SETS,
            *(f"refine.{k}={json.dumps(v)}" for k, v in changes.items()),
        ],
    )


def refine_all(
    cases: list[Case], captures: list[str], folder: str, client, *, log=None
) -> list[dict]:
    """Every refine variant on every capture, as one ``vilma_opt.run.batch`` run on ``client``
    (``REFINE/<variant>/<case>``, each through ``refine_file``). Returns per case
    ``{variant label: (theta.csv path or None, seconds, status)}``; seconds are the refine's
    floor extraction (scan) and solve, from its report."""
    from vilma_opt.run import batch

    jobs, labels = [], []
    for k, (label, changes) in enumerate(REFINE_VARIANTS.items()):
        for beams in sorted({c.beams for c in cases}):
            idx = [i for i, c in enumerate(cases) if c.beams == beams]
            out = Path(folder) / "refine" / f"v{k}-{beams}"
            plan = batch.plan_batch([captures[i] for i in idx], out, refine_config(changes, beams))
            jobs.extend(plan.jobs)
            labels.extend((label, i) for i in idx)
    done = [0]

    def progress(row) -> None:
        done[0] += 1
        if log and (done[0] % max(1, len(jobs) // 4) == 0 or done[0] == len(jobs)):
            log(f"  refine batch: {done[0]}/{len(jobs)} runs")

    rows = batch.run_jobs(jobs, client, task=refine_task, on_result=progress)
    results: list[dict] = [{} for _ in cases]
    for (label, i), job, row in zip(labels, jobs, rows):
        if row["status"] != batch.STATUS_OK:
            results[i][label] = (
                None,
                row.get("seconds") or float("nan"),
                f"error: {row['message']}",
            )
            continue
        report = json.loads((Path(job.out_dir) / "report.json").read_text())
        seconds = (
            report["seconds"].get("scan", 0.0)
            + report["seconds"]["refine"]
            + report["seconds"].get("slope", 0.0)
        )
        status = report.get("slope_heading", report["refine"])[
            "status"
        ]  # the slope model's own, if run
        results[i][label] = (str(Path(job.out_dir) / "theta.csv"), seconds, status)
    return results


def refine_task(job):
    """The batch's task (``vilma_opt.run.batch.run_capture``), then the cloud file removed: the suite
    reconstructs its own cloud from theta, and a full run would keep ~10 GB of them."""
    from vilma_opt.run import batch

    row = batch.run_capture(job)
    for path in Path(job.out_dir).glob("cloud.*"):
        path.unlink()
    return row


def score_case(
    case: Case, folder: str, refined: dict, *, keep_series: bool = False
) -> dict[str, Any]:
    """All methods on one simulated capture: the heuristic, its calibrated variant, the peers
    and the oracle run here, the refine variants come from the batch (``refined``, from
    :func:`refine_all`). Returns ``rows``, one of metrics per method, and with ``keep_series``
    the theta error over time of the main methods (``series``)."""
    from vilma_opt.config import load_config
    from vilma_opt.estimate import estimate_theta
    from vilma_opt.io import read_capture, read_theta
    from vilma_opt.model import ThetaSeries

    cfg = load_config(None, case.overrides())
    capture = read_capture(Path(folder) / "captures" / f"{case.name}.npz", cfg)
    with np.load(Path(folder) / "truth" / f"{case.name}.npz") as t:
        sim = SimpleNamespace(
            capture=capture,
            theta_truth=ThetaSeries(t_s=t["theta_t_s"], theta_rad=t["theta_rad"]),
            theta_floor_truth=ThetaSeries(t_s=t["floor_t_s"], theta_rad=t["floor_rad"]),
            truth_cloud=SimpleNamespace(points_xyz=t["truth_xyz"]),
        )
    start = time.perf_counter()
    est = estimate_theta(sim.capture, cfg.device, cfg.estimate)
    results: dict[str, tuple[Any, float, str]] = {
        PAPER: (est.theta, time.perf_counter() - start, "ok")
    }
    start = time.perf_counter()
    r2 = float(np.median(est.d_down_m[:CALIBRATION_PROFILES]))
    device_cal = cfg.device.model_copy(update={"upright_down_channel_distance_m": r2})
    est_cal = estimate_theta(sim.capture, device_cal, cfg.estimate)
    results[PAPER_CAL] = (est_cal.theta, time.perf_counter() - start, f"ok (R2 = {r2:.4f} m)")
    states: dict[str, Path] = {}
    for label in REFINE_VARIANTS:
        path, seconds, status = refined[label]
        results[label] = (read_theta(path) if path else None, seconds, status)
        if path and (Path(path).parent / "slope_states.csv").exists():
            states[label] = Path(path).parent / "slope_states.csv"
    results.update(_run_peers(est_cal))
    results[ORACLE] = _oracle(est_cal, sim.theta_floor_truth)
    results[TRUTH] = (sim.theta_floor_truth, 0.0, "ok")
    scorer = _Scorer(sim, cfg, case)
    rows = []
    for method, (theta, seconds, status) in results.items():
        row = {**asdict(case), "method": method, "seconds": seconds, "status": status}
        if theta is not None:
            row.update(scorer.score(theta, with_theta=method != TRUTH, states=states.get(method)))
        rows.append(row)
    series = None
    if keep_series:
        truth = sim.theta_floor_truth
        series = {
            m: (results[m][0].t_s, results[m][0].theta_rad - truth.interpolate(results[m][0].t_s))
            for m in EXAMPLE_METHODS
            if results.get(m, (None,))[0] is not None
        }
    return {"rows": rows, "series": series}


def _run_peers(est) -> dict[str, tuple[Any, float, str]]:
    from benchmarks.peers import PEERS

    out = {}
    t, raw = est.theta.t_s, est.raw_theta_rad
    for label, peer in PEERS.items():
        start = time.perf_counter()
        try:
            theta, status = peer(t, raw), "ok"
        except Exception as exc:  # noqa: BLE001 - a failing peer is a result, not a crash
            theta, status = None, f"error: {type(exc).__name__}: {exc}"
        out[label] = (theta, time.perf_counter() - start, status)
    return out


def _oracle(est, truth) -> tuple[Any, float, str]:
    from benchmarks.peers import whittaker_monotone

    best, best_rms, best_scale = None, np.inf, None
    for scale in ORACLE_JERK_SCALES:
        theta = whittaker_monotone(est.theta.t_s, est.raw_theta_rad, jerk_scale_rad_s3=scale)
        rms = float(np.sqrt(np.mean((theta.theta_rad - truth.interpolate(theta.t_s)) ** 2)))
        if rms < best_rms:
            best, best_rms, best_scale = theta, rms, scale
    return best, 0.0, f"ok (jerk scale {best_scale:g} rad/s^3)"


class _Scorer:
    """The metrics of one theta on one simulation (truth tree and subset built once)."""

    def __init__(self, sim, cfg, case: Case):
        from scipy.spatial import cKDTree

        self.sim, self.cfg, self.case = sim, cfg, case
        truth_xyz = sim.truth_cloud.points_xyz
        self.tree = cKDTree(truth_xyz)
        rng = np.random.default_rng(case.seed)
        self.subset = np.sort(
            rng.choice(sim.capture.n_valid, min(CLOUD_SUBSET, sim.capture.n_valid), replace=False)
        )
        self.truth_corridor = (
            truth_xyz[np.abs(truth_xyz[:, 0]) < PILLAR_CORRIDOR_M] if case.pillars else None
        )

    def score(self, theta, *, with_theta: bool, states: Path | None = None) -> dict[str, float]:
        out: dict[str, float] = {}
        model = None
        if states is not None:  # the slope-heading model: its states place the cloud
            from vilma_opt import slope

            model = slope.read_states_csv(states, theta, self.cfg.device)
        if with_theta:
            out.update(self._theta_metrics(theta, model))
        out.update(self._cloud_metrics(theta, model))
        return out

    def _theta_metrics(self, theta, model=None) -> dict[str, float]:
        from vilma_opt.compare.trajectory import theta_errors
        from vilma_opt.reconstruct import sensor_position_yz

        floor = self.sim.theta_floor_truth.interpolate(theta.t_s)
        world = self.sim.theta_truth.interpolate(theta.t_s)
        e = theta.theta_rad - floor
        # the world's theta: theta itself for the flat-floor model; theta + pitch(s) for the
        # slope-heading model, whose theta is floor-relative and whose pitch turns the floor
        world_est = theta.theta_rad
        if model is not None:
            from vilma_opt.slope.kinematics import PITCH

            world_est = world_est + model.states.at(model.r0_m * theta.theta_rad)[:, PITCH]
        ew = world_est - world
        y_est = sensor_position_yz(theta.theta_rad, self.cfg.device)[0]
        y_true = sensor_position_yz(floor, self.cfg.device)[0]
        along = y_est - y_true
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
            "world_theta_rms_mrad": 1e3 * _rms(ew),
            "world_theta_p95_mrad": 1e3 * float(np.percentile(np.abs(ew), 95)),
            "along_track_rms_mm": 1e3 * _rms(along),
            "along_track_max_mm": 1e3 * float(np.max(np.abs(along))),
            "drift_10m_rms_mm": 1e3 * drift.rmse,  # NaN when less than 10 m was rolled
            "drift_10m_max_mm": 1e3 * drift.max,
        }

    def _cloud_metrics(self, theta, model=None) -> dict[str, float]:
        from vilma_opt.config import ReconstructMode
        from vilma_opt.reconstruct import place, reconstruct

        if model is not None:
            cloud = place(self.sim.capture, model, chunk_profiles=2048)
        else:
            cloud = reconstruct(self.sim.capture, theta, self.cfg.device, ReconstructMode.PER_POINT)
        d, _ = self.tree.query(cloud.points_xyz[self.subset])
        out = {
            "cloud_median_mm": 1e3 * float(np.median(d)),
            "cloud_p95_mm": 1e3 * float(np.percentile(d, 95)),
        }
        if self.truth_corridor is not None:
            out.update(self._pillar_metrics(cloud.points_xyz))
        return out

    def _pillar_metrics(self, points_xyz: np.ndarray) -> dict[str, float]:
        from vilma_opt.compare.pillars import compare_pillars
        from vilma_opt.config import CompareConfig

        corridor = points_xyz[np.abs(points_xyz[:, 0]) < PILLAR_CORRIDOR_M]
        try:
            summary = compare_pillars(corridor, self.truth_corridor, CompareConfig()).summary
        except Exception:  # noqa: BLE001 - the compare module is young; record and go on
            return {"pillar_pairs": 0.0, "pillar_note": traceback.format_exc(limit=1)}
        return {"pillar_pairs": float(summary.n_pairs), "pillar_rms_mm": 1e3 * summary.rms_error_m}


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(e))))
