"""``vilma-opt refine CAPTURE --out DIR``: the paper's estimate, refined by optimisation, to a cloud."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import (
    ConfigOpt,
    OutOpt,
    SetOpt,
    VerboseOpt,
    guarded,
    print_summary,
    progress,
    resolve_config,
)


@guarded
def refine_command(
    capture: Annotated[Path, typer.Argument(help="Capture: .e57, .npz, ROS1 .bag or a ROS2 bag.")],
    out: OutOpt = Path("refine-out"),
    initial: Annotated[
        Optional[Path], typer.Option("--initial", help="Start from this theta CSV instead of the paper's estimate.")
    ] = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Recover theta(t) by a robust, monotone CasADi optimisation and write the 3D cloud.

    Writes theta.csv (t,theta per profile), theta_paper.csv (the paper's estimate),
    theta_sigma.csv, trajectory.tum, cloud.laz/.ply (per output.cloud_formats), report.json and
    config.toml into OUT; nothing is published unless every stage succeeds.
    """
    from ..io import read_capture, read_theta
    from ..io.atomic import StagedOutputDir
    from ..pipeline import run_refine, write_refine_outputs

    cfg = resolve_config(config, set_)
    with StagedOutputDir(out) as stage, progress("refine") as update:
        t0 = time.perf_counter()
        cap = read_capture(capture, cfg)
        read_s = time.perf_counter() - t0
        start = read_theta(initial) if initial else None
        run = run_refine(cap, cfg, initial=start, progress=lambda name, d, t: update(d, t))
        run.seconds["read"] = read_s
        written = write_refine_outputs(run, stage, cfg)
    report = run.refined.report()
    est = run.estimate.diagnostics()
    print_summary(
        f"refine {capture} -> {out}",
        [
            ("profiles", f"{cap.n_profiles:,} ({cap.duration_s:.1f} s, {cap.n_beams:,} beams)"),
            ("turns", f"{report['turns']:.2f}"),
            ("solver", f"{report['solver']}: {report['status']}, {report['iterations']} iterations"),
            ("cost (data + jerk)", f"{report['cost_terms']['data']:.1f} + {report['cost_terms']['jerk']:.1f}"),
            ("profiles without floor", f"{report['profiles_without_floor']:,}"),
            ("down-weighted observations", f"{report['downweighted_observations']:,}"),
            ("theta sigma (median / p95)",
             f"{1e3 * report['theta_sigma_rad']['median']:.2f} / {1e3 * report['theta_sigma_rad']['p95']:.2f} mrad"),
            ("paper estimate: patched", f"{est['patched_profiles']:,} profiles"),
            ("cloud points", f"{len(run.cloud):,}"),
            ("time", ", ".join(f"{k} {v:.2f} s" for k, v in {**run.seconds, **written}.items())),
        ],
    )
