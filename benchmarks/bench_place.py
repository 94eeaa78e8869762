"""Eq. 8 per point, the cloud pass's placement: the compiled pass against numpy, one run.

The capture is the analytic corridor (vilma_opt/testing/analytic.py) at the Faro's 8534 beams
and 95 Hz with 1 mm range noise, read in the cloud pass's chunks of 512 profiles through
:func:`~vilma_opt.model.usable_beams`; theta is the true motion sampled at the profile rate (as
``refine`` hands its theta to the cloud pass). Every chunk is placed by
:func:`vilma_opt.reconstruct.place` (the compiled :func:`vilma_opt._kernels.eq8_per_point`) and
by :func:`~vilma_opt.reconstruct.place_beams` with numpy's Eq. 8 (what ``place`` ran before),
interleaved ``--repeat`` times so a change of the machine's speed falls on both; the medians
are compared, and every field of the two clouds must be equal. Writes
``benchmarks/results/place.md`` and ``.json``. Run:
``python -m benchmarks.bench_place [--profiles 1061] [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from vilma_opt.config import ReconstructMode
from vilma_opt.model import Capture, ThetaSeries, usable_beams
from vilma_opt.reconstruct import Eq8Placement, place, place_beams
from vilma_opt.testing.analytic import Motion, analytic_capture, small_device

RESULTS = Path(__file__).resolve().parent / "results"
CHUNK = 512  # vilma_opt.run.cloud.CHUNK_PROFILES
FIELDS = ("points_xyz", "t_s", "intensity", "profile_index", "beam_index")
MOTION = Motion(
    knots=((0.0, 2.0), (2.0, 6.0), (4.0, 5.0), (8.0, 7.5), (12.0, 6.5)),
    mass_wobble=0.15,
)


def chunks(n_profiles: int) -> tuple[list[Capture], Eq8Placement]:
    device = small_device(beams=8534)
    ac = analytic_capture(MOTION, n_profiles / device.profile_rate_hz, device=device, noise_m=0.001)
    cap = ac.capture
    theta = ThetaSeries(cap.profile_t_s, MOTION.theta(cap.profile_t_s))
    parts = [
        usable_beams(cap.select_profiles(slice(a, min(a + CHUNK, cap.n_profiles))), device)
        for a in range(0, cap.n_profiles, CHUNK)
    ]
    return parts, Eq8Placement(theta, device, ReconstructMode.PER_POINT)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", type=int, default=1061)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=RESULTS / "place")
    args = ap.parse_args(argv)

    parts, placement = chunks(args.profiles)
    beams = sum(int(c.n_valid) for c in parts)
    place(parts[0], placement)  # compile or load the kernel outside the timing
    walls: dict[str, list[float]] = {"compiled": [], "numpy": []}
    for _ in range(args.repeat):  # interleaved
        for name in walls:
            t = time.perf_counter()
            clouds = [
                place(c, placement, first_profile=i * CHUNK)
                if name == "compiled"
                else place_beams(c, placement.place_fn(c), first_profile=i * CHUNK)
                for i, c in enumerate(parts)
            ]
            walls[name].append(time.perf_counter() - t)
            if name == "compiled":
                compiled = clouds
            else:
                identical = all(
                    np.array_equal(getattr(a, f), getattr(b, f))
                    and getattr(a, f).dtype == getattr(b, f).dtype
                    for a, b in zip(compiled, clouds, strict=True)
                    for f in FIELDS
                )
                if not identical:
                    raise SystemExit("the compiled Eq. 8 differs from numpy's")
            del clouds
        print(f"compiled {walls['compiled'][-1]:.2f} s, numpy {walls['numpy'][-1]:.2f} s")
    med = {k: statistics.median(v) for k, v in walls.items()}
    result: dict[str, Any] = {
        "profiles": args.profiles,
        "beams_placed": beams,
        "repeat": args.repeat,
        "walls_s": walls,
        "median_s": med,
        "ratio_numpy_over_compiled": med["numpy"] / med["compiled"],
        "identical": True,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_average": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d"),
    }
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(report(result))
    print(report(result))
    return 0


def report(r: dict[str, Any]) -> str:
    med = r["median_s"]
    ns = {k: v / r["beams_placed"] * 1e9 for k, v in med.items()}
    return "\n".join(
        [
            "# Eq. 8 per point: the compiled placement against numpy's",
            "",
            f"Written by `benchmarks/bench_place.py` on {r['date']}: the analytic corridor at "
            f"8534 beams, {r['profiles']} profiles in chunks of {CHUNK}, "
            f"{r['beams_placed']:,} beams placed per run, {r['repeat']} interleaved runs each. "
            f"Machine: {r['machine']}; load average at the end "
            + " / ".join(f"{x:.1f}" for x in r["load_average"])
            + ".",
            "",
            "| placement | median wall | per beam | runs |",
            "|---|---|---|---|",
            *(
                f"| {name} | {med[name]:.2f} s | {ns[name]:.0f} ns | "
                + ", ".join(f"{w:.2f}" for w in r["walls_s"][name])
                + " |"
                for name in ("compiled", "numpy")
            ),
            "",
            f"numpy / compiled: **{r['ratio_numpy_over_compiled']:.1f}x**; every field of "
            "every chunk's cloud identical (points, times, intensities, indices).",
            "",
        ]
    )


if __name__ == "__main__":
    raise SystemExit(main())
