"""Model-fit benchmark: does the floor misfit tell a flat floor from one the 1-DoF model cannot fit?

    python -m benchmarks.model_fit [--captures 80] [--seed 0] [--jobs 1] [--auto]
    python -m benchmarks.model_fit --summary benchmarks/results/model_fit.json

Each seed is one :func:`vilma_opt.simulate.scenarios.random_scenario` twice, with the floor
``flat`` (relief scale 0) and ``sloped`` (0.5..1.5; the rest of the scenario is the same),
refined as ``vilma-opt refine`` does with the default config (:func:`vilma_opt.run.refine_source`).
Recorded per capture: the floor misfit (``report.json["refine"]["floor_misfit"]``) and the
1-DoF theta error against the floor-relative truth (RMS and median of |error|, mrad).

Classes: ``flat`` (relief 0); ``planar`` (the sloped draw of the yard, whose relief is a plane
with two shallow drains); ``sloped`` (the car parks: slopes changing under the path and 4.5 m
wide drains). The hallway's floor has no relief at any scale: its sloped draw is the flat
capture again, and is not run. A planar floor is the
flat floor for the 1-DoF model (theta relative to the floor still fits), so the misfit is
judged flat + planar against sloped: the false alarms are flat or planar captures above
``refine.floor_misfit_max``, the misses sloped ones at or below it.

With ``--auto``, every capture above the limit also runs ``refine.model = "auto"`` (the
slope-heading model there) and its theta error is recorded beside the 1-DoF one.

Writes ``benchmarks/results/model_fit.json`` (every row) and ``model_fit.md``.
"""

from __future__ import annotations

import argparse
import json
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from vilma_opt.testing.theta import up_to_whole_turns

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
PLANAR_SCENES = ("yard",)
NO_RELIEF_SCENES = ("hallway",)  # its sloped draw is its flat capture


def _errors(theta: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    d = up_to_whole_turns(theta - truth)
    return {
        "rms": 1e3 * float(np.sqrt(np.mean(d * d))),
        "median": 1e3 * float(np.median(np.abs(d))),
        "p95": 1e3 * float(np.percentile(np.abs(d), 95)),
    }


def classify(floor: str, scene: str) -> str:
    if floor == "flat":
        return "flat"
    if scene in NO_RELIEF_SCENES:
        return "same as flat"
    return "planar" if scene in PLANAR_SCENES else "sloped"


def run_case(seed: int, floor: str, *, auto: bool = False) -> dict:
    """Simulate and refine one scenario; never raises (errors are recorded)."""
    from vilma_opt.config import RefineModel
    from vilma_opt.errors import VilmaError
    from vilma_opt.run import refine_source
    from vilma_opt.simulate import simulate
    from vilma_opt.simulate.scenarios import random_scenario

    row: dict = {"seed": seed, "floor": floor}
    try:
        scenario = random_scenario(seed, floor=floor)
        cfg = scenario.config()
        p = scenario.params
        row |= {
            "label": scenario.label,
            "scene": p["scene"],
            "floor_relief_scale": p["floor_relief_scale"],
            "beams": p["beams_per_profile"],
            "range_noise_m": p["range_noise_m"],
            "class": classify(floor, p["scene"]),
        }
        if row["class"] == "same as flat":
            return row
        sim = simulate(cfg.simulate, cfg.device)
        truth = sim.theta_floor_truth.theta_rad
        t0 = time.perf_counter()
        run = refine_source(sim.capture, cfg)
        row["refine_s"] = time.perf_counter() - t0
        row["floor_misfit"] = run.refined.floor_misfit
        row["one_dof"] = _errors(run.refined.theta.theta_rad, truth)
        if auto and not run.model_fit.fits:
            cfg_a = cfg.model_copy(
                update={"refine": cfg.refine.model_copy(update={"model": RefineModel.AUTO})}
            )
            t0 = time.perf_counter()
            run_a = refine_source(sim.capture, cfg_a)
            row["auto_s"] = time.perf_counter() - t0
            row["auto_model"] = run_a.model_fit.model
            row["auto_note"] = run_a.model_note
            row["auto"] = _errors(run_a.theta.theta_rad, truth)
    except VilmaError as exc:
        row["refused"] = str(exc)
    except Exception:  # noqa: BLE001 - a benchmark records what broke and goes on
        row["crash"] = traceback.format_exc(limit=8)
    return row


def _dist(values: np.ndarray) -> str:
    if values.size == 0:
        return "– | – | – | – | –"
    q = np.percentile(values, [5, 50, 95])
    return f"{values.min():.4f} | {q[0]:.4f} | {q[1]:.4f} | {q[2]:.4f} | {values.max():.4f}"


def summarize(rows: list[dict], limit: float) -> str:
    rows = [r for r in rows if r.get("class") != "same as flat"]
    ok = [r for r in rows if "floor_misfit" in r]
    out = [
        "# Floor misfit: flat floors against sloped ones (`python -m benchmarks.model_fit`)",
        "",
        f"{len(ok)} captures refined ({len(rows) - len(ok)} refused or crashed), "
        f"limit `refine.floor_misfit_max` = {limit:g}.",
        "",
        "| class | captures | min | p5 | median | p95 | max | above the limit "
        "| 1-DoF median \\|error\\|, median / max over the captures (mrad) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for cls in ("flat", "planar", "sloped"):
        sub = [r for r in ok if r["class"] == cls]
        v = np.array([r["floor_misfit"] for r in sub])
        e = np.array([r["one_dof"]["median"] for r in sub])
        above = int(np.sum(v > limit))
        err = f"{np.median(e):.2f} / {e.max():.2f}" if e.size else "–"
        out.append(f"| {cls} | {v.size} | {_dist(v)} | {above} | {err} |")
    fit = np.array([r["floor_misfit"] for r in ok if r["class"] != "sloped"])
    bad = np.array([r["floor_misfit"] for r in ok if r["class"] == "sloped"])
    if fit.size and bad.size:
        planar = np.array([r["floor_misfit"] for r in ok if r["class"] == "planar"])
        out += [
            "",
            f"False alarms (flat or planar above the limit): {int(np.sum(fit > limit))} of "
            f"{fit.size} ({100 * np.mean(fit > limit):.1f} %); misses (sloped at or below): "
            f"{int(np.sum(bad <= limit))} of {bad.size} ({100 * np.mean(bad <= limit):.1f} %). "
            f"Gap: largest flat/planar {fit.max():.4f}, smallest sloped {bad.min():.4f}; "
            f"second largest flat/planar {np.sort(fit)[-2]:.4f}. Counted as random_scenario "
            f"labels them (the planar yards as sloped): {int(np.sum(planar <= limit))} more "
            f"misses of {bad.size + planar.size}, every one a floor the 1-DoF model fits "
            "(its theta error is a flat floor's: last column).",
        ]
    solved = np.array(
        [r["floor_misfit"] for r in ok if r["class"] != "sloped" and r["one_dof"]["rms"] <= 5.0]
    )
    if solved.size:
        out += [
            "",
            f"Flat or planar captures whose 1-DoF theta is right (RMS <= 5 mrad, {solved.size} of "
            f"{fit.size}): largest misfit {solved.max():.4f}, "
            f"{limit / solved.max():.1f}x below the limit.",
        ]
    alarms = sorted((r for r in ok if r["floor_misfit"] > limit), key=lambda r: r["seed"])
    wrong = [r for r in alarms if r["class"] != "sloped"]
    if wrong:
        out += ["", "False alarms:", ""]
        out += [
            f"* seed {r['seed']} ({r['floor']}): {r['label']}: misfit {r['floor_misfit']:.4f}, "
            f"1-DoF theta RMS {r['one_dof']['rms']:.1f} mrad, median |error| "
            f"{r['one_dof']['median']:.2f} mrad"
            for r in wrong
        ]
    autos = [r for r in alarms if "auto" in r]
    if autos:
        out += [
            "",
            '`refine.model = "auto"` where the limit is exceeded (theta error against the '
            "floor-relative truth, mrad; median over the captures of each class):",
            "",
            "| class | captures | slope-heading used | 1-DoF median / RMS | auto median / RMS "
            "| auto worse (RMS) | seconds 1-DoF / auto |",
            "|---|---|---|---|---|---|---|",
        ]
        for cls in ("flat", "planar", "sloped"):
            sub = [r for r in autos if r["class"] == cls]
            if not sub:
                continue

            def med(key, field, sub=sub):
                return float(np.median([r[key][field] for r in sub]))

            used = sum(r["auto_model"] == "slope-heading" for r in sub)
            worse = sum(r["auto"]["rms"] > r["one_dof"]["rms"] * 1.05 for r in sub)
            out.append(
                f"| {cls} | {len(sub)} | {used} | {med('one_dof', 'median'):.2f} / "
                f"{med('one_dof', 'rms'):.2f} | {med('auto', 'median'):.2f} / "
                f"{med('auto', 'rms'):.2f} | {worse} | "
                f"{np.median([r['refine_s'] for r in sub]):.1f} / "
                f"{np.median([r['auto_s'] for r in sub]):.1f} |"
            )
        worse = [r for r in autos if r["auto"]["rms"] > r["one_dof"]["rms"] * 1.05]
        if worse:
            out += ["", "Where auto's theta is worse (RMS, mrad):", ""]
            out += [
                f"* seed {r['seed']} ({r['floor']}): {r['label']}: RMS {r['one_dof']['rms']:.1f} "
                f"-> {r['auto']['rms']:.1f}, median |error| {r['one_dof']['median']:.2f} -> "
                f"{r['auto']['median']:.2f}"
                for r in worse
            ]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    from vilma_opt.config import load_config

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--captures", type=int, default=80, help="seeds (each flat and sloped)")
    parser.add_argument("--seed", type=int, default=0, help="first scenario seed")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--auto", action="store_true", help="also refine.model = auto on alarms")
    parser.add_argument("--summary", type=Path, help="only summarise these rows (a .json)")
    parser.add_argument("--out", type=Path, default=RESULTS / "model_fit")
    args = parser.parse_args(argv)
    limit = load_config(None, []).refine.floor_misfit_max
    if args.summary:
        rows = json.loads(args.summary.read_text())
    else:
        cases = [
            (s, f) for s in range(args.seed, args.seed + args.captures) for f in ("flat", "sloped")
        ]
        rows = []
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(run_case, s, f, auto=args.auto) for s, f in cases]
            for i, fut in enumerate(futures):
                row = fut.result()
                rows.append(row)
                print(
                    f"[{i + 1}/{len(cases)}] {row['seed']} {row['floor']}: "
                    f"{row.get('floor_misfit', row.get('refused', 'crash'))}",
                    flush=True,
                )
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=float) + "\n")
    text = summarize(rows, limit)
    args.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
