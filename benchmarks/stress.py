"""Stress benchmark: theta on hundreds of random captures, reported as distributions.

    python -m benchmarks.stress [--captures 200] [--seed 0] [--jobs 2] [--slope]
    python -m benchmarks.stress --only 17 42        # rerun chosen scenario seeds

Each capture is one :func:`vilma_opt.simulate.scenarios.random_scenario` (scene, floor, length,
resolution, noise and the imperfections real scanners make, start phase, imbalance, friction,
pushes, stops at any phase including with no floor in view, heading drift), simulated in memory
and refined as ``vilma-opt refine`` does (:func:`vilma_opt.run.refine_source`, the default
config). Recorded per capture: theta error against the floor-relative truth (RMS, p95, max) of
the refinement, of its start and of the paper's estimate (faithful, channel minima) and its
robust variant (5th percentile of the channels), whether refine refused the capture, and the
refine stage's time. With ``--slope``, sloped-floor captures also run ``--model slope-heading``.

Writes ``benchmarks/results/stress.json`` (every row) and ``stress.md``: per method and floor,
the median, p95 and worst of the per-capture RMS, the worst p95, the share of captures over
2 mrad RMS and the refused ones; then every capture that missed the targets (RMS <= 2 mrad,
p95 <= 5 mrad) with its seed, so it can be rerun and kept as a regression case
(``tests/data/stress_regressions.json``).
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

from vilma_opt.testing.theta import up_to_whole_turns

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
TARGET_RMS_MRAD = 2.0
TARGET_P95_MRAD = 5.0
TARGET_WORST_RMS_MRAD = 5.0


def _errors(theta: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """RMS, p95 and max of |theta - truth| in mrad, up to whole turns (:func:`up_to_whole_turns`)."""
    d = up_to_whole_turns(np.asarray(theta) - truth)
    e = np.abs(d) * 1e3
    return {
        "rms": float(np.sqrt(np.mean(e**2))),
        "p95": float(np.percentile(e, 95)),
        "max": float(e.max()),
    }


def run_case(seed: int, *, slope: bool = False, floor: str = "any") -> dict:
    """Simulate and refine one random scenario; never raises (errors are recorded)."""
    from vilma_opt.config import ChannelStatistic, InitialPhase, RefineModel
    from vilma_opt.errors import VilmaError
    from vilma_opt.estimate import estimate_from_channels
    from vilma_opt.run import refine_source
    from vilma_opt.simulate import simulate
    from vilma_opt.simulate.scenarios import random_scenario

    row: dict = {"seed": seed}
    try:
        scenario = random_scenario(seed, floor=floor)
        cfg = scenario.config()
        row.update(label=scenario.label, params=scenario.params)
        t0 = time.perf_counter()
        sim = simulate(cfg.simulate, cfg.device)
        row["simulate_s"] = time.perf_counter() - t0
        truth = sim.theta_floor_truth.theta_rad
        row["profiles"], row["beams"] = sim.capture.n_profiles, sim.capture.n_beams
        row["turns"] = float((truth[-1] - truth[0]) / (2 * math.pi))
        row["sloped"] = cfg.simulate.floor_relief_scale > 0
        try:
            t0 = time.perf_counter()
            run = refine_source(sim.capture, cfg)
            row["refine_s"] = time.perf_counter() - t0
            row["seconds"] = run.seconds
            row["refine"] = _errors(run.refined.theta.theta_rad, truth)
            # the stretches the report flags as not decided by the data (report.json's
            # start.ambiguous): how much of the error they hold, and the error elsewhere
            t = run.refined.theta.t_s
            flagged = np.zeros(t.size, bool)
            for amb in run.ambiguous:
                flagged |= (t >= amb.t0_s - 0.2) & (t <= amb.t1_s + 0.2)
            row["ambiguous"] = [a.report() for a in run.ambiguous]
            d = up_to_whole_turns(run.refined.theta.theta_rad - truth)
            row["error_share_flagged"] = float(np.sum(d[flagged] ** 2) / max(np.sum(d**2), 1e-300))
            if (~flagged).sum() > 10:
                row["refine_unflagged"] = _errors(
                    run.refined.theta.theta_rad[~flagged], truth[~flagged]
                )
            row["start"] = _errors(run.start.theta.theta_rad, truth)
            row["start_method"] = run.start.method
            row["recovery"] = run.recovery
            row["status"] = run.refined.solution.status
            if run.estimate is not None:
                row["paper"] = _errors(run.estimate.theta.theta_rad, truth)
            scan = run.scan
            robust = cfg.estimate.model_copy(
                update={
                    "channel_statistic": ChannelStatistic.PERCENTILE,
                    "initial_phase": InitialPhase.DETECT,
                }
            )
            try:
                est = estimate_from_channels(
                    scan.d_robust_m[:, 0],
                    scan.d_robust_m[:, 1],
                    scan.zenith_t_s,
                    cfg.device,
                    robust,
                    source=scan.source,
                )
                row["paper_robust"] = _errors(est.theta.theta_rad, truth)
            except VilmaError:
                pass
        except VilmaError as exc:
            row["refused"] = str(exc)
        if slope and row["sloped"] and "refused" not in row:
            cfg_s = cfg.model_copy(
                update={
                    "refine": cfg.refine.model_copy(update={"model": RefineModel.SLOPE_HEADING})
                }
            )
            try:
                t0 = time.perf_counter()
                run_s = refine_source(sim.capture, cfg_s)
                row["slope_s"] = time.perf_counter() - t0
                row["slope"] = _errors(
                    run_s.theta.theta_rad, truth
                )  # what --model slope-heading gives
                if run_s.model_note:
                    row["slope_rejected"] = run_s.model_note  # the 1-DoF result, with a note
                else:
                    row["slope_model"] = _errors(run_s.placement.theta.theta_rad, truth)
            except VilmaError as exc:
                row["slope_refused"] = str(exc)
    except Exception:  # noqa: BLE001 - a benchmark records what broke and goes on
        row["crash"] = traceback.format_exc(limit=8)
    return row


def _missed(row: dict, key: str = "refine") -> bool:
    r = row.get(key)
    return r is None or r["rms"] > TARGET_RMS_MRAD or r["p95"] > TARGET_P95_MRAD


def summarize(rows: list[dict]) -> str:
    def dist(key: str, sub: list[dict]) -> str:
        vals = [r[key] for r in sub if key in r]
        if not vals:
            return f"| {key} | 0 | – | – | – | – | – |"
        rms = np.array([v["rms"] for v in vals])
        p95 = np.array([v["p95"] for v in vals])
        over = float(np.mean(rms > TARGET_RMS_MRAD)) * 100
        return (
            f"| {NAMES.get(key, key)} | {len(vals)} | {np.median(rms):.2f} | {np.percentile(rms, 95):.2f} | "
            f"{rms.max():.2f} | {p95.max():.2f} | {over:.1f} % |"
        )

    lines = [
        f"# Stress benchmark: theta on {len(rows)} random captures",
        "",
        f"Run {date.today().isoformat()} on {platform.node()} ({os.cpu_count()} cores), "
        f"python {platform.python_version()}. Scenarios: `vilma_opt.simulate.scenarios.random_scenario(seed)` "
        f"for seeds {min(r['seed'] for r in rows)}..{max(r['seed'] for r in rows)}; the simulator's imperfections "
        "as drawn there (short returns 0-1 %, long 0-0.3 %, dropout bursts, rim returns, 1-5 mm noise).",
        "",
        "Per-capture theta RMS against the floor-relative truth, in mrad: the median, the 95th percentile and the "
        "worst over the captures, the worst per-capture p95, and the share of captures over 2 mrad RMS.",
        "",
    ]
    refused = [r for r in rows if "refused" in r]
    crashed = [r for r in rows if "crash" in r]
    for title, sub in (
        ("all captures", rows),
        ("flat floors", [r for r in rows if not r.get("sloped")]),
        ("sloped floors", [r for r in rows if r.get("sloped")]),
    ):
        lines += [
            f"## {title}",
            "",
            "| method | captures | median RMS | p95 of RMS | worst RMS | worst p95 | over 2 mrad |",
            "|---|---|---|---|---|---|---|",
        ]
        for key in (
            "refine",
            "refine_unflagged",
            "slope",
            "slope_model",
            "start",
            "paper_robust",
            "paper",
        ):
            if any(key in r for r in sub):
                lines.append(dist(key, sub))
        lines.append("")
    lines += [f"Refused by refine: {len(refused)}; crashed: {len(crashed)}.", ""]
    tried = [r for r in rows if "slope" in r]
    if tried:
        rejected = [r for r in tried if "slope_rejected" in r]
        lines += [
            f"--model slope-heading ran on {len(tried)} sloped captures; its result was rejected (its theta lost the "
            f"floor lines that the 1-DoF theta explains, so the 1-DoF result was written, and said) on "
            f"{len(rejected)}: seeds {', '.join(str(r['seed']) for r in rejected) or '-'}.",
            "",
        ]
    over = [r for r in rows if "refine" in r and r["refine"]["rms"] > TARGET_RMS_MRAD]
    explained = [r for r in over if r.get("error_share_flagged", 0.0) >= 0.8]
    lines += [
        f"Captures over 2 mrad RMS: {len(over)}; of them {len(explained)} hold 80 % or more of their squared "
        "error in stretches report.json flags as ambiguous (a rest with no floor in view, a mirror branch at "
        'a vertical, the upright start): the row "outside flagged stretches" is the error where the report '
        "claims the data decide.",
        "",
    ]
    times = [r["refine_s"] for r in rows if "refine_s" in r]
    if times:
        lines += [
            f"Refine stage (scan, start, refine) per capture: median {np.median(times):.1f} s, "
            f"max {max(times):.1f} s.",
            "",
        ]
    missed = [r for r in rows if _missed(r) or "crash" in r]
    lines += ["## Captures that missed the targets (RMS <= 2 mrad, p95 <= 5 mrad)", ""]
    if not missed:
        lines.append("None.")
    for r in missed:
        what = r.get("refused") or (r.get("crash", "").strip().splitlines() or [""])[-1]
        ref = r.get("refine")
        err = (
            f"RMS {ref['rms']:.2f}, p95 {ref['p95']:.2f}, max {ref['max']:.1f} mrad"
            if ref
            else what
        )
        lines.append(f"- seed {r['seed']}: {r.get('label', '?')}: {err}")
    return "\n".join(lines) + "\n"


NAMES = {
    "refine": "refine (default)",
    "refine_unflagged": "refine, outside flagged stretches",
    "slope": "refine --model slope-heading (its result, or the 1-DoF one where it is rejected)",
    "slope_model": "the slope-heading model where it was kept",
    "start": "its start (floor lines)",
    "paper_robust": "paper, robust channels (5th percentile)",
    "paper": "paper's estimate (faithful)",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--captures", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0, help="first scenario seed")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument(
        "--slope", action="store_true", help="also run --model slope-heading on sloped floors"
    )
    parser.add_argument("--floor", default="any", choices=("any", "flat", "sloped"))
    parser.add_argument("--only", type=int, nargs="*", help="these scenario seeds only")
    parser.add_argument("--out", type=Path, default=RESULTS / "stress")
    args = parser.parse_args(argv)
    seeds = args.only if args.only else list(range(args.seed, args.seed + args.captures))
    rows = []
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(run_case, s, slope=args.slope, floor=args.floor) for s in seeds]
        for i, fut in enumerate(futures):
            row = fut.result()
            rows.append(row)
            ref = row.get("refine")
            what = (
                f"refine {ref['rms']:.2f}/{ref['p95']:.2f}/{ref['max']:.1f} mrad"
                if ref
                else f"REFUSED {row.get('refused', '')[:80]}"
                if "refused" in row
                else "CRASH"
            )
            print(
                f"[{i + 1}/{len(seeds)}] seed {row['seed']}: {row.get('label', '')}: {what}",
                flush=True,
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=float) + "\n")
    text = summarize(rows)
    args.out.with_suffix(".md").write_text(text)
    print(text)
    print(f"{len(rows)} captures in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
