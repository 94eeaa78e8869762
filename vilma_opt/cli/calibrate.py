"""``vilma-opt calibrate CAPTURE --out DIR``: R0, R1 and the scanner's mount from the capture."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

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


@guarded(kernels=True)
def calibrate_command(
    capture: Annotated[
        Path,
        typer.Argument(metavar="CAPTURE", help="Capture: .e57, .npz, ROS1 .bag or a ROS2 bag."),
    ],
    out: out_option("calibrate", "the capture's file name without its suffix") = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    verbose: VerboseOpt = False,
) -> None:
    """Measure the device from the capture: the rolling radius R0, the scanner's floor
    distance R1 and its mount (the zenith offset, the scan plane's tilt), jointly with theta.

    R0 and R1 come from the floor's distance at theta ~ 0 (2 R0 - R1) and ~ pi (R1), the mount
    from the floor line's slope, with theta re-refined each round; the distance rolled per turn
    (sweep-to-sweep registration) is a second, independent R0. Writes device.toml (your
    configuration with its [device] calibrated: use it as --config), theta.csv (theta under the
    calibrated device), calibration.json (each parameter's value, sigma and what carried it, or
    why it was not estimated) and calibration.png. A capture that cannot calibrate a parameter
    (under calibrate.min_turns turns, the floor not seen upright and upside down, a wheel that
    never turns) keeps its configured value and says why.
    """
    from ..run.calibrate import calibrate_file

    cfg = resolve_config(config, set_)
    out = default_out(out, "calibrate", capture)
    with phase_progress() as update:
        report = calibrate_file(capture, out, cfg, progress=update, inputs={"--config": config})
    print_summary(f"calibrate {capture} -> {out}", calibration_rows(report))
    for line in calibration_warnings(report):
        warn(line)


def calibration_rows(report: dict[str, Any]) -> list[tuple[str, str]]:
    """Summary rows of a calibration report (``calibration.json`` or report.json's section)."""
    rows: list[tuple[str, str]] = []
    if report.get("refused"):
        return [("calibrated", f"no: {report['refused']}")]
    params = report.get("parameters", {})
    for name, label, unit, fmt in (
        ("R0_mm", "R0", "mm", ".3f"),
        ("R1_mm", "R1", "mm", ".3f"),
        ("zenith_offset_deg", "zenith offset", "deg", ".4f"),
        ("scan_plane_tilt_deg", "scan plane tilt", "deg", ".4f"),
    ):
        e = params.get(name)
        if e is None:
            continue
        if e["estimated"]:
            rows.append(
                (
                    label,
                    f"{e['value']:{fmt}} +- {e['sigma']:{fmt}} {unit} "
                    f"(configured {e['nominal']:{fmt}}, change {e['change']:+{fmt}})",
                )
            )
        else:
            rows.append((label, f"{e['nominal']:{fmt}} {unit}, kept: {e.get('not_estimated')}"))
    turns = report.get("turn_registration")
    if turns is not None:
        if turns.get("observable"):
            extra = ""
            if "minus_floor_R0_mm" in turns:
                extra = (
                    f", {turns['minus_floor_R0_mm']:+.3f} mm from the floor's "
                    f"({turns['difference_sigmas']:+.1f} sigma)"
                )
            rows.append(
                ("R0 by turns", f"{turns['R0_mm']:.3f} +- {turns['sigma_mm']:.3f} mm{extra}")
            )
        else:
            rows.append(("R0 by turns", f"not measured: {turns.get('reason')}"))
    rounds = report.get("rounds", [])
    rows.append(("rounds", f"{len(rounds)} ({report.get('seconds', 0.0):.1f} s)"))
    return rows


def calibration_warnings(report: dict[str, Any]) -> list[str]:
    """What the user must know: a calibration not done, parameters kept, two R0s that disagree."""
    if not report:
        return []
    if report.get("refused"):
        return [f"not calibrated ({report['refused']}): the configured device was used"]
    out = []
    for name, e in report.get("parameters", {}).items():
        if name != "floor_cross_slope" and isinstance(e, dict) and not e.get("estimated", True):
            reason = e.get("not_estimated", "")
            if "held at the configured value" not in reason:
                out.append(f"{name} not calibrated ({reason}): the configured value was kept")
    turns = report.get("turn_registration") or {}
    if turns.get("agree") is False:
        out.append(
            f"R0 by the distance rolled per turn is {turns['minus_floor_R0_mm']:+.3f} mm from "
            f"the floor's ({turns['difference_sigmas']:+.1f} sigma): the wheel slips or the "
            "floor is soft, and lengths along the track follow the rolled distance"
        )
    return out
