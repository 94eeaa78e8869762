"""Cost suite: time and peak memory of every pipeline stage as captures grow, and the refine
solver alone against the peers from 10^3 to 3*10^5 profiles.

**Stages.** Each length is simulated in the stretched hallway (``benchmarks/scenes.py``, a push
every 12 s, 8 TLS stations) and then every stage runs in a child process of its own
(``benchmarks/stage.py``), so its peak resident memory is its own. What is scaled: a 1 h capture
at the Faro's 8534 beams would hold 2.9 G returns (70 GB as a capture), so the series over
capture length (30 s, 10 min, 1 h) is run at 134 beams per profile (1/64 of the Faro's); the
30 s capture is also run at full resolution, and the full-resolution cost of the long captures
is their 134-beam cost times the ratio of the two 30 s runs, stage by stage.

**Solver.** Synthetic floor observations (two per profile, as the profile halves give them, on a
flat floor, 0.3 mm height noise, none where the scan plane is within 9 deg of parallel to the
floor) from an analytic pushed motion with an off-centre mass; the refine's solver
(:func:`vilma_opt.refine.api._solve_windowed`, the stage's own private entry to its solver, windows as
the stage uses them, one solve from a guess
30 mrad off) against the peers on the same number of profiles (their input: the truth plus 20
mrad white noise, with the no-floor gaps of a real capture). A method is not run at the next size
when its last time, grown at its measured rate, would exceed the cap.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
PIPELINE = ("read", "estimate", "refine", "reconstruct", "filter", "write", "compare")
FULL_BEAMS = 8534
SCALED_BEAMS = 134


@dataclass(frozen=True)
class Length:
    label: str
    duration_s: float
    beams: int


def lengths(*, quick: bool) -> list[Length]:
    if quick:
        return [
            Length("30 s", 30.0, 1067),
            Length("30 s", 30.0, SCALED_BEAMS),
            Length("2 min", 120.0, SCALED_BEAMS),
        ]
    return [
        Length("30 s", 30.0, FULL_BEAMS),
        Length("30 s", 30.0, SCALED_BEAMS),
        Length("10 min", 600.0, SCALED_BEAMS),
        Length("1 h", 3600.0, SCALED_BEAMS),
    ]


def run_stages(length: Length, work: Path, *, seed: int, log) -> dict[str, Any]:
    """Simulate one capture and run every stage on it, each in its own process."""
    work.mkdir(parents=True, exist_ok=True)
    records: dict[str, Any] = {}
    for stage in ("simulate", *PIPELINE):
        cmd = [
            sys.executable,
            "-m",
            "benchmarks.stage",
            stage,
            str(work.resolve()),
            "--duration",
            str(length.duration_s),
            "--beams",
            str(length.beams),
            "--seed",
            str(seed),
        ]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=HERE.parent)
        wall = time.perf_counter() - start
        if proc.returncode != 0:
            tail = proc.stderr.strip().splitlines()[-1:] or ["(no message)"]
            records[stage] = {"stage": stage, "error": tail[0], "process_s": wall}
            log(f"  {length.label} @{length.beams} beams: {stage} FAILED: {tail[0]}")
            if stage in ("simulate", "estimate", "refine", "reconstruct", "filter"):
                break  # the stages after it have no input
            continue
        record = json.loads((work / f"{stage}.json").read_text())
        record["process_s"] = wall
        records[stage] = record
        log(
            f"  {length.label} @{length.beams} beams: {stage} {record['seconds']:.1f} s, "
            f"peak {record['peak_rss_gb']:.2f} GB"
        )
    for name in ("capture.npz", "cloud.npz", "filtered.npz", "tls.npz"):
        (work / name).unlink(missing_ok=True)
    for sub in (work / "out").glob("*"):
        sub.unlink()
    return {
        "label": length.label,
        "duration_s": length.duration_s,
        "beams": length.beams,
        "stages": records,
    }


# ------------------------------------------------------------------------------ solver alone


def synthetic_motion(duration_s: float, seed: int):
    """An analytic pushed roll (vilma_opt/testing/analytic.py): a push every 6 s, slowing between,
    wobble 0.25."""
    from vilma_opt.testing.analytic import Motion

    rng = np.random.default_rng(seed)
    knots, t, w = [(0.0, 2.0)], 0.0, 2.0
    while t < duration_s + 6.0:
        peak = w + rng.uniform(2.0, 3.5)
        knots += [(t + 0.3, peak)]
        t += 6.0
        w = rng.uniform(1.0, 2.5)
        knots += [(t, w)]
    return Motion(knots=tuple(knots), mass_wobble=0.25)


def synthetic_problem(n_profiles: int, seed: int, device):
    """(tau, observations, guess, truth at tau, raw peer input) for ``n_profiles`` profiles."""
    from vilma_opt.model import ThetaSeries
    from vilma_opt.refine.observe import FloorObservations

    rng = np.random.default_rng(seed)
    rate = device.profile_rate_hz
    motion = synthetic_motion(n_profiles / rate, seed)
    tau = np.arange(n_profiles) / rate + 0.0044  # the zenith beam's instant in each profile
    half = 0.0022  # mean time of a half's floor beams from the zenith instant
    t_obs = np.column_stack([tau - half, tau + half]).ravel()
    th = motion.theta(t_obs)
    c = np.cos(th)
    seen = np.abs(c) > math.sin(math.radians(9.0))
    noise = rng.normal(0.0, 3e-4, t_obs.size)
    obs = FloorObservations(
        t_s=t_obs[seen],
        a_m=((noise - device.rolling_radius_m) / c)[seen],
        b_m=np.zeros(seen.sum()),
        sigma_m=np.full(seen.sum(), 3e-4),
        n_points=np.full(seen.sum(), 100, np.int64),
        profile=np.repeat(np.arange(n_profiles), 2)[seen],
        spread_m=np.full(seen.sum(), 2e-3),
    )
    truth = motion.theta(tau)
    guess = ThetaSeries(t_s=tau, theta_rad=truth + 0.03 * np.sin(2 * np.pi * tau / 2.3))
    raw = truth + rng.normal(0.0, 0.02, tau.size)
    raw[np.abs(np.cos(truth)) < 0.3] = np.nan
    return tau, obs, guess, truth, raw


def solver_methods():
    """label -> fn(tau, obs, guess, raw, device) -> theta (P,)."""
    from benchmarks.peers import PEERS
    from vilma_opt.config import RefineConfig
    from vilma_opt.refine.api import _solve_windowed

    def refine(changes):
        config = RefineConfig(**changes)
        return lambda tau, obs, guess, raw, dev: (
            _solve_windowed(tau, obs, guess, dev, config, None).theta_rad
        )

    out = {
        "refine solver: gauss-newton + piqp (default losses)": refine({}),
        "refine solver: IPOPT (jerk l1)": refine({"jerk_loss": "l1"}),
    }
    for label, peer in PEERS.items():
        out[label] = lambda tau, obs, guess, raw, dev, peer=peer: peer(tau, raw).theta_rad
    return out


def run_solver_scaling(sizes: list[int], *, cap_s: float, seed: int, log) -> list[dict[str, Any]]:
    from vilma_opt.config import DeviceConfig

    device = DeviceConfig()
    methods = solver_methods()
    history: dict[str, list[tuple[int, float]]] = {m: [] for m in methods}
    rows = []
    for n in sizes:
        tau, obs, guess, truth, raw = synthetic_problem(n, seed, device)
        for label, fn in methods.items():
            if _predicted(history[label], n) > cap_s:
                rows.append({"method": label, "profiles": n, "seconds": None, "skipped": True})
                continue
            start = time.perf_counter()
            try:
                theta = fn(tau, obs, guess, raw, device)
                status = "ok"
            except Exception as exc:  # noqa: BLE001 - a failure is a result
                theta, status = None, f"error: {type(exc).__name__}: {exc}"
            seconds = time.perf_counter() - start
            history[label].append((n, seconds))
            rms = 1e3 * float(np.sqrt(np.mean((theta - truth) ** 2))) if theta is not None else None
            rows.append(
                {
                    "method": label,
                    "profiles": n,
                    "seconds": seconds,
                    "theta_rms_mrad": rms,
                    "status": status,
                }
            )
            log(f"  solver {label} at {n:,} profiles: {seconds:.2f} s ({status})")
    return rows


def _predicted(history: list[tuple[int, float]], n: int) -> float:
    """The time at n profiles, grown from the last measurement at the rate measured so far (>= 1)."""
    if not history:
        return 0.0
    rate = max(1.0, growth_exponent([h[0] for h in history], [h[1] for h in history]) or 1.0)
    n0, s0 = history[-1]
    return s0 * (n / n0) ** rate


def growth_exponent(sizes, seconds) -> float | None:
    """Least-squares slope of log(seconds) against log(size); None with fewer than two points."""
    pts = [(a, b) for a, b in zip(sizes, seconds) if a and b and b > 0]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])
