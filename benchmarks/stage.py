"""One pipeline stage in a process of its own, for the cost suite (``benchmarks/cost.py``).

    python -m benchmarks.stage STAGE WORKDIR [--duration S --beams B --seed N]

Loads the stage's input from WORKDIR (written by the stage before it; loading is not timed),
runs the stage, saves its output for the next one and writes WORKDIR/STAGE.json: the stage's
wall seconds, the process's resident memory before the stage (imports plus input) and its peak
(``ru_maxrss``) by the end. Stages, in pipeline order:

``simulate`` (not a pipeline stage: makes the capture, the TLS survey and the truth), ``read``
(the native capture file), ``estimate`` (the paper's theta), ``refine``, ``reconstruct``
(per point), ``filter`` (Sec. 3.3), ``write`` (LAZ and PLY cloud, theta, trajectory) and
``compare`` (against the TLS survey: registration, distances, M3C2, pillars, drift).
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

from benchmarks.scenes import long_hallway_toml, steady_pushes

CLOUD_FIELDS = ("points_xyz", "t_s", "intensity", "profile_index", "beam_index")


def _rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def _config(work: Path):
    from vilma_opt.config import load_config

    return load_config(work / "config.toml")


def _save_cloud(path: Path, cloud) -> None:
    np.savez(path, **{k: getattr(cloud, k) for k in CLOUD_FIELDS})


def _load_cloud(path: Path):
    from vilma_opt.model import Cloud

    with np.load(path) as data:
        return Cloud(**{k: data[k] for k in CLOUD_FIELDS})


def _save_theta(path: Path, theta) -> None:
    np.savez(path, t_s=theta.t_s, theta_rad=theta.theta_rad)


def _load_theta(path: Path):
    from vilma_opt.model import ThetaSeries

    with np.load(path) as data:
        return ThetaSeries(t_s=data["t_s"], theta_rad=data["theta_rad"])


def simulate_inputs(work: Path, args: argparse.Namespace):
    from vilma_opt.config import config_to_toml, load_config

    scene = long_hallway_toml(work / "scene.toml", max(60.0, args.duration))
    overrides = [
        f"simulate.scene={str(scene)!r}",
        f"simulate.duration_s={args.duration}",
        f"simulate.seed={args.seed}",
        f"device.beams_per_profile={args.beams}",
        *steady_pushes(args.duration, every_s=12.0, impulse_N_s=14.0),
    ]
    cfg = load_config(None, overrides)
    (work / "config.toml").write_text(config_to_toml(cfg))

    def run():
        from vilma_opt.io import write_capture
        from vilma_opt.simulate import simulate

        sim = simulate(cfg.simulate, cfg.device)
        write_capture(work / "capture.npz", sim.capture)
        _save_cloud(work / "tls.npz", sim.tls_reference)
        _save_theta(work / "truth_floor.npz", sim.theta_floor_truth)
        return {
            "profiles": sim.capture.n_profiles,
            "beams": sim.capture.n_beams,
            "valid_points": sim.capture.n_valid,
            "tls_points": len(sim.tls_reference),
            "rolled_m": sim.distance_rolled_m,
            "simulate_stages_s": dict(sim.timing_s),
        }

    return None, run


def read_inputs(work: Path, args):
    from vilma_opt.io import read_capture

    return None, lambda: {"points": read_capture(work / "capture.npz").n_valid}


def estimate_inputs(work: Path, args):
    from vilma_opt.estimate import estimate_theta
    from vilma_opt.io import read_capture

    cfg, capture = _config(work), read_capture(work / "capture.npz")

    def run():
        est = estimate_theta(capture, cfg.device, cfg.estimate)
        _save_theta(work / "theta_paper.npz", est.theta)
        return {"patched_fraction": float(est.patched.mean())}

    return capture, run


def refine_inputs(work: Path, args):
    from vilma_opt.config import InitialPhase
    from vilma_opt.io import read_capture
    from vilma_opt.refine import refine_theta

    cfg, capture = _config(work), read_capture(work / "capture.npz")
    paper = _load_theta(work / "theta_paper.npz")

    def run():
        upright = cfg.estimate.initial_phase is InitialPhase.ZERO
        res = refine_theta(capture, paper, cfg.device, cfg.refine, start_upright=upright)
        _save_theta(work / "theta.npz", res.theta)
        truth = _load_theta(work / "truth_floor.npz")
        e = res.theta.theta_rad - truth.interpolate(res.theta.t_s)
        return {
            "status": res.solution.status,
            "windows": res.windows,
            "seconds_inside": res.seconds,
            "theta_rms_mrad": 1e3 * float(np.sqrt(np.mean(e**2))),
        }

    return capture, run


def reconstruct_inputs(work: Path, args):
    from vilma_opt.config import ReconstructMode
    from vilma_opt.io import read_capture
    from vilma_opt.reconstruct import reconstruct

    cfg, capture = _config(work), read_capture(work / "capture.npz")
    theta = _load_theta(work / "theta.npz")

    def run():
        cloud = reconstruct(
            capture,
            theta,
            cfg.device,
            ReconstructMode.PER_POINT,
            chunk_profiles=cfg.reconstruct.chunk_profiles,
        )
        return {"points": len(cloud), "_save": lambda: _save_cloud(work / "cloud.npz", cloud)}

    return capture, run


def filter_inputs(work: Path, args):
    from vilma_opt.filtering import filter_cloud

    cfg, cloud = _config(work), _load_cloud(work / "cloud.npz")
    theta = _load_theta(work / "theta.npz")

    def run():
        filtered = filter_cloud(cloud, theta, cfg.filter)
        return {
            "kept_fraction": filtered.kept_fraction,
            "_save": lambda: _save_cloud(work / "filtered.npz", filtered.cloud),
        }

    return cloud, run


def write_inputs(work: Path, args):
    from vilma_opt.io import write_cloud, write_theta, write_trajectory
    from vilma_opt.reconstruct import trajectory_from_theta

    cfg, cloud = _config(work), _load_cloud(work / "filtered.npz")
    theta = _load_theta(work / "theta.npz")
    out = work / "out"
    out.mkdir(exist_ok=True)

    def run():
        write_theta(out / "theta.csv", theta)
        write_trajectory(out / "trajectory.tum", trajectory_from_theta(theta, cfg.device))
        for fmt in cfg.output.cloud_formats:
            write_cloud(out / f"cloud.{fmt.value}", cloud, cfg.output)
        return {"bytes": sum(p.stat().st_size for p in out.iterdir())}

    return cloud, run


def compare_inputs(work: Path, args):
    from vilma_opt.compare import compare_clouds

    cfg, cloud = _config(work), _load_cloud(work / "filtered.npz")
    reference = _load_cloud(work / "tls.npz")

    def run():
        c = compare_clouds(cloud, reference, cfg.compare)
        return {
            "inside_s": c.timing_s,
            "reference_points": len(reference),
            "c2c_overlap_median_mm": 1e3 * c.distances.overlap.median_m,
        }

    return cloud, run


STAGES = {
    "simulate": simulate_inputs,
    "read": read_inputs,
    "estimate": estimate_inputs,
    "refine": refine_inputs,
    "reconstruct": reconstruct_inputs,
    "filter": filter_inputs,
    "write": write_inputs,
    "compare": compare_inputs,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage", choices=list(STAGES))
    parser.add_argument("work", type=Path)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--beams", type=int, default=134)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    _keep, run = STAGES[args.stage](args.work, args)
    before = _rss_gb()
    start = time.perf_counter()
    facts = run()
    seconds = time.perf_counter() - start
    peak = _rss_gb()
    save = facts.pop("_save", None)
    if save is not None:
        save()  # the next stage's input, not part of this stage's cost
    record = {
        "stage": args.stage,
        "seconds": seconds,
        "rss_before_gb": before,
        "peak_rss_gb": peak,
        **facts,
    }
    (args.work / f"{args.stage}.json").write_text(json.dumps(record, indent=1, default=str))


if __name__ == "__main__":
    main()
