"""Self-calibration benchmark (issue 19): is the device measured from the capture itself, and is
theta then as good as with the true device?

    python -m benchmarks.calibration [--captures 24] [--seeds 8] [--sloped 4] [--jobs 1]
    python -m benchmarks.calibration --summary benchmarks/results/calibration.json

Three cases, each capture simulated with the simulator's default real-scanner imperfections
(short, long and rim returns, dropout bursts, timing jitter, mixed pixels):

* **A, the issue's setting**: the car park, flat floor, 30 s, 1067 beams, the default pushes,
  ``simulate.seed`` = 0..seeds-1 (the seed draws the sensor's noise and imperfections and the
  path), and the simulated wheel off the config by R0 +2 mm, R1 +3 mm and both mounting angles
  (zenith offset and scan plane tilt) +0.3 deg at once. Rows: ``correctly configured`` (refine
  with the true device), ``device 2 mm off: uncalibrated`` (refine with the config's device),
  ``device 2 mm off: calibrated`` (:func:`vilma_opt.run.calibrate.calibrate_source`, its
  final theta and device).
* **B, nothing gets worse**: the same captures with no device error: ``nominal device:
  refine`` against ``nominal device: refine --calibrate``.
* **C, distributions**: :func:`vilma_opt.simulate.scenarios.random_scenario` (flat floors:
  hallway, car parks, yard; its lengths, motions, noise; beams capped at 1067), each with a
  device error drawn from its seed (uniform R0 and R1 +-3 mm, both angles +-0.5 deg); rows
  ``correctly configured`` and ``calibrated``. A sloped sub-case runs the same on
  ``floor="sloped"`` captures (not the hallway, whose floor has no relief), where the 1-DoF
  calibration is outside its model.

Metrics: theta error against the truth (``sim.theta_truth``; on the sloped floors also the
floor-relative truth), only whole turns removed, RMS in mrad (as ``benchmarks.accuracy`` and
``benchmarks.model_fit``); each calibrated parameter's error against the true device and
z = error / sigma; the floor fit's rounds and what it held and why. In A and B also pillar
distances (:func:`vilma_opt.compare.pillars.compare_pillars`) of the Eq. 8 cloud
(per-point, the row's theta and device) against the TLS reference placed in the world frame
with the simulation's exact ``T_tls_world`` (no registration noise), both cropped to the
pillar rows beside the aisle (2.9 m < |x| < 3.9 m). A and B run without heading drift
(``heading_drift_m_per_10m = 0``):
Eq. 8 places a straight path, and the paper's 0.1 m per 10 m bends the pillar rows by about
5 cm between two pillars (``benchmarks.accuracy``: 63 mm RMS with the true theta), which
would hide the scale error the calibration removes. Each pair's error is a ratio
``|error| / distance``, written 1:N.

Writes ``benchmarks/results/calibration.json`` (every row, written as captures finish) and
``calibration.md``. ``calibrate.turn_registration`` (R0 by the distance rolled per turn,
reported beside the floor's) runs with ``--turns``; its R0 error is recorded per capture.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import subprocess
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from vilma_opt.testing.theta import up_to_whole_turns

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
# Issue 19's targets: |error| of R0, R1 (mm), the two angles (deg); theta RMS within 10 % of
# the correctly configured run; pillar distances within 1:5000.
TARGETS = {"R0_mm": 0.1, "R1_mm": 0.2, "zenith_offset_deg": 0.01, "scan_plane_tilt_deg": 0.01}
THETA_RATIO_MAX = 1.10
PILLAR_TARGET_N = 5000.0
CASE_A_ERROR = {  # simulate.device_error of case A
    "rolling_radius_mm": 2.0,
    "ptf_floor_distance_mm": 3.0,
    "zenith_offset_deg": 0.3,
    "scan_plane_tilt_deg": 0.3,
}
C_RANGES = {"rolling_radius_mm": 3.0, "ptf_floor_distance_mm": 3.0,
            "zenith_offset_deg": 0.5, "scan_plane_tilt_deg": 0.5}  # uniform +-
MAX_BEAMS = 1067
# The pillar rows beside the aisle (centres at |x| = 3.55 m, 0.6 m square): a band around them,
# not |x| < 5 m, since the bays' car fronts reach |x| ~ 3.8-4.6 m and in a warped cloud (the
# uncalibrated one) their slices pass as pillars, join the rows and break every pair.
PILLAR_BAND_M = (2.9, 3.9)
CORRECT = "correctly configured"
UNCAL = "device 2 mm off: uncalibrated"
CAL = "device 2 mm off: calibrated"
NOM_REFINE = "nominal device: refine"
NOM_CAL = "nominal device: refine --calibrate"
C_CAL = "calibrated"
SLOPED_SCENES_SKIP = ("hallway",)  # its sloped draw is its flat capture


def case_a_overrides(seed: int, *, error: bool) -> list[str]:
    out = [
        "simulate.scene='carpark'",
        "simulate.floor_relief_scale=0.0",
        "simulate.duration_s=30.0",
        f"simulate.seed={seed}",
        f"device.beams_per_profile={MAX_BEAMS}",
        "simulate.motion.heading_drift_m_per_10m=0.0",
    ]  # the default TLS survey: the cheap one of random_scenario misses the pillars
    if error:
        out += [f"simulate.device_error.{k}={v}" for k, v in CASE_A_ERROR.items()]
    return out


def random_error(seed: int) -> dict[str, float]:
    """Case C's device error, drawn from the capture's seed (its own stream)."""
    rng = np.random.default_rng([seed, 19])
    return {k: round(float(rng.uniform(-r, r)), 4) for k, r in C_RANGES.items()}


def case_c_overrides(seed: int, floor: str) -> tuple[list[str], dict]:
    from vilma_opt.simulate.scenarios import random_scenario

    scenario = random_scenario(seed, floor=floor)
    p = scenario.params
    beams = min(int(p["beams_per_profile"]), MAX_BEAMS)
    error = random_error(seed)
    out = [
        *(o for o in scenario.overrides if not o.startswith("device.beams_per_profile=")),
        f"device.beams_per_profile={beams}",
        *(f"simulate.device_error.{k}={v}" for k, v in error.items()),
    ]
    info = {
        "label": scenario.label,
        "scene": p["scene"],
        "duration_s": p["duration_s"],
        "beams": beams,
        "floor_relief_scale": p["floor_relief_scale"],
        "range_noise_m": p["range_noise_m"],
        "brakes": len(p["brakes"]),
        "device_error": error,
    }
    return out, info


ROLLING_RAD_S = 0.1  # the true wheel speed above which a profile counts as rolling


def theta_errors(theta, truth, prefix: str = "theta") -> dict[str, float]:
    """theta - truth at theta's instants (whole turns removed), mrad: RMS, median and p95 of
    |error|, max, and the RMS over the profiles where the wheel rolls (true speed above
    ``ROLLING_RAD_S``; the rests, where the floor lines alone hold theta, left out)."""
    d = up_to_whole_turns(theta.theta_rad - truth.interpolate(theta.t_s))
    speed = np.interp(theta.t_s, truth.t_s, np.gradient(truth.theta_rad, truth.t_s))
    a, rolling = np.abs(d), np.abs(speed) > ROLLING_RAD_S
    return {
        f"{prefix}_rms_mrad": 1e3 * float(np.sqrt(np.mean(d * d))),
        f"{prefix}_median_mrad": 1e3 * float(np.median(a)),
        f"{prefix}_p95_mrad": 1e3 * float(np.percentile(a, 95)),
        f"{prefix}_max_mrad": 1e3 * float(a.max()),
        f"{prefix}_rolling_rms_mrad": 1e3 * float(np.sqrt(np.mean(d[rolling] ** 2)))
        if rolling.any() else math.nan,
        f"{prefix}_rolling_share": float(np.mean(rolling)),
    }


def parameter_errors(device, truth, fit=None) -> dict[str, dict]:
    """Each parameter's error against the true device, in [device] units, with z = error/sigma
    where the fit estimated it (sigma None where it was held or not fitted)."""
    from vilma_opt.calibrate.floor import PARAMS

    pairs = {
        "R0_mm": (1e3 * device.rolling_radius_m, 1e3 * truth.rolling_radius_m, 1e3),
        "R1_mm": (1e3 * device.ptf_floor_distance_m, 1e3 * truth.ptf_floor_distance_m, 1e3),
        "zenith_offset_deg": (device.zenith_offset_deg, truth.zenith_offset_deg, 180 / math.pi),
        "scan_plane_tilt_deg": (
            device.scan_plane_tilt_deg, truth.scan_plane_tilt_deg, 180 / math.pi
        ),
    }
    out = {}
    for i, (name, (value, true, k)) in enumerate(pairs.items()):
        entry = {"error": value - true, "sigma": None, "z": None, "estimated": False}
        if fit is not None and fit.estimated[i]:
            sigma = float(fit.sigma[i] * k)
            entry |= {"sigma": sigma, "z": (value - true) / sigma, "estimated": True}
        elif fit is not None:
            entry["held"] = fit.reasons.get(PARAMS[i], "not estimated")
        out[name] = entry
    return out


class PillarScorer:
    """Pillar distances of Eq. 8 clouds against the TLS reference, placed in the world frame by
    the simulation's own T_tls_world; the reference's pillars are found once."""

    def __init__(self, sim):
        from vilma_opt.compare.pillars import detect_vertical_features
        from vilma_opt.config import CompareConfig

        self.sim, self.config = sim, CompareConfig()
        T = np.linalg.inv(sim.T_tls_world)
        ref = sim.tls_reference.points_xyz @ T[:3, :3].T + T[:3, 3]
        self.reference = _corridor(ref)
        self.features = detect_vertical_features(self.reference, self.config)

    def score(self, theta, device) -> dict:
        from vilma_opt.compare.pillars import compare_pillars
        from vilma_opt.config import ReconstructMode
        from vilma_opt.reconstruct import reconstruct

        cloud = reconstruct(self.sim.capture, theta, device, ReconstructMode.PER_POINT)
        try:
            result = compare_pillars(_corridor(cloud.points_xyz), self.reference, self.config)
        except Exception:  # noqa: BLE001 - recorded, the other metrics stand
            return {"pairs": 0, "note": traceback.format_exc(limit=2)}
        err = np.array([p.error_m for p in result.pairs])
        dist = np.array([p.distance_reference_m for p in result.pairs])
        if err.size == 0:
            return {"pairs": 0}
        ratio = np.abs(err) / dist
        return {
            "pairs": int(err.size),
            "errors_mm": (1e3 * err).tolist(),
            "distances_m": dist.tolist(),
            "median_ratio": float(np.median(ratio)),
            "worst_ratio": float(np.max(ratio)),
            "mean_scale_ppm": float(1e6 * np.mean(err / dist)),
        }


def _corridor(points_xyz: np.ndarray) -> np.ndarray:
    x = np.abs(points_xyz[:, 0])
    return points_xyz[(x > PILLAR_BAND_M[0]) & (x < PILLAR_BAND_M[1])]


def _calibration_entry(cal, truth) -> dict:
    report = cal.report()
    out = {
        "refused": cal.refused,
        "rounds": len(cal.rounds),
        "moved_sigmas": [r["moved_sigmas"] for r in cal.rounds],
        "calibrate_s": cal.seconds,
        "parameters": parameter_errors(cal.device, truth, None if cal.refused else cal.fit),
        "notes": (report.get("parameters") or {}).get("notes", []),
    }
    if cal.refused:
        for entry in out["parameters"].values():
            entry["held"] = "refused"
        if cal.fit is not None:  # what the refused fit said (the device kept the nominal values)
            out["refused_fit"] = parameter_errors(cal.fit.device(cal.nominal), truth, cal.fit)
    if "turn_registration" in report:
        out["turn_registration"] = report["turn_registration"]
    turns = cal.turns
    if turns is not None and turns.observable:
        # R0 by the distance rolled per turn, against the truth (not used by the device)
        error = 1e3 * (turns.r0_m - truth.rolling_radius_m)
        sigma = 1e3 * turns.sigma_m
        out["turns_R0"] = {"error": error, "sigma": sigma,
                           "z": error / sigma if sigma > 0 else None, "pairs": turns.n_pairs}
    elif turns is not None:
        out["turns_R0"] = {"unobservable": turns.reason}
    return out


def run_capture(kind: str, seed: int, *, turns: bool = False) -> list[dict]:
    """Simulate one capture of ``kind`` (A, B, C, sloped) and run its rows; never raises (a
    failure is a row with ``error``)."""
    from vilma_opt.config import load_config
    from vilma_opt.run import refine_source
    from vilma_opt.run.calibrate import calibrate_source
    from vilma_opt.simulate import simulate

    base = {"kind": kind, "seed": seed}
    rows: list[dict] = []
    try:
        info: dict = {}
        if kind in ("A", "B"):
            overrides = case_a_overrides(seed, error=kind == "A")
            info = {"scene": "carpark", "duration_s": 30.0, "beams": MAX_BEAMS,
                    "device_error": CASE_A_ERROR if kind == "A" else {}}
        else:
            overrides, info = case_c_overrides(seed, "flat" if kind == "C" else "sloped")
        if kind == "sloped" and info["scene"] in SLOPED_SCENES_SKIP:
            return [{**base, **info, "method": "skipped", "error": "hallway: no relief"}]
        overrides.append(f"calibrate.turn_registration={'true' if turns else 'false'}")
        cfg = load_config(None, overrides)
        t0 = time.perf_counter()
        sim = simulate(cfg.simulate, cfg.device)
        base |= info | {"simulate_s": time.perf_counter() - t0,
                        "turns_true": float(sim.theta_truth.theta_rad[-1]
                                            - sim.theta_truth.theta_rad[0]) / (2 * math.pi)}
        truth = sim.true_device
        pillars = PillarScorer(sim) if kind in ("A", "B") else None

        def theta_metrics(theta) -> dict:
            out = theta_errors(theta, sim.theta_truth)
            if kind == "sloped":
                out |= theta_errors(theta, sim.theta_floor_truth, "theta_floor")
            return out

        def refine_row(method: str, device) -> dict:
            row = {**base, "method": method}
            try:
                t = time.perf_counter()
                run = refine_source(sim.capture, cfg.model_copy(update={"device": device}))
                row["seconds"] = time.perf_counter() - t
                row |= theta_metrics(run.theta)
                row["parameters"] = parameter_errors(device, truth)
                if pillars is not None:
                    row["pillars"] = pillars.score(run.theta, device)
            except Exception as exc:  # noqa: BLE001 - a benchmark records what broke
                row["error"] = f"{type(exc).__name__}: {exc}"
            return row

        def calibrate_row(method: str) -> dict:
            row = {**base, "method": method}
            try:
                t = time.perf_counter()
                cal = calibrate_source(sim.capture, cfg)
                row["seconds"] = time.perf_counter() - t
                row |= theta_metrics(cal.run.theta)
                row |= _calibration_entry(cal, truth)
                if pillars is not None:
                    row["pillars"] = pillars.score(cal.run.theta, cal.device)
            except Exception as exc:  # noqa: BLE001
                row["error"] = f"{type(exc).__name__}: {exc}"
                row["traceback"] = traceback.format_exc(limit=6)
            return row

        if kind == "A":
            rows += [refine_row(CORRECT, truth), refine_row(UNCAL, cfg.device), calibrate_row(CAL)]
        elif kind == "B":
            rows += [refine_row(NOM_REFINE, cfg.device), calibrate_row(NOM_CAL)]
        else:
            rows += [refine_row(CORRECT, truth), calibrate_row(C_CAL)]
    except Exception as exc:  # noqa: BLE001
        rows.append({**base, "method": "simulate", "error": f"{type(exc).__name__}: {exc}",
                     "traceback": traceback.format_exc(limit=6)})
    return rows


# ---------------------------------------------------------------- summary


def _one_in(ratio: float) -> str:
    if ratio is None or not math.isfinite(ratio):
        return "–"
    return "1:∞" if ratio == 0 else f"1:{1.0 / ratio:,.0f}"


def _f(x, digits: int = 3) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.{digits}g}"


def _rows(rows: list[dict], kind: str, method: str) -> list[dict]:
    return [r for r in rows if r["kind"] == kind and r["method"] == method]


def _ok(rows: list[dict]) -> list[dict]:
    return [r for r in rows if "error" not in r]


def _ratio_to_correct(
    rows: list[dict], kind: str, method: str, reference: str, key: str = "theta_rms_mrad"
) -> np.ndarray:
    ref = {r["seed"]: r[key] for r in _ok(_rows(rows, kind, reference))}
    return np.array([r[key] / ref[r["seed"]] for r in _ok(_rows(rows, kind, method))
                     if r["seed"] in ref])


def _setting_table(rows: list[dict], kind: str, methods: tuple[str, ...]) -> list[str]:
    """Case A or B: one line per method, medians and worst over the seeds."""
    out = [
        "| method | captures (failed) | theta RMS median / worst (mrad) | theta p95 median / "
        "worst (mrad) | / correct: RMS, RMS rolling, p95 (worst) | pillar pairs "
        "| pillar error, median pair: median / worst capture "
        "| worst pair | \\|R0\\| error median / worst (mm) | \\|R1\\| (mm) "
        "| \\|zenith offset\\| (deg) "
        "| \\|scan plane tilt\\| (deg) | max \\|z\\| | rounds | seconds median |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    reference = CORRECT if kind == "A" else NOM_REFINE
    for method in methods:
        sub = _rows(rows, kind, method)
        ok = _ok(sub)
        if not ok:
            out.append(f"| {method} | 0 ({len(sub)}) |" + " – |" * 13)
            continue
        th = np.array([r["theta_rms_mrad"] for r in ok])
        p95 = np.array([r["theta_p95_mrad"] for r in ok])
        ratios = [
            _ratio_to_correct(rows, kind, method, reference, key)
            for key in ("theta_rms_mrad", "theta_rolling_rms_mrad", "theta_p95_mrad")
        ]
        pil = [r["pillars"] for r in ok if r.get("pillars", {}).get("pairs")]
        pairs = sum(p["pairs"] for p in pil)
        med = [p["median_ratio"] for p in pil]
        worst_pair = max((p["worst_ratio"] for p in pil), default=math.nan)
        cells = [
            f"{len(ok)} ({len(sub) - len(ok)})",
            f"{np.median(th):.3f} / {th.max():.3f}",
            f"{np.median(p95):.3f} / {p95.max():.3f}",
            " / ".join(f"{r.max():.2f}" for r in ratios)
            if method != reference and all(r.size for r in ratios) else "1",
            f"{pairs}",
            f"{_one_in(float(np.median(med)) if med else math.nan)} / "
            f"{_one_in(max(med) if med else math.nan)}",
            _one_in(worst_pair),
        ]
        zs = []
        for name in TARGETS:
            e = np.abs([r["parameters"][name]["error"] for r in ok])
            cells.append(f"{np.median(e):.4f} / {e.max():.4f}")
            zs += [abs(z) for r in ok if (z := r["parameters"][name]["z"]) is not None]
        cells.append(f"{max(zs):.1f}" if zs else "–")
        rounds = [r["rounds"] for r in ok if "rounds" in r]
        cells.append(f"{min(rounds)}-{max(rounds)}" if rounds else "–")
        cells.append(f"{np.median([r['seconds'] for r in ok]):.0f}")
        out.append(f"| {method} | " + " | ".join(cells) + " |")
    return out


def _verdict(rows: list[dict], kind: str, method: str, reference: str) -> str:
    ok = _ok(_rows(rows, kind, method))
    if not ok:
        return "no capture calibrated."
    within = {
        name: sum(abs(r["parameters"][name]["error"]) <= t for r in ok)
        for name, t in TARGETS.items()
    }
    ratio = _ratio_to_correct(rows, kind, method, reference)
    rolling = _ratio_to_correct(rows, kind, method, reference, "theta_rolling_rms_mrad")
    p95 = _ratio_to_correct(rows, kind, method, reference, "theta_p95_mrad")
    pil = [r["pillars"] for r in ok if r.get("pillars", {}).get("pairs")]
    pillar_ok = sum(p["worst_ratio"] <= 1 / PILLAR_TARGET_N for p in pil)
    parts = [f"{name} {within[name]}/{len(ok)}" for name in TARGETS]
    return (
        f"Within target ({', '.join(f'{k} {v:g}' for k, v in TARGETS.items())}): "
        + ", ".join(parts)
        + f"; theta within {100 * (THETA_RATIO_MAX - 1):.0f} % of {reference!r}: RMS "
        f"{int(np.sum(ratio <= THETA_RATIO_MAX))}/{ratio.size}, RMS while rolling "
        f"{int(np.sum(rolling <= THETA_RATIO_MAX))}/{rolling.size}, p95 "
        f"{int(np.sum(p95 <= THETA_RATIO_MAX))}/{p95.size}; every pillar pair within "
        f"1:{PILLAR_TARGET_N:.0f}: {pillar_ok}/{len(pil)} captures."
    )


def _turns_line(rows: list[dict], kind: str, method: str) -> list[str]:
    """R0 by turn registration (calibrate.turn_registration), against the truth."""
    ok = [r for r in _ok(_rows(rows, kind, method)) if "turns_R0" in r]
    if not ok:
        return []
    got = [r["turns_R0"] for r in ok if "error" in r["turns_R0"]]
    why: dict[str, int] = {}
    for r in ok:
        if "unobservable" in r["turns_R0"]:
            key = _numbers_out(r["turns_R0"]["unobservable"].split(" (")[0])
            why[key] = why.get(key, 0) + 1
    if not got:
        return ["", f"R0 by turn registration: unobservable in all {len(ok)} captures ({why})."]
    e = np.abs([g["error"] for g in got])
    z = np.abs([g["z"] for g in got if g["z"] is not None])
    line = (
        f"R0 by turn registration (reported beside the floor's, not used): {len(got)}/{len(ok)} "
        f"captures observable; |error| median {np.median(e):.3f}, p95 "
        f"{np.percentile(e, 95):.3f}, worst {e.max():.3f} mm; within 0.1 mm "
        f"{int(np.sum(e <= TARGETS['R0_mm']))}/{e.size}; |error| <= 2 sigma "
        f"{int(np.sum(z <= 2))}/{z.size}; median sigma "
        f"{np.median([g['sigma'] for g in got]):.3f} mm."
    )
    if why:
        line += " Unobservable: " + "; ".join(f"{k} ({v})" for k, v in why.items()) + "."
    return ["", line]


def _distribution_table(rows: list[dict], kind: str) -> list[str]:
    sub = _rows(rows, kind, C_CAL)
    ok = _ok(sub)
    out = [
        "| parameter | captures estimated | \\|error\\| median / p95 / worst | within target "
        "| \\|error\\| <= 2 sigma | held (captures) |",
        "|---|---|---|---|---|---|",
    ]
    for name, target in TARGETS.items():
        est = [r for r in ok if r["parameters"][name]["estimated"]]
        e = np.abs([r["parameters"][name]["error"] for r in est])
        z = np.abs([r["parameters"][name]["z"] for r in est])
        within = int(np.sum(e <= target))
        held = len(ok) - len(est)
        dist = (
            f"{np.median(e):.4f} / {np.percentile(e, 95):.4f} / {e.max():.4f}" if e.size else "–"
        )
        out.append(
            f"| {name} (target {target:g}) | {len(est)}/{len(ok)} | {dist} | {within}/{len(est)} | "
            f"{int(np.sum(z <= 2))}/{len(est)} | {held} |"
        )
    out += ["", "Errors, targets and sigmas over the captures where the parameter was estimated; "
            "a held or refused parameter keeps the configured value (its error is the drawn one)."]
    calibrated = [r for r in rows if not (r["kind"] == kind and r["method"] == C_CAL
                                          and r.get("refused"))]
    out += ["", "theta calibrated / correctly configured, over the captures calibrated (not "
            "refused; a refused capture's theta is the configured device's):", "",
            "| ratio of | median | p95 | worst | within 10 % |", "|---|---|---|---|---|"]
    for label, key in (("RMS", "theta_rms_mrad"), ("RMS while rolling", "theta_rolling_rms_mrad"),
                       ("p95 of \\|error\\|", "theta_p95_mrad")):
        ratio = _ratio_to_correct(calibrated, kind, C_CAL, CORRECT, key)
        ratio = ratio[np.isfinite(ratio)]
        if ratio.size:
            out.append(
                f"| {label} | {np.median(ratio):.3f} | {np.percentile(ratio, 95):.3f} | "
                f"{ratio.max():.3f} | {int(np.sum(ratio <= THETA_RATIO_MAX))}/{ratio.size} |"
            )
    out += _turns_line(rows, kind, C_CAL)
    reasons: dict[str, int] = {}
    refused = 0
    for r in ok:
        if r.get("refused"):
            refused += 1
            key = "refused: " + _numbers_out(r["refused"].split(";")[0])
            reasons[key] = reasons.get(key, 0) + 1
        for name, p in r["parameters"].items():
            if not p["estimated"] and "held" in p and p["held"] != "refused":
                key = f"{name} held: " + _reason_kind(p["held"])
                reasons[key] = reasons.get(key, 0) + 1
    failed = [r for r in sub if "error" in r]
    out += [
        "",
        f"Captures: {len(sub)}; failed with an exception: {len(failed)}; calibration refused: "
        f"{refused}; captures holding at least one parameter: "
        f"{sum(any(not p['estimated'] for p in r['parameters'].values()) for r in ok)}.",
    ]
    if reasons:
        out += ["", "Why (counted):", ""]
        out += [f"* {k}: {v}" for k, v in sorted(reasons.items())]
    if failed:
        out += ["", "Failures:", ""]
        out += [f"* seed {r['seed']}: {r['error']}" for r in failed]
    return out


def _numbers_out(text: str) -> str:
    """``text`` with its numbers as N (so reasons that differ only in them count together)."""
    import re

    return re.sub(r"\d+(\.\d+)?", "N", text)


def _reason_kind(reason: str) -> str:
    """A held parameter's reason without its numbers (so equal reasons count together)."""
    if reason.startswith("sigma"):
        return "sigma above the limit (not observed well enough)"
    if reason.startswith("the floor was seen"):
        return "floor not seen at theta ~ 0 and ~ pi in enough passes"
    return reason


def _capture_list(rows: list[dict], kind: str) -> list[str]:
    """One line per capture of C or sloped: what was drawn and how the calibration did."""
    out = []
    for r in sorted(_rows(rows, kind, C_CAL) + _rows(rows, kind, "skipped")
                    + _rows(rows, kind, "simulate"), key=lambda r: r["seed"]):
        head = f"* seed {r['seed']}: {r.get('label', r.get('scene', ''))}"
        if "beams" in r:
            head += f" (run with {r['beams']} beams)"
        if r.get("device_error"):
            head += "; device error " + ", ".join(
                f"{k.split('_')[0]} {v:+.3f}" for k, v in r["device_error"].items()
            )
        head += "; calibrated errors"
        if "error" in r:
            out.append(f"{head}: **{r['method']} failed**: {r['error']}")
            continue
        err = ", ".join(
            f"{k.split('_')[0]} {p['error']:+.4f}" + (f" (z {p['z']:+.1f})" if p["z"] is not None
                                                    else " (held)")
            for k, p in r["parameters"].items()
        )
        ref = {q["seed"]: q for q in _ok(_rows(rows, kind, CORRECT))}.get(r["seed"])
        th = f"theta RMS {r['theta_rms_mrad']:.2f} mrad, p95 {r['theta_p95_mrad']:.2f}"
        if ref:
            th += f" (true device {ref['theta_rms_mrad']:.2f}, {ref['theta_p95_mrad']:.2f})"
        if "theta_floor_rms_mrad" in r:
            th += f", floor-relative {r['theta_floor_rms_mrad']:.2f}"
            if ref:
                th += f" (true device {ref['theta_floor_rms_mrad']:.2f})"
        refused = f"; refused: {r['refused']}" if r.get("refused") else ""
        if "refused_fit" in r:
            refused += "; the refused fit's errors: " + ", ".join(
                f"{k.split('_')[0]} {p['error']:+.4f}" for k, p in r["refused_fit"].items()
            )
        out.append(f"{head}: {err}; {th}; rounds {r['rounds']}{refused}")
    return out


def summarize(rows: list[dict], meta: dict) -> str:
    out = [
        "# Self-calibration (issue 19): `python -m benchmarks.calibration`",
        "",
        f"Command: `{meta.get('command', '')}`; {meta.get('date', '')}; commit "
        f"{meta.get('commit', '')}; {meta.get('machine', '')}; wall time "
        f"{meta.get('wall_s', math.nan) / 60:.0f} min.",
        "",
        "Data: simulated captures with the simulator's default real-scanner imperfections on "
        "(range noise, short/long/rim returns, dropout bursts, timing jitter, mixed pixels). "
        "A and B: car park, flat floor, 30 s, 1067 beams, default pushes, no heading drift, "
        f"`simulate.seed` {_seeds(rows, 'A')}. A's device error: R0 +2 mm, R1 +3 mm, zenith "
        "offset +0.3 deg and scan plane tilt +0.3 deg together. C: `random_scenario(seed, "
        f"floor=\"flat\")`, seeds {_seeds(rows, 'C')}, beams capped at {MAX_BEAMS}, device errors "
        "uniform R0, R1 +-3 mm, both angles +-0.5 deg. Pillar distances: Eq. 8 cloud against "
        "the TLS reference placed with the exact `T_tls_world`, both cropped to the pillar rows "
        "(2.9 m < |x| < 3.9 m); a pair's error as "
        "|error| / distance, 1:N. `calibrate.turn_registration` "
        f"{'on' if meta.get('turns') else 'off'}.",
        "",
        "## A: the issue's setting (device 2 mm off)",
        "",
        *_setting_table(rows, "A", (CORRECT, UNCAL, CAL)),
        "",
        _verdict(rows, "A", CAL, CORRECT),
        *_turns_line(rows, "A", CAL),
        "",
        "## B: the nominal device (nothing gets worse)",
        "",
        *_setting_table(rows, "B", (NOM_REFINE, NOM_CAL)),
        "",
        _verdict(rows, "B", NOM_CAL, NOM_REFINE),
        *_turns_line(rows, "B", NOM_CAL),
        "",
        "## C: random flat-floor captures, random device errors",
        "",
        *_distribution_table(rows, "C"),
        "",
        *_capture_list(rows, "C"),
        "",
        "## Sloped floors (outside the 1-DoF calibration's model)",
        "",
        *_distribution_table(rows, "sloped"),
        "",
        *_capture_list(rows, "sloped"),
    ]
    if meta.get("interpretation"):
        out += ["", "## Reading", "", *meta["interpretation"]]
    return "\n".join(out) + "\n"


def _seeds(rows: list[dict], kind: str) -> str:
    seeds = sorted({r["seed"] for r in rows if r["kind"] == kind})
    if not seeds:
        return "none"
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}..{seeds[-1]}"
    return ", ".join(map(str, seeds))


def _machine() -> str:
    import os

    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python " \
           f"{platform.python_version()}"


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, text=True,
                              capture_output=True, check=True).stdout.strip()
    except Exception:  # noqa: BLE001
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=8, help="captures of A (and B)")
    parser.add_argument("--captures", type=int, default=24, help="random captures of C")
    parser.add_argument("--sloped", type=int, default=4, help="random sloped captures")
    parser.add_argument("--seed", type=int, default=0, help="first seed of A/B and of C")
    parser.add_argument("--sloped-seed", type=int, default=1000, help="first seed tried for sloped")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--turns", action="store_true", help="calibrate.turn_registration on")
    parser.add_argument("--summary", type=Path, help="only summarise these rows (a .json)")
    parser.add_argument("--out", type=Path, default=RESULTS / "calibration")
    args = parser.parse_args(argv)
    if args.summary:
        data = json.loads(args.summary.read_text())
        text = summarize(data["rows"], data["meta"])
        args.out.with_suffix(".md").write_text(text)
        print(text)
        return 0
    from vilma_opt.simulate.scenarios import random_scenario

    sloped_seeds, s = [], args.sloped_seed
    while len(sloped_seeds) < args.sloped:
        if random_scenario(s, floor="sloped").params["scene"] not in SLOPED_SCENES_SKIP:
            sloped_seeds.append(s)
        s += 1
    jobs = (
        [("A", s) for s in range(args.seed, args.seed + args.seeds)]
        + [("B", s) for s in range(args.seed, args.seed + args.seeds)]
        + [("sloped", s) for s in sloped_seeds]
        + [("C", s) for s in range(args.seed, args.seed + args.captures)]
    )
    meta = {
        "command": "python -m benchmarks.calibration " + " ".join(argv or []),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": _commit(),
        "machine": _machine(),
        "turns": args.turns,
    }
    import sys

    if argv is None:
        meta["command"] = "python -m benchmarks.calibration " + " ".join(sys.argv[1:])
    rows: list[dict] = []
    args.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(run_capture, k, s, turns=args.turns) for k, s in jobs]
        for i, fut in enumerate(futures):
            got = fut.result()
            rows += got
            meta["wall_s"] = time.perf_counter() - t0
            args.out.with_suffix(".json").write_text(
                json.dumps({"meta": meta, "rows": rows}, indent=1, default=float) + "\n"
            )
            line = ", ".join(
                f"{r['method']}: " + (r["error"] if "error" in r else f"{r['theta_rms_mrad']:.2f}")
                for r in got
            )
            print(f"[{i + 1}/{len(jobs)} {meta['wall_s']:.0f} s] {jobs[i]}: {line}", flush=True)
    text = summarize(rows, meta)
    args.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
