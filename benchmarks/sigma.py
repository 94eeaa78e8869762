"""Sigma calibration benchmark: is theta's stated standard deviation the size of its error?

    python -m benchmarks.sigma [--captures 160] [--seed 0] [--jobs 1]
    python -m benchmarks.sigma --only 17 42        # rerun chosen case seeds

Each case is one small random capture, half of them from each of two generators (the seed's
parity chooses):

* ``analytic`` (:mod:`vilma_opt.testing.analytic`, even seeds): exact ray-plane intersections
  in a box corridor, Gaussian range noise only; the motion a piecewise-linear speed (a start at
  rest or rolling, a push, a change of speed, in 40 % of the cases a stop of 0.3..1 s and a
  restart) with an off-centre mass wobble 0..0.4;
* ``simulated`` (:func:`vilma_opt.simulate.simulate`, odd seeds): a packaged scene (hallway,
  carpark, carpark-empty, yard), flat or with its floor relief (scale 0.5..1.5, a third of the
  cases), the wheel's dynamics (1..3 pushes, imbalance 0..1 kg, 30 % with a brake) and the
  real scanner's imperfections (short returns 0..1 %, long 0..0.3 %, dropout bursts 0..0.05 per
  profile, rim returns 0..0.1, profile timing jitter 0..40 us, mixed pixels).

Both: 3..5 s (up to 8 s, time for two turns, for a slow wheel), 300..1000 beams (log-uniform),
range noise 1..5 mm, mean speed 0.3..3 turns/s (log-uniform) reached at 5..20 rad/s^2, a third
starting upright (theta(0) = 0, the paper's assumption). Each is refined
as ``vilma-opt refine`` does (:func:`vilma_opt.run.refine_source`, the default config), and the
sigma it states (theta_sigma.csv) is set against the truth (the floor-relative theta).

Per profile the error e = theta - truth (up to whole turns), and its class: the floor seen
(the profile has a floor observation in the final solve) or bridged (none: the motion prior
carries theta); the phase (theta mod 2 pi within pi/8 of 0, of pi, of +-pi/2, or between); at
rest or rolling. Recorded per capture and pooled: the share of profiles with |e| <= k sigma for
k = 1, 2, 3 (a Gaussian: 68.3, 95.4, 99.7 %) and RMS(sigma) / RMS(e) (1 when calibrated).

Writes ``benchmarks/results/sigma.json`` (every case) and ``sigma.md``; the targets (issue 20)
are a pooled 2-sigma coverage in 90..99 % and RMS(sigma) / RMS(e) <= 3 where the floor is seen.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from datetime import date
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
KS = (1, 2, 3)
GAUSS_COVERAGE = {1: 68.27, 2: 95.45, 3: 99.73}
TARGET_COVERAGE_2 = (90.0, 99.0)  # percent, pooled
TARGET_RATIO = 3.0  # RMS(sigma) / RMS(e) where the floor is seen
SPEED_TURNS_S = (0.3, 3.0)
MAX_ACCEL_RAD_S2 = 20.0  # a hand push; harder ones can slip a turn (LOST_RAD)
LOST_RAD = 0.5  # a profile this far off (after whole turns): the refinement lost track
SCENES = ("hallway", "carpark", "carpark-empty", "yard")
CLASSES = (
    "all",
    "floor seen",
    "bridged",
    "near 0",
    "near pi",
    "near pi/2",
    "between",
    "rolling",
    "at rest",
    "floor seen, rolling",
)


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def _common(rng: np.random.Generator) -> dict:
    duration = float(rng.uniform(3.0, 5.0))
    turns_per_s = round(_log_uniform(rng, *SPEED_TURNS_S), 3)
    return {
        # long enough for 2 turns at the mean speed (refine needs one; a slow wheel gets longer)
        "duration_s": round(min(max(duration, 2.0 / turns_per_s + 1.0), 8.0), 2),
        "beams": int(round(_log_uniform(rng, 300, 1000))),
        "noise_m": round(float(rng.uniform(0.001, 0.005)), 5),
        "turns_per_s": turns_per_s,
        "accel_rad_s2": round(float(rng.uniform(5.0, MAX_ACCEL_RAD_S2)), 2),
        "upright": bool(rng.random() < 1.0 / 3.0),
        "phase_rad": round(float(rng.uniform(0.0, 2 * math.pi)), 4),
    }


def analytic_case(seed: int, rng: np.random.Generator, p: dict):
    """(capture, truth at the profile instants as a function, config) of an analytic capture."""
    from vilma_opt.config import load_config
    from vilma_opt.testing.analytic import Motion, analytic_capture, device_sets, small_device

    w = 2 * math.pi * p["turns_per_s"]
    dur = p["duration_s"]
    knots: list[tuple[float, float]] = []
    t = 0.0
    if rng.random() < 0.5:  # at rest, then a push
        t = round(float(rng.uniform(0.2, 0.6)), 3)
        knots += [(0.0, 0.0), (t, 0.0)]
        top = w * float(rng.uniform(1.0, 1.5))
        t += round(top / p["accel_rad_s2"], 3)
        knots.append((t, top))
    else:
        knots.append((0.0, w * float(rng.uniform(0.7, 1.3))))
    stop = rng.random() < 0.4
    p["stop"] = stop
    if stop:  # rolls to a stop, rests, is pushed again
        t1 = t + float(rng.uniform(0.6, 1.2))
        t2 = t1 + float(rng.uniform(0.3, 1.0))
        t3 = t2 + w / p["accel_rad_s2"]
        knots += [(t1, 0.0), (t2, 0.0), (t3, w)]
        t = t3
    # the rest of the capture: a slower or faster stretch (friction, a push)
    knots.append((max(t + 0.3, dur - 0.2), w * float(rng.uniform(0.5, 1.5))))
    wobble = round(float(rng.uniform(0.0, 0.4)), 3)
    p.update(knots=[(round(a, 3), round(b, 3)) for a, b in knots], mass_wobble=wobble)
    motion = Motion(
        knots=tuple(knots), mass_wobble=wobble, theta0_rad=0.0 if p["upright"] else p["phase_rad"]
    )
    device = small_device(p["beams"])
    ac = analytic_capture(motion, dur, device=device, noise_m=p["noise_m"], seed=seed)
    cfg = load_config(None, [s for s in device_sets(device) if s != "--set"])
    return ac.capture, motion.theta, cfg


def simulated_case(seed: int, rng: np.random.Generator, p: dict):
    """(capture, truth at the profile instants, config) of a simulated capture."""
    from vilma_opt.config import DeviceConfig, SimMotionConfig, load_config
    from vilma_opt.simulate import simulate
    from vilma_opt.simulate.scenarios import effective_inertia

    p["scene"] = SCENES[int(rng.integers(len(SCENES)))]
    p["floor_relief_scale"] = (
        round(float(rng.uniform(0.5, 1.5)), 3) if rng.random() < 1.0 / 3.0 else 0.0
    )
    sensor = {
        "short_return_probability": round(float(rng.uniform(0.0, 0.01)), 6),
        "long_return_probability": round(float(rng.uniform(0.0, 0.003)), 6),
        "dropout_burst_probability": round(float(rng.uniform(0.0, 0.05)), 5),
        "rim_return_probability": round(float(rng.uniform(0.0, 0.1)), 5),
        "profile_time_jitter_s": round(float(rng.uniform(0.0, 4e-5)), 8),
    }
    # impulse for the target speed: omega = j R0 / J (J with the imbalance's mean part)
    imbalance = round(float(rng.uniform(0.0, 1.0)), 3)
    device = DeviceConfig()
    r0 = device.rolling_radius_m
    inertia = effective_inertia(device, SimMotionConfig(imbalance_mass_kg=imbalance))
    first = round(float(rng.uniform(0.2, 1.0)), 3)
    n_push = int(rng.integers(1, 4))
    times = [first] + sorted(
        round(float(x), 3) for x in rng.uniform(first + 0.8, p["duration_s"] - 0.5, n_push - 1)
    )
    times = [x for i, x in enumerate(times) if i == 0 or x - times[i - 1] >= 0.6]
    omega = 2 * math.pi * p["turns_per_s"]
    impulses = [round(omega * inertia / r0, 3)] + [
        round(float(rng.uniform(0.2, 0.5)) * omega * inertia / r0, 3) for _ in times[1:]
    ]
    brake = rng.random() < 0.3 and p["duration_s"] - first > 2.0
    brakes = [round(float(rng.uniform(first + 0.8, p["duration_s"] - 1.0)), 3)] if brake else []
    p.update(
        sensor,
        imbalance_mass_kg=imbalance,
        push_times_s=times,
        push_impulses_N_s=impulses,
        brake_times_s=brakes,
    )
    start_deg = 0.0 if p["upright"] else min(round(math.degrees(p["phase_rad"]), 2), 359.99)
    overrides = [
        f"simulate.scene='{p['scene']}'",
        f"simulate.seed={seed}",
        f"simulate.duration_s={p['duration_s']}",
        f"simulate.floor_relief_scale={p['floor_relief_scale']}",
        f"device.beams_per_profile={p['beams']}",
        f"simulate.sensor.range_noise_m={p['noise_m']}",
        *(f"simulate.sensor.{k}={v!r}" for k, v in sensor.items()),
        f"simulate.motion.start_theta_deg={start_deg}",
        f"simulate.motion.imbalance_mass_kg={imbalance}",
        f"simulate.motion.imbalance_angle_deg={round(float(rng.uniform(0, 359)), 2)}",
        f"simulate.motion.push_times_s={times}",
        f"simulate.motion.push_impulses_N_s={impulses}",
        f"simulate.motion.brake_times_s={brakes}",
        f"simulate.motion.push_duration_s={round(max(0.4, omega / p['accel_rad_s2']), 3)}",
        "simulate.tls.stations=1",
        "simulate.tls.angular_step_deg=10.0",
    ]
    cfg = load_config(None, overrides)
    sim = simulate(cfg.simulate, cfg.device)
    truth = sim.theta_floor_truth
    return sim.capture, lambda t: np.interp(t, truth.t_s, truth.theta_rad), cfg


def classes(truth: np.ndarray, seen: np.ndarray) -> dict[str, np.ndarray]:
    """Each profile's classes (module docstring): name -> (P,) bool."""
    phase = np.mod(truth + math.pi, 2 * math.pi) - math.pi  # in [-pi, pi)
    eighth = math.pi / 8
    near0 = np.abs(phase) < eighth
    near_pi = np.abs(phase) > math.pi - eighth
    near_half = np.abs(np.abs(phase) - math.pi / 2) < eighth
    rate = np.gradient(truth)
    rest = np.abs(rate) < 1e-5
    return {
        "all": np.ones(truth.size, bool),
        "floor seen": seen,
        "bridged": ~seen,
        "near 0": near0,
        "near pi": near_pi,
        "near pi/2": near_half,
        "between": ~(near0 | near_pi | near_half),
        "rolling": ~rest,
        "at rest": rest,
        "floor seen, rolling": seen & ~rest,
    }


def tally(err: np.ndarray, sigma: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Counts that pool by summing: profiles, within k sigma, sum of e^2 and of sigma^2."""
    e, s = np.abs(err[mask]), sigma[mask]
    out = {"n": int(mask.sum()), "e2": float(np.sum(e**2)), "s2": float(np.sum(s**2))}
    for k in KS:
        out[f"in{k}"] = int(np.count_nonzero(e <= k * s))
    return out


def evaluate(error: np.ndarray, sigma: np.ndarray, truth: np.ndarray, seen: np.ndarray) -> dict:
    """Per-class tallies of one capture's stated sigma against its error (whole turns removed:
    they are no error)."""
    return {name: tally(error, sigma, m) for name, m in classes(truth, seen).items()}


def run_case(seed: int) -> dict:
    """Generate and refine one case; never raises (errors are recorded)."""
    from vilma_opt.errors import VilmaError
    from vilma_opt.run import refine_source
    from vilma_opt.testing.theta import up_to_whole_turns

    rng = np.random.default_rng([seed, 20])
    family = "analytic" if seed % 2 == 0 else "simulated"
    p = _common(rng)
    row: dict = {"seed": seed, "family": family, "params": p}
    try:
        make = analytic_case if family == "analytic" else simulated_case
        capture, truth_at, cfg = make(seed, rng, p)
        row["profiles"], row["beams"] = capture.n_profiles, capture.n_beams
        t0 = time.perf_counter()
        run = refine_source(capture, cfg)
        row["refine_s"] = time.perf_counter() - t0
        theta = run.theta
        truth = truth_at(theta.t_s)
        seen = np.zeros(theta.t_s.size, bool)
        seen[np.unique(run.refined.observations.profile)] = True
        row["turns"] = float((truth[-1] - truth[0]) / (2 * math.pi))
        d = up_to_whole_turns(theta.theta_rad - truth)
        row["tally"] = evaluate(d, theta.sigma_rad, truth, seen)
        row["max_error_rad"] = float(np.abs(d).max())
        row["lost"] = row["max_error_rad"] > LOST_RAD
        row["ambiguous"] = len(run.ambiguous)
    except VilmaError as exc:
        row["refused"] = str(exc)
    except Exception:  # noqa: BLE001 - a benchmark records what broke and goes on
        row["crash"] = traceback.format_exc(limit=8)
    return row


def coverage(t: dict, k: int) -> float:
    return 100.0 * t[f"in{k}"] / t["n"] if t["n"] else float("nan")


def ratio(t: dict) -> float:
    """RMS(sigma) / RMS(e)."""
    return math.sqrt(t["s2"] / t["e2"]) if t["n"] and t["e2"] > 0 else float("nan")


def pool(rows: list[dict], name: str) -> dict:
    keys = ("n", "e2", "s2", *(f"in{k}" for k in KS))
    return {k: sum(r["tally"][name][k] for r in rows) for k in keys}


def tracked(rows: list[dict]) -> list[dict]:
    """The cases refined without losing track (no profile LOST_RAD off): those sigma speaks for.
    A slipped turn or a mirror branch is a failure of theta, not an error of its size; the
    benchmark lists them apart."""
    return [r for r in rows if "tally" in r and not r["lost"]]


def summary(rows: list[dict]) -> dict:
    """Pooled and per-capture numbers (what sigma.md shows; the tests check the same)."""
    ok = tracked(rows)
    out: dict = {"captures": len(ok), "lost": sum(bool(r.get("lost")) for r in rows), "classes": {}}
    for name in CLASSES:
        t = pool(ok, name)
        out["classes"][name] = {
            "profiles": t["n"],
            **{f"coverage_{k}": coverage(t, k) for k in KS},
            "rms_error_mrad": 1e3 * math.sqrt(t["e2"] / t["n"]) if t["n"] else float("nan"),
            "rms_sigma_mrad": 1e3 * math.sqrt(t["s2"] / t["n"]) if t["n"] else float("nan"),
            "ratio": ratio(t),
        }
    per2 = np.array([coverage(r["tally"]["all"], 2) for r in ok])
    per_ratio = np.array([ratio(r["tally"]["floor seen"]) for r in ok])
    per_rolling = np.array([ratio(r["tally"]["floor seen, rolling"]) for r in ok])
    out["per_capture"] = {
        "coverage_2_min": float(per2.min()),
        "coverage_2_p5": float(np.percentile(per2, 5)),
        "coverage_2_median": float(np.median(per2)),
        "ratio_floor_seen_max": float(np.nanmax(per_ratio)),
        "ratio_floor_seen_p95": float(np.nanpercentile(per_ratio, 95)),
        "ratio_floor_seen_median": float(np.nanmedian(per_ratio)),
        "ratio_floor_seen_min": float(np.nanmin(per_ratio)),
        "captures_coverage_2_below_90": int(np.sum(per2 < 90.0)),
        "captures_ratio_above_3": int(np.sum(per_ratio > TARGET_RATIO)),
        "ratio_floor_seen_rolling_median": float(np.nanmedian(per_rolling)),
        "ratio_floor_seen_rolling_p95": float(np.nanpercentile(per_rolling, 95)),
        "captures_ratio_rolling_above_3": int(np.sum(per_rolling > TARGET_RATIO)),
    }
    return out


def _fmt(x: float, digits: int = 1) -> str:
    return "–" if not np.isfinite(x) else f"{x:.{digits}f}"


def render(rows: list[dict], seconds: float) -> str:
    ok = tracked(rows)
    bad = [r for r in rows if "tally" not in r]
    lost = [r for r in rows if r.get("lost")]
    seeds = [r["seed"] for r in rows]
    lines = [
        f"# Sigma calibration: theta's stated sigma against its error on {len(ok)} random captures",
        "",
        f"Run {date.today().isoformat()} on {platform.node()} ({os.cpu_count()} cores), python "
        f"{platform.python_version()}, {seconds:.0f} s. Cases: `benchmarks.sigma.run_case(seed)` for seeds "
        f"{min(seeds)}..{max(seeds)} (even: analytic corridor, Gaussian noise only; odd: the simulator's "
        "scenes with the real scanner's imperfections; see the module docstring): 3..8 s, 300..1000 beams, "
        "1..5 mm noise, 0.3..3 turns/s, pushes, stops, imbalance or wobble; refined with the default config "
        "(`refine_source`), sigma as in theta_sigma.csv.",
        "",
        "Share of profiles with |error| <= k sigma (a Gaussian gives 68.3 / 95.4 / 99.7 %) and RMS(sigma) / "
        "RMS(error) (1 when calibrated). Targets: pooled 2-sigma coverage 90..99 %, ratio <= 3 where the "
        "floor is seen, as the median over captures (the pooled ratio in the tables is dominated by the few "
        "captures with errors of tens of mrad).",
        "",
    ]
    simulated = [r for r in ok if r["family"] == "simulated"]
    for title, sub in (
        ("all captures", ok),
        ("analytic", [r for r in ok if r["family"] == "analytic"]),
        ("simulated, flat floor", [r for r in simulated if not r["params"]["floor_relief_scale"]]),
        ("simulated, floor relief", [r for r in simulated if r["params"]["floor_relief_scale"]]),
    ):
        if not sub:
            continue
        s = summary(sub)
        lines += [
            f"## {title} ({len(sub)} captures)",
            "",
            "| profiles | count | within 1 sigma | within 2 sigma | within 3 sigma "
            "| RMS error (mrad) | RMS sigma (mrad) | sigma / error |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name in CLASSES:
            c = s["classes"][name]
            if not c["profiles"]:
                continue
            lines.append(
                f"| {name} | {c['profiles']} | {_fmt(c['coverage_1'])} % | {_fmt(c['coverage_2'])} % | "
                f"{_fmt(c['coverage_3'])} % | {_fmt(c['rms_error_mrad'], 3)} | {_fmt(c['rms_sigma_mrad'], 3)} | "
                f"{_fmt(c['ratio'], 2)} |"
            )
        pc = s["per_capture"]
        lines += [
            "",
            f"Per capture, 2-sigma coverage of all profiles: worst {_fmt(pc['coverage_2_min'])} %, p5 "
            f"{_fmt(pc['coverage_2_p5'])} %, median {_fmt(pc['coverage_2_median'])} %; "
            f"{pc['captures_coverage_2_below_90']} captures below 90 %. Sigma / error where the floor is seen: "
            f"smallest {_fmt(pc['ratio_floor_seen_min'], 2)}, median {_fmt(pc['ratio_floor_seen_median'], 2)}, "
            f"p95 {_fmt(pc['ratio_floor_seen_p95'], 2)}, largest {_fmt(pc['ratio_floor_seen_max'], 2)}; "
            f"{pc['captures_ratio_above_3']} captures above 3 (where the floor is seen and the wheel rolls: "
            f"median {_fmt(pc['ratio_floor_seen_rolling_median'], 2)}, p95 "
            f"{_fmt(pc['ratio_floor_seen_rolling_p95'], 2)}, {pc['captures_ratio_rolling_above_3']} above 3).",
            "",
        ]
    worst = sorted(ok, key=lambda r: coverage(r["tally"]["all"], 2))[:8]
    lines += ["## Captures with the lowest 2-sigma coverage", ""]
    for r in worst:
        a = r["tally"]["all"]
        f = r["tally"]["floor seen"]
        p = r["params"]
        what = p.get("scene", "corridor") + (f", relief {p['floor_relief_scale']}" if p.get("floor_relief_scale") else "")
        lines.append(
            f"- seed {r['seed']} ({r['family']}, {what}, {p['turns_per_s']} turns/s, {1e3 * p['noise_m']:.1f} mm, "
            f"{p['beams']} beams): within 2 sigma {coverage(a, 2):.1f} %, RMS error "
            f"{1e3 * math.sqrt(a['e2'] / a['n']):.3f} mrad, sigma / error where the floor is seen {ratio(f):.2f}"
        )
    bands = ((0.3, 0.7), (0.7, 1.0), (1.0, 1.4), (1.4, 2.0), (2.0, 3.0))
    refined = [r for r in rows if "tally" in r]
    by_speed = []
    for lo, hi in bands:
        sub = [r for r in refined if lo <= r["params"]["turns_per_s"] < hi]
        by_speed.append(f"{lo:g}..{hi:g} turns/s: {sum(r['lost'] for r in sub)} of {len(sub)}")
    lines += [
        "",
        f"Lost track (a profile over {LOST_RAD} rad off after whole turns; left out above): "
        f"{len(lost)}; by mean speed, {'; '.join(by_speed)}.",
    ]
    for r in lost:
        p = r["params"]
        lines.append(
            f"- seed {r['seed']} ({r['family']}, {p.get('scene', 'corridor')}, {p['turns_per_s']} turns/s, "
            f"{p['accel_rad_s2']} rad/s^2): max error {r['max_error_rad']:.2f} rad"
        )
    lines += ["", f"Refused: {sum('refused' in r for r in bad)}; crashed: {sum('crash' in r for r in bad)}."]
    for r in bad:
        what = r.get("refused") or r.get("crash", "").strip().splitlines()[-1]
        lines.append(f"- seed {r['seed']} ({r['family']}): {what[:160]}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--captures", type=int, default=160)
    parser.add_argument("--seed", type=int, default=0, help="first case seed")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--only", type=int, nargs="*", help="these case seeds only")
    parser.add_argument("--out", type=Path, default=RESULTS / "sigma")
    args = parser.parse_args(argv)
    seeds = args.only if args.only else list(range(args.seed, args.seed + args.captures))
    t0 = time.perf_counter()
    rows = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool_:
        for i, row in enumerate(pool_.map(run_case, seeds)):
            rows.append(row)
            if row.get("lost"):
                what = f"LOST TRACK (max error {row['max_error_rad']:.2f} rad)"
            elif "tally" in row:
                a = row["tally"]["all"]
                what = f"2-sigma {coverage(a, 2):.1f} %, ratio {ratio(row['tally']['floor seen']):.2f}"
            else:
                what = "REFUSED" if "refused" in row else "CRASH"
            print(f"[{i + 1}/{len(seeds)}] seed {row['seed']} {row['family']}: {what}", flush=True)
    seconds = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"summary": summary(rows), "seconds": seconds, "cases": rows}
    args.out.with_suffix(".json").write_text(json.dumps(payload, indent=1, default=float) + "\n")
    text = render(rows, seconds)
    args.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
