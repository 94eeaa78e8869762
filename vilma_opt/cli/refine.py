"""``vilma-opt refine CAPTURE --out DIR``: theta from the scan data, refined by optimisation, to a cloud."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ..config import Override, RefineModel
from .common import (
    ConfigOpt,
    SetOpt,
    VerboseOpt,
    default_out,
    guarded,
    out_option,
    phase_progress,
    print_summary,
    resolve_config,
    warn,
)
from .calibrate import calibration_rows, calibration_warnings
from .usage import choice_parser, choices_metavar


@guarded(kernels=True)
def refine_command(
    capture: Annotated[
        Path,
        typer.Argument(metavar="CAPTURE", help="Capture: .e57, .npz, ROS1 .bag or a ROS2 bag."),
    ],
    out: out_option("refine", "the capture's file name without its suffix") = None,
    initial: Annotated[
        Optional[Path],
        typer.Option(
            "--initial",
            metavar="THETA.csv",
            help="Start from this theta CSV (checked against the floor lines, and "
            "restarted where it loses them) instead of the start found from the data.",
        ),
    ] = None,
    model: Annotated[
        Optional[RefineModel],
        typer.Option(
            "--model",
            metavar=choices_metavar(RefineModel),
            parser=choice_parser(RefineModel, "model"),
            help="theta (the paper's flat floor, straight line), slope-heading (theta plus the floor's "
            "pitch and roll, heading, drift and elevation; the [slope] section) or auto (slope-heading "
            "where the flat floor does not fit). Default: refine.model.",
        ),
    ] = None,
    calibrate: Annotated[
        bool,
        typer.Option(
            "--calibrate",
            help="First measure R0, R1 and the scanner's mount from the capture (as vilma-opt "
            "calibrate does) and refine with them; config.toml then holds the calibrated device "
            "and report.json its calibration section.",
        ),
    ] = False,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Recover theta(t) by a robust, monotone CasADi optimisation and write the 3D cloud.

    The start needs no guess of theta (the floor as a line of the scan plane, rests from
    repeating profiles, the branch and turn count resolved globally; the paper's estimates are
    candidates). Writes theta.csv (t,theta per profile), theta_paper.csv (the paper's estimate),
    theta_sigma.csv, trajectory.tum, cloud.laz/.ply (per output.cloud_formats), report.json,
    refine.png (speed and theta sigma along the capture, weak stretches shaded) and config.toml
    into OUT; nothing is published unless every stage succeeds. With --model slope-heading also
    slope_states.csv (pitch, roll, heading, lateral, elevation along the distance rolled, with
    their sigmas) and slope.png (the states with two-sigma bands, what each source contributed),
    and trajectory.tum holds the full 6-DoF poses.
    """
    from ..io import read_theta
    from ..run import refine_file

    chosen = [Override(f"refine.model={model.value!r}", f"--model {model.value}")] if model else []
    cfg = resolve_config(config, [*(set_ or []), *chosen])
    out = default_out(out, "refine", capture)
    start = read_theta(initial) if initial else None
    with phase_progress() as update:
        report = refine_file(
            capture,
            out,
            cfg,
            initial=start,
            progress=update,
            plots=True,
            inputs={"--initial": initial, "--config": config},
            calibrate=calibrate,
        )
    cap, ref, est, st = (
        report["capture"],
        report["refine"],
        report["initial_estimate"],
        report["start"],
    )
    ambiguous = st.get("ambiguous", [])
    print_summary(
        f"refine {capture} -> {out}",
        [
            (
                "profiles",
                f"{cap['profiles']:,} ({cap['duration_s']:.1f} s, {cap['beams']:,} beams)",
            ),
            ("turns", f"{ref['turns']:.2f}"),
            *_model_rows(ref, report.get("slope_heading")),
            ("profiles without floor", f"{ref['profiles_without_floor']:,}"),
            ("down-weighted observations", f"{ref['downweighted_observations']:,}"),
            (
                "start",
                f"{st.get('method', '?')} ({st['phase']})"
                + (
                    "; recovered "
                    + ", ".join(
                        f"{r['lost_s']:.2f} s"
                        for r in st.get("recovery", [])
                        if r.get("kind") == "lost floor lines" and r.get("kept")
                    )
                    if any(
                        r.get("kept") and r.get("kind") == "lost floor lines"
                        for r in st.get("recovery", [])
                    )
                    else ""
                ),
            ),
            (
                "ambiguous stretches",
                "none"
                if not ambiguous
                else "; ".join(
                    f"{a['t_s'][0]:.1f}-{a['t_s'][1]:.1f} s {a['kind']} (+-{a['spread_mrad']:.0f} mrad)"
                    for a in ambiguous[:4]
                )
                + (f" and {len(ambiguous) - 4} more" if len(ambiguous) > 4 else ""),
            ),
            (
                "paper estimate",
                f"patched {est['patched_profiles']:,} profiles"
                if "error" not in est
                else f"failed: {est['error']}",
            ),
            *_slope_rows(report.get("slope_heading")),
            *_fit_rows(report.get("model_fit")),
            *(calibration_rows(report["calibration"]) if "calibration" in report else []),
            ("cloud points", f"{report['cloud']['points']:,}"),
            ("time", ", ".join(f"{k} {v:.2f} s" for k, v in report["seconds"].items())),
        ],
    )
    warn_model_fit(report)
    for line in calibration_warnings(report.get("calibration", {})):
        warn(line)


def warn_model_fit(report: dict) -> None:
    """The warning of report.json's model_fit (the 1-DoF result on a floor it does not fit)."""
    if "warning" in report.get("model_fit", {}):
        warn(report["model_fit"]["warning"])


def _fit_rows(fit: dict | None) -> list[tuple[str, str]]:
    """The model used, and whether the 1-DoF model fits the floor."""
    if not fit:
        return []
    misfit, limit = fit["floor_misfit"], fit["floor_misfit_max"]
    verdict = "fits" if fit["one_dof_fits"] else "does not fit"
    return [
        (
            "model",
            f"{fit['model']}"
            + (f" (refine.model = {fit['requested']})" if fit["requested"] != fit["model"] else "")
            + f"; flat floor {verdict} (misfit {misfit:.3g}, limit {limit:g})",
        )
    ]


def _sigma(sigma: dict) -> str:
    return f"{1e3 * sigma['median']:.2f} / {1e3 * sigma['p95']:.2f} mrad"


def _model_rows(ref: dict, sh: dict | None) -> list[tuple[str, str]]:
    """The model whose theta was written, with its solver, cost and theta sigma; under the
    slope-heading model also the 1-DoF solve it started from, labelled as such."""
    one_dof_solver = f"{ref['solver']}: {ref['status']}, {ref['iterations']} iterations"
    one_dof_cost = f"{ref['cost_terms']['data']:.1f} + {ref['cost_terms']['jerk']:.1f}"
    one_dof = [
        ("solver", one_dof_solver),
        ("cost (data + jerk)", one_dof_cost),
        ("theta sigma (median / p95)", _sigma(ref["theta_sigma_rad"])),
    ]
    if not sh:
        return [("model", "theta (1-DoF: flat floor, straight line)"), *one_dof]
    if "rejected" in sh:
        return [
            ("model", f"theta (1-DoF); slope-heading rejected: {sh['rejected']}"),
            *one_dof,
        ]
    costs = sh.get("cost_by_source", {})
    return [
        ("model", "slope-heading (theta, pitch, roll, heading, lateral, elevation)"),
        ("solver", f"slope-heading: {sh['status']}, {sh['iterations']} iterations"),
        ("cost (by source)", " + ".join(f"{k} {v:.1f}" for k, v in costs.items())),
        ("theta sigma (median / p95)", _sigma(sh["theta_sigma_rad"])),
        (
            "1-DoF start (its theta)",
            f"{one_dof_solver}; cost {one_dof_cost}; theta sigma {_sigma(ref['theta_sigma_rad'])}",
        ),
    ]


def _slope_rows(sh: dict | None) -> list[tuple[str, str]]:
    """The slope-heading model's states (``--model slope-heading``)."""
    if not sh or "rejected" in sh:
        return []
    st = sh["states"]

    def rng(name: str, scale: float, unit: str) -> str:
        v = st[name]
        return (
            f"{scale * v['min']:.1f} .. {scale * v['max']:.1f} {unit} "
            f"(sigma {scale * v['sigma_median']:.2f})"
        )

    return [
        ("horizontal levels", ", ".join(f"{h:.3f} m" for h in sh["ceiling_levels_m"]) or "none"),
        ("pitch / roll", f"{rng('pitch', 1e3, 'mrad')} / {rng('roll', 1e3, 'mrad')}"),
        ("heading / lateral", f"{rng('heading', 1e3, 'mrad')} / {rng('lateral', 1e2, 'cm')}"),
        ("elevation", rng("elevation", 1e2, "cm")),
        *[
            (f"without {src}", _growth(v))
            for src, v in sh.get("contributions_sigma_growth_without_source", {}).items()
        ],
    ]


def _growth(factors: dict) -> str:
    """'heading x4.7, lateral x2.3': the states whose sigma grows most without a source."""
    named = [(k, v) for k, v in factors.items() if k != "theta"]
    top = sorted(named, key=lambda kv: -kv[1] if kv[1] == kv[1] else 0.0)[:2]
    return "sigma " + ", ".join(f"{k} x{v:.1f}" if v < 1e3 else f"{k} unobserved" for k, v in top)
