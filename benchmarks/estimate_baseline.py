"""The paper's heuristic on the unit tests' captures: its measured error, and a guard against it
getting worse.

    python -m benchmarks.estimate_baseline [--full]          # measure, write the results
    python -m benchmarks.estimate_baseline --check [--full]  # measure, compare, exit 1 if worse

tests/test_estimate.py bounds the heuristic by what the noise model and the geometry allow (a
bound derived per profile); how close it runs to that bound is a measurement, and lives here:
RMS, 95th percentile and max of |theta - truth| (mrad) per capture, against the analytic truth
(vilma_opt/testing/analytic.py) or the simulator's floor-relative truth. ``--check`` fails when
any number is more than ``--margin`` (10 %) above the stored one (today's measured value + 10 %:
the guard the tests used to carry as their bounds). ``--full`` adds the 12 s, 2001-beam
simulated scenes of the slow test.

Writes ``benchmarks/results/estimate_baseline.json`` and ``estimate_baseline.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
SHORT = ("simulate.sensor.short_return_probability=0.002",)


def _stats_mrad(err: np.ndarray) -> dict[str, float]:
    a = np.abs(err) * 1e3
    return {
        "rms": round(float(np.sqrt(np.mean(a**2))), 2),
        "p95": round(float(np.percentile(a, 95)), 2),
        "max": round(float(a.max()), 2),
    }


def cases(full: bool):
    """(label, thunk returning theta error per profile) for each of the tests' captures."""
    from vilma_opt.config import ChannelStatistic, DeviceConfig, EstimateConfig, InitialPhase
    from vilma_opt.estimate import estimate_theta
    from vilma_opt.testing.analytic import (
        SLOPED_CAR_PARK,
        Corridor,
        Motion,
        analytic_capture,
        constant_speed,
        pushed_motion,
        small_device,
    )
    from vilma_opt.testing.simulated import simulate_scene, with_geometric_r2
    from vilma_opt.testing.theta import up_to_whole_turns


    def analytic(motion, duration, dev, cfg=None, whole_turns=False, **kw):
        def run():
            ac = analytic_capture(motion, duration, device=dev, **kw)
            est = estimate_theta(ac.capture, dev, cfg)
            err = est.theta.theta_rad - ac.truth_at(est.theta.t_s)
            if whole_turns:
                err = up_to_whole_turns(err)
            return err

        return run

    def simulated(scene, seconds, beams, matched, cfg=None, sets=()):
        def run():
            sim, device = simulate_scene(scene, seconds, beams, sets=sets)
            dev = with_geometric_r2(device) if matched else device
            est = estimate_theta(sim.capture, dev, cfg)
            return est.theta.theta_rad - sim.theta_floor_truth.interpolate(est.theta.t_s)

        return run

    dev = small_device(beams=2001)
    for name, corridor in (("hallway", Corridor()), ("sloped car park", SLOPED_CAR_PARK)):
        for seed in (0, 1, 2):
            yield (
                f"analytic pushes, {name}, seed {seed}",
                analytic(pushed_motion(), 7.5, dev, corridor=corridor, noise_m=0.001, seed=seed),
            )
    paper = DeviceConfig(beams_per_profile=1201)
    yield "analytic 1 turn/s, the paper's R2", analytic(constant_speed(1.0), 3.0, paper)
    detect = EstimateConfig(initial_phase=InitialPhase.DETECT)
    for theta0 in (1.0, 2.5, 4.0, 5.5, -0.4):
        motion = Motion(knots=((0.0, 5.0), (4.0, 4.0)), mass_wobble=0.2, theta0_rad=theta0)
        yield (
            f"analytic, DETECT start at {theta0} rad",
            analytic(motion, 4.0, small_device(beams=1201), detect, True, noise_m=0.001),
        )
    for stat in ChannelStatistic:
        for label, sets in (("", ()), (", 0.2 % short returns", SHORT)):
            yield (
                f"simulated hallway 6 s, 1201 beams, channel {stat.value}{label}",
                simulated("hallway", 6.0, 1201, True, EstimateConfig(channel_statistic=stat), sets),
            )
    for matched in (True, False):
        r2 = "matched R2" if matched else "the paper's R2"
        yield f"simulated hallway 5 s, 601 beams, {r2}", simulated("hallway", 5.0, 601, matched)
        if full:
            for scene in ("hallway", "carpark"):
                yield (
                    f"simulated {scene} 12 s, 2001 beams, {r2}",
                    simulated(scene, 12.0, 2001, matched),
                )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--full", action="store_true", help="add the slow 12 s scenes")
    parser.add_argument("--check", action="store_true", help="compare with the stored results")
    parser.add_argument("--margin", type=float, default=0.10, help="allowed relative increase")
    parser.add_argument("--out", type=Path, default=RESULTS / "estimate_baseline")
    args = parser.parse_args(argv)
    rows = {label: _stats_mrad(run()) for label, run in cases(args.full)}
    stored_path = args.out.with_suffix(".json")
    if args.check:
        stored = json.loads(stored_path.read_text())["cases"]
        worse = [
            f"{label}: {key} {row[key]} mrad > {stored[label][key]} mrad + {args.margin:.0%}"
            for label, row in rows.items()
            if label in stored
            for key in row
            if row[key] > stored[label][key] * (1 + args.margin) + 1e-9
        ]
        for line in worse:
            print(line, file=sys.stderr)
        print(f"{len(rows)} captures, {len(worse)} numbers worse than stored + {args.margin:.0%}")
        return 1 if worse else 0
    if stored_path.exists():  # keep the slow scenes' rows when re-measuring without --full
        rows = json.loads(stored_path.read_text())["cases"] | rows
    stored_path.parent.mkdir(parents=True, exist_ok=True)
    stored_path.write_text(json.dumps({"unit": "mrad", "cases": rows}, indent=1) + "\n")
    lines = [
        "# The paper's heuristic on the unit tests' captures",
        "",
        "|theta - truth| in mrad (`python -m benchmarks.estimate_baseline`; `--check` guards"
        " these numbers + 10 %). The tests bound the same captures by the noise model instead.",
        "",
        "| capture | RMS | p95 | max |",
        "|---|---|---|---|",
        *(f"| {k} | {v['rms']} | {v['p95']} | {v['max']} |" for k, v in rows.items()),
        "",
    ]
    args.out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
