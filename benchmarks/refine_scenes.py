"""The README's first accuracy table: the paper's heuristic and the refine on four 30 s scenes.

    python -m benchmarks.refine_scenes [--duration 30] [--seed 0]

Simulates the hallway (flat), the car park with a flat floor at 1067 and at 8534 beams and the
sloped car park (its drains, 5 cm), with the simulator's defaults (2 mm range noise, pushes, an
off-centre mass and the real-scanner imperfections: sporadic short and long returns, rim returns,
dropout bursts, mixed pixels, timing jitter), then runs the paper's estimate and ``refine_source``
(what ``vilma-opt refine`` runs before the cloud) on each. theta errors are against the
floor-relative truth. Writes ``benchmarks/results/refine_scenes.md`` and ``.json``; the README's
table quotes them (tests/test_readme_results.py checks it).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
ROWS = (  # label, scene, floor relief, beams
    ("hallway (flat)", "hallway", 0.0, 1067),
    ("car park, flat floor", "carpark", 0.0, 1067),
    ("car park, flat floor", "carpark", 0.0, 8534),
    ("car park, sloped floor (drains, 5 cm)", "carpark", 1.0, 1067),
)


def run_row(scene: str, relief: float, beams: int, duration_s: float, seed: int) -> dict:
    from vilma_opt.config import load_config
    from vilma_opt.estimate import estimate_theta
    from vilma_opt.run.theta import refine_source
    from vilma_opt.simulate import simulate

    cfg = load_config(
        None,
        [
            f"simulate.scene={scene!r}",
            f"simulate.floor_relief_scale={relief}",
            f"simulate.duration_s={duration_s}",
            f"simulate.seed={seed}",
            f"device.beams_per_profile={beams}",
            "simulate.tls.stations=1",  # the survey is not used here
            "simulate.tls.angular_step_deg=5.0",
        ],
    )
    sim = simulate(cfg.simulate, cfg.device)
    t0 = time.perf_counter()
    paper = estimate_theta(sim.capture, cfg.device, cfg.estimate)
    paper_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run = refine_source(sim.capture, cfg)
    refine_s = time.perf_counter() - t0
    out = {"profiles": int(sim.capture.n_profiles), "paper_s": paper_s, "refine_s": refine_s}
    for name, series in (("paper", paper.theta), ("refine", run.theta)):
        e = series.theta_rad - sim.theta_floor_truth.interpolate(series.t_s)
        out[name] = {
            "rms_mrad": 1e3 * float(np.sqrt(np.mean(e**2))),
            "p95_mrad": 1e3 * float(np.percentile(np.abs(e), 95)),
            "max_mrad": 1e3 * float(np.max(np.abs(e))),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rows = []
    for label, scene, relief, beams in ROWS:
        print(f"{label}, {beams} beams ...", flush=True)
        r = run_row(scene, relief, beams, args.duration, args.seed)
        rows.append({"label": label, "scene": scene, "floor_relief_scale": relief, "beams": beams} | r)
    load = os.getloadavg()[0]
    md = [
        "# Refine on four scenes: the README's first accuracy table",
        "",
        f"`python -m benchmarks.refine_scenes` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
        f"{args.duration:g} s captures, `simulate.seed` {args.seed}, the simulator's defaults (2 mm "
        "range noise, pushes, an off-centre mass, the real-scanner imperfections on); theta against "
        "the floor-relative truth; refine seconds are `refine_source` (floor scan + solve) on 2 cores "
        f"(1-min load average at the end {load:.1f}: other work slows them).",
        "",
        "| scene | beams | paper's heuristic RMS / p95 | refine RMS / p95 | refine stage |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        p, q = r["paper"], r["refine"]
        md.append(
            f"| {r['label']} | {r['beams']} | {p['rms_mrad']:.0f} / {p['p95_mrad']:.0f} mrad | "
            f"{q['rms_mrad']:.2f} / {q['p95_mrad']:.2f} mrad | {r['refine_s']:.1f} s |"
        )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "refine_scenes.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    payload = {"duration_s": args.duration, "seed": args.seed, "rows": rows}
    (RESULTS / "refine_scenes.json").write_text(json.dumps(payload, indent=1) + "\n", encoding="utf-8")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
