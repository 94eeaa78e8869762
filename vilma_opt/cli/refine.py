"""``vilma-opt refine CAPTURE --out DIR``: the paper's estimate, refined by optimisation, to a cloud."""

from __future__ import annotations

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
    theta_sigma.csv, trajectory.tum, cloud.laz/.ply (per output.cloud_formats), report.json,
    refine.png (speed and theta sigma along the capture, weak stretches shaded) and config.toml
    into OUT; nothing is published unless every stage succeeds.
    """
    from ..io import read_theta
    from ..pipeline import refine_file

    cfg = resolve_config(config, set_)
    start = read_theta(initial) if initial else None
    def plots(stage, run, report) -> None:
        from ..plots import plot_refine

        plot_refine(stage.path("refine.png"), run.theta, run.estimate.theta, report)

    with progress("refine") as update:
        report = refine_file(
            capture, out, cfg, initial=start, progress=lambda name, d, t: update(d, t), extra_outputs=plots
        )
    cap, ref, est = report["capture"], report["refine"], report["initial_estimate"]
    sigma = ref["theta_sigma_rad"]
    print_summary(
        f"refine {capture} -> {out}",
        [
            ("profiles", f"{cap['profiles']:,} ({cap['duration_s']:.1f} s, {cap['beams']:,} beams)"),
            ("turns", f"{ref['turns']:.2f}"),
            ("solver", f"{ref['solver']}: {ref['status']}, {ref['iterations']} iterations"),
            ("cost (data + jerk)", f"{ref['cost_terms']['data']:.1f} + {ref['cost_terms']['jerk']:.1f}"),
            ("profiles without floor", f"{ref['profiles_without_floor']:,}"),
            ("down-weighted observations", f"{ref['downweighted_observations']:,}"),
            ("theta sigma (median / p95)", f"{1e3 * sigma['median']:.2f} / {1e3 * sigma['p95']:.2f} mrad"),
            ("paper estimate: patched", f"{est['patched_profiles']:,} profiles"),
            ("cloud points", f"{report['cloud']['points']:,}"),
            ("time", ", ".join(f"{k} {v:.2f} s" for k, v in report["seconds"].items())),
        ],
    )
