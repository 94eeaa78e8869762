"""Accuracy suite: every theta method on the same simulated captures, against their truth.

A case is one simulated capture (scene, range noise, seed, length). On it run

* the paper's heuristic (:func:`vilma_opt.estimate.estimate_theta`);
* the CasADi refinement (:func:`vilma_opt.refine.refine_theta`) with every loss choice kept;
* the same heuristic with R2 (the down channel's upright floor range) calibrated on the capture
  itself, as a practitioner would: the median down-channel d_m of the first 20 profiles, where
  the wheel stands upright at rest (the paper's theta(0) = 0). The simulated device's true R2 is
  ~0.427 m, not the paper's 0.42 m, and Eq. 6's arccos is so steep at the vertical that those
  7 mm read as 0.25 rad at rest;
* the peers of :mod:`vilma_opt.peers`, each on the calibrated heuristic's raw per-profile theta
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

import time
import traceback
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

SCENES = {  # label: (scene, floor relief scale)
    "hallway": ("hallway", 0.0),
    "car park, flat": ("carpark", 0.0),
    "car park, sloped": ("carpark", 1.0),
}
REFINE_VARIANTS = {  # label: RefineConfig changes
    "refine: jerk huber, data cauchy (default)": {},
    "refine: jerk quadratic, data cauchy": {"jerk_loss": "quadratic"},
    "refine: jerk l1 (IPOPT), data cauchy": {"jerk_loss": "l1"},
    "refine: jerk huber, data huber": {"data_loss": "huber"},
}
PAPER = "paper's heuristic (R2 = 0.42 m, the paper's)"
PAPER_CAL = "paper's heuristic, R2 calibrated at rest"
CALIBRATION_PROFILES = 20
ORACLE = "oracle: Whittaker, smoothness tuned on the truth"
TRUTH = "truth theta (floor of the cloud metrics)"
ORACLE_JERK_SCALES = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)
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
                    pillars = label.startswith("car park") and s == seed and length >= 30 and noise == noises[0]
                    out.append(Case(label, noise, s, length, 1067, pillars))
    return out


EXAMPLE_METHODS = (PAPER, PAPER_CAL, "refine: jerk huber, data cauchy (default)", "isotonic + spline (GCV)",
                   "Whittaker-Eilers + clamp", "RTS const. accel. + clamp", "l1 trend filter (trendfilter)")


def run_case(case: Case, *, keep_series: bool = False) -> dict[str, Any]:
    """All methods on one simulated capture: ``rows``, one of metrics per method, and with
    ``keep_series`` the theta error over time of the main methods (``series``)."""
    from vilma_opt.config import InitialPhase, load_config
    from vilma_opt.estimate import estimate_theta
    from vilma_opt.simulate import simulate

    cfg = load_config(None, case.overrides())
    sim = simulate(cfg.simulate, cfg.device)
    start = time.perf_counter()
    est = estimate_theta(sim.capture, cfg.device, cfg.estimate)
    results: dict[str, tuple[Any, float, str]] = {PAPER: (est.theta, time.perf_counter() - start, "ok")}
    start = time.perf_counter()
    r2 = float(np.median(est.d_down_m[:CALIBRATION_PROFILES]))
    device_cal = cfg.device.model_copy(update={"upright_down_channel_distance_m": r2})
    est_cal = estimate_theta(sim.capture, device_cal, cfg.estimate)
    results[PAPER_CAL] = (est_cal.theta, time.perf_counter() - start, f"ok (R2 = {r2:.4f} m)")
    upright = cfg.estimate.initial_phase is InitialPhase.ZERO
    for label, changes in REFINE_VARIANTS.items():
        results[label] = _run_refine(sim.capture, est, cfg, changes, upright)
    results.update(_run_peers(est_cal))
    results[ORACLE] = _oracle(est_cal, sim.theta_floor_truth)
    results[TRUTH] = (sim.theta_floor_truth, 0.0, "ok")
    scorer = _Scorer(sim, cfg, case)
    rows = []
    for method, (theta, seconds, status) in results.items():
        row = {**asdict(case), "method": method, "seconds": seconds, "status": status}
        if theta is not None:
            row.update(scorer.score(theta, with_theta=method != TRUTH))
        rows.append(row)
    series = None
    if keep_series:
        truth = sim.theta_floor_truth
        series = {m: (results[m][0].t_s, results[m][0].theta_rad - truth.interpolate(results[m][0].t_s))
                  for m in EXAMPLE_METHODS if results.get(m, (None,))[0] is not None}
    return {"rows": rows, "series": series}


def _run_refine(capture, est, cfg, changes: dict, upright: bool) -> tuple[Any, float, str]:
    from vilma_opt.config import RefineConfig
    from vilma_opt.errors import VilmaError
    from vilma_opt.refine import refine_theta

    config = RefineConfig.model_validate({**cfg.refine.model_dump(mode="json"), **changes})
    start = time.perf_counter()
    try:
        res = refine_theta(capture, est.theta, cfg.device, config, start_upright=upright)
    except VilmaError as exc:
        return None, time.perf_counter() - start, f"error: {exc}"
    return res.theta, time.perf_counter() - start, res.solution.status


def _run_peers(est) -> dict[str, tuple[Any, float, str]]:
    from vilma_opt.peers import PEERS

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
    from vilma_opt.peers import whittaker_monotone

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
        self.subset = np.sort(rng.choice(sim.capture.n_valid, min(CLOUD_SUBSET, sim.capture.n_valid), replace=False))
        self.truth_corridor = truth_xyz[np.abs(truth_xyz[:, 0]) < PILLAR_CORRIDOR_M] if case.pillars else None

    def score(self, theta, *, with_theta: bool) -> dict[str, float]:
        out: dict[str, float] = {}
        if with_theta:
            out.update(self._theta_metrics(theta))
        out.update(self._cloud_metrics(theta))
        return out

    def _theta_metrics(self, theta) -> dict[str, float]:
        from vilma_opt.compare.trajectory import theta_errors
        from vilma_opt.reconstruct import sensor_position_yz

        floor = self.sim.theta_floor_truth.interpolate(theta.t_s)
        world = self.sim.theta_truth.interpolate(theta.t_s)
        e = theta.theta_rad - floor
        ew = theta.theta_rad - world
        y_est = sensor_position_yz(theta.theta_rad, self.cfg.device)[0]
        y_true = sensor_position_yz(floor, self.cfg.device)[0]
        along = y_est - y_true
        drift = theta_errors(
            self.sim.theta_floor_truth, theta, rolling_radius_m=self.cfg.device.rolling_radius_m, delta_m=10.0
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

    def _cloud_metrics(self, theta) -> dict[str, float]:
        from vilma_opt.config import ReconstructMode
        from vilma_opt.reconstruct import reconstruct

        cloud = reconstruct(self.sim.capture, theta, self.cfg.device, ReconstructMode.PER_POINT)
        d, _ = self.tree.query(cloud.points_xyz[self.subset])
        out = {"cloud_median_mm": 1e3 * float(np.median(d)), "cloud_p95_mm": 1e3 * float(np.percentile(d, 95))}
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
