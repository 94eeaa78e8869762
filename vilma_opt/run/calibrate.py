"""Self-calibration as library calls: rounds of refine and floor fit until the device and theta
agree (:func:`calibrate_source`), the calibrated configuration (:func:`calibrated_config`) and
``vilma-opt calibrate``'s folder (:func:`calibrate_file`).

Each round refines theta with the current device (:func:`~vilma_opt.run.theta.refine_source`)
and fits the device to the floor under that theta (:func:`~vilma_opt.calibrate.floor.fit_floor`,
which corrects theta window by window as it fits); the next round refines theta again with the
new device, starting from the last theta. Both steps lower one cost (the floor's heights), so
the rounds converge; they stop once no parameter moves more than ``calibrate.tolerance_sigmas``
of its sigma from the device the round started with (on simulated captures 2 to 8 rounds: the
fit corrects theta itself, but a refine under a wrong device absorbs part of the error in theta,
so each round leaves about 0.2 to 0.5 of the last one's step).
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..calibrate.floor import (
    PARAMS,
    FloorFit,
    FloorFitOptions,
    collect_floor_points,
    fit_floor,
    heights,
    nominal_values,
)
from ..config import DeviceConfig, RefineModel, VilmaConfig
from ..errors import InputFileError
from ..model import Capture, CaptureSource, MemorySource, ThetaSeries, as_source
from .cloud import scratch_dir
from .folder import Inputs
from .theta import StageProgress, ThetaRun, refine_source, stage_progress


TURNS_AGREE_M = 5e-4  # the two R0s agree within 3 sigma or this


@dataclass(frozen=True, eq=False)
class Calibration:
    """The outcome of :func:`calibrate_source`."""

    nominal: DeviceConfig  # the configured device
    device: DeviceConfig  # calibrated (the nominal values where a parameter was not estimated)
    fit: FloorFit | None  # the last round's floor fit (None: refused before any fit)
    run: ThetaRun  # theta refined with ``device`` (refused: the last round's, 1-DoF model)
    rounds: list[dict[str, Any]] = field(default_factory=list)
    refused: str | None = None  # nothing was calibrated: why
    turns: Any = None  # vilma_opt.calibrate.turns.TurnRadius, when measured
    seconds: float = 0.0
    residuals: dict[str, np.ndarray] = field(default_factory=dict)  # by theta's phase: phase_rad,
    # nominal_mm and calibrated_mm, the floor's median height under each device (the picture)

    @property
    def changed(self) -> bool:
        return self.refused is None and self.fit is not None and bool(self.fit.estimated[:4].any())

    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = {"calibrated": self.changed}
        if self.refused:
            out["refused"] = self.refused
        if self.fit is not None:
            out["parameters"] = self.fit.report()
        out["device"] = _device_keys(self.device)
        out["nominal_device"] = _device_keys(self.nominal)
        out["rounds"] = self.rounds
        if self.turns is not None:
            out["turn_registration"] = _turns_report(self.turns, self.fit)
        out["seconds"] = self.seconds
        return out


def _device_keys(device: DeviceConfig) -> dict[str, float]:
    return {
        "distance_per_turn_m": device.distance_per_turn_m,
        "rolling_radius_m": device.rolling_radius_m,
        "ptf_floor_distance_m": device.ptf_floor_distance_m,
        "upright_down_channel_distance_m": device.upright_down_channel_distance_m,
        "zenith_offset_deg": device.zenith_offset_deg,
        "scan_plane_tilt_deg": device.scan_plane_tilt_deg,
    }


def _turns_report(turns: Any, fit: FloorFit | None) -> dict[str, Any]:
    out: dict[str, Any] = {"observable": bool(turns.observable)}
    if not turns.observable:
        out["reason"] = turns.reason
        return out
    out["R0_mm"] = turns.r0_m * 1e3
    out["sigma_mm"] = turns.sigma_m * 1e3
    out["pairs"] = int(turns.n_pairs)
    if fit is not None and fit.estimated[0]:
        diff = turns.r0_m - fit.values[0]
        both = math.hypot(turns.sigma_m, fit.sigma[0])
        out["minus_floor_R0_mm"] = diff * 1e3
        out["difference_sigmas"] = diff / both if both > 0 else math.inf
        # The registration has its own biases (up to ~0.2 mm in the simulated hallway): a
        # slipping wheel or a soft floor shows as millimetres, not tenths.
        out["agree"] = bool(abs(diff) <= max(3.0 * both, TURNS_AGREE_M))
    return out


def calibrated_device(nominal: DeviceConfig, fit: FloorFit) -> DeviceConfig:
    """``nominal`` with the fit's estimates; R2 (the paper's upright down-channel distance) moves
    with them as its geometry says, ``(2 R0 - R1) / cos(edge)``, keeping the configured value's
    own offset from that geometry (the paper's rounding)."""
    device = fit.device(nominal)
    edge = math.radians(nominal.field_of_view_deg / 2.0)
    c = abs(math.cos(edge))
    if c < 1e-6:
        return device
    before = 2 * nominal.rolling_radius_m - nominal.ptf_floor_distance_m
    after = 2 * device.rolling_radius_m - device.ptf_floor_distance_m
    r2 = nominal.upright_down_channel_distance_m + (after - before) / c
    return device.model_copy(update={"upright_down_channel_distance_m": r2})


def calibrated_config(config: VilmaConfig, calibration: Calibration) -> VilmaConfig:
    return config.model_copy(update={"device": calibration.device})


def calibrate_source(
    source: CaptureSource | Capture,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    spill_dir: Path | None = None,
    progress: StageProgress | None = None,
) -> Calibration:
    """Rounds of refine and floor fit (module docstring); the last theta is refined with the
    calibrated device. A capture that cannot calibrate the device (under
    ``calibrate.min_turns`` turns, the floor not seen at both phases, a stop for the whole
    capture) keeps the nominal values and says why (:attr:`Calibration.refused`, or per
    parameter in the fit's report)."""
    t_start = time.perf_counter()
    source = as_source(source)
    cal = config.calibrate
    options = FloorFitOptions.from_config(cal, config.refine)  # refine's noise model
    hold = tuple(p.value for p in cal.hold)
    model = config.refine.model
    if model is not RefineModel.THETA and "scan_plane_tilt" not in hold:
        hold += ("scan_plane_tilt",)  # the slope-heading model refuses a tilted scan plane
    # The rounds refine with the flat floor's model, the fit's own; the final theta with the
    # configured one.
    rounds_config = config.model_copy(
        update={"refine": config.refine.model_copy(update={"model": RefineModel.THETA})}
    )
    nominal = config.device
    device = nominal
    say = stage_progress(progress, "calibrate")
    rounds: list[dict[str, Any]] = []
    fit: FloorFit | None = None
    theta = initial
    run: ThetaRun | None = None
    first = last = None
    for k in range(cal.max_iterations):
        if say:
            say(k, cal.max_iterations)
        t0 = time.perf_counter()
        cfg = rounds_config.model_copy(update={"device": device})
        # One bar for the rounds (each a whole refine), not a bar per round and phase.
        run = refine_source(source, cfg, initial=theta, spill_dir=spill_dir)
        theta = run.theta
        turns = (theta.theta_rad[-1] - theta.theta_rad[0]) / (2 * math.pi)
        if turns < cal.min_turns:
            refused = (
                f"the wheel turned {turns:.2f} times; calibration needs "
                f"calibrate.min_turns = {cal.min_turns:g}"
            )
            return Calibration(nominal, nominal, None, run, rounds, refused,
                               seconds=time.perf_counter() - t_start)
        points = collect_floor_points(source, theta, device, options)
        if first is None:
            first = points  # the floor as the nominal device's theta places it
        last = points
        # The fit starts from the nominal values each round (the floor points were chosen with
        # the current device): its result does not depend on the path taken.
        new = fit_floor(points, device, options, hold=hold)
        new = _rebased(new, nominal)
        moved = _moved_sigmas(fit, new, nominal_values(device))
        fit = new
        device = calibrated_device(nominal, fit)
        rounds.append(
            {
                "round": k + 1,
                **{
                    name: value
                    for name, value in _device_keys(device).items()
                    if name != "upright_down_channel_distance_m"
                },
                "moved_sigmas": moved,
                "floor_points": len(points),
                "seconds": time.perf_counter() - t0,
            }
        )
        if not fit.estimated[:4].any():
            break  # nothing observable: the nominal device stays, the fit says why
        if moved is not None and moved <= cal.tolerance_sigmas:
            break
    assert run is not None and fit is not None
    misfit = run.model_fit.misfit if run.model_fit is not None else float("nan")
    limit = config.refine.floor_misfit_max
    if fit.estimated[:4].any() and misfit > limit:
        # The fit's model is the flat floor's: where even the calibrated device leaves the floor
        # unexplained, the numbers are not the device's.
        refused = (
            f"the floor is not flat: even the calibrated device leaves a floor misfit of "
            f"{misfit:.3g} > refine.floor_misfit_max = {limit:g} (calibrate on a flat floor)"
        )
        return Calibration(nominal, nominal, fit, run, rounds, refused,
                           seconds=time.perf_counter() - t_start)
    if fit.estimated[:4].any():
        # The final theta comes from the calibrated device alone (not from the rounds' last
        # theta), so `refine --config device.toml` repeats it exactly.
        run = refine_source(
            source,
            config.model_copy(update={"device": device}),
            initial=initial,
            spill_dir=spill_dir,
            progress=progress,
        )
    residuals = _phase_residuals(first, last, nominal, fit)
    if say:
        say(cal.max_iterations, cal.max_iterations)
    turns_result = None
    if cal.turn_registration:
        from ..calibrate.turns import radius_from_turns

        turns_result = radius_from_turns(
            source, run.theta, device, progress=stage_progress(progress, "turn registration")
        )
    return Calibration(
        nominal,
        device,
        fit,
        run,
        rounds,
        None,
        turns_result,
        time.perf_counter() - t_start,
        residuals,
    )


def _phase_residuals(first, last, nominal: DeviceConfig, fit: FloorFit, bins: int = 72):
    """The floor's median height (mm) in bins of theta's phase: under the nominal device and
    its theta (the first round), and under the calibrated device and its theta (the last)."""
    edges = np.linspace(0.0, 2 * math.pi, bins + 1)
    out = {"phase_rad": 0.5 * (edges[1:] + edges[:-1])}
    for name, points, values in (
        ("nominal_mm", first, nominal_values(nominal)),
        ("calibrated_mm", last, fit.values),
    ):
        med = np.full(bins, np.nan)
        if points is not None and len(points):
            phase = np.mod(points.theta_rad, 2 * math.pi)
            k = np.clip(np.searchsorted(edges, phase, side="right") - 1, 0, bins - 1)
            h = heights(values, points, points.theta_rad) * 1e3
            for b in np.unique(k):
                sel = h[k == b]
                if sel.size >= 20:
                    med[b] = np.median(sel)
        out[name] = med
    return out


def _rebased(fit: FloorFit, nominal: DeviceConfig) -> FloorFit:
    """``fit`` reported against the configured device (its ``nominal`` is the round's start)."""
    base = nominal_values(nominal)
    return replace(fit, values=np.where(fit.estimated, fit.values, base), nominal=base)


def _moved_sigmas(before: FloorFit | None, after: FloorFit, start: np.ndarray) -> float | None:
    """How far the fit landed from the device the round started with (``start``), in sigmas:
    the largest over the estimated device parameters (None in the first round)."""
    if before is None:
        return None
    both = before.estimated & after.estimated
    both[len(PARAMS) - 1] = False  # the floor's cross slope is not the device's
    if not both.any():
        return 0.0
    change = np.abs(after.values - start)[both] / after.sigma[both]
    return float(np.max(change))


def not_calibrated(calibration: Calibration) -> str:
    """Why nothing was calibrated, in one line."""
    if calibration.refused:
        return calibration.refused
    if calibration.fit is None:
        return "no floor fit"
    reasons = {r for p, r in calibration.fit.reasons.items() if p != "floor_cross_slope"}
    return "; ".join(sorted(reasons)) or "no parameter is observable on this capture"


def calibration_header(calibration: Calibration, capture: str) -> str:
    """TOML comments above a calibrated configuration: what was measured, with sigmas."""
    lines = [
        f"# vilma-opt {__version__} calibrate: the device measured from {capture}",
        "# Use this file as --config: its [device] section holds the calibrated values, the",
        "# other sections are the configuration the calibration ran with.",
    ]
    if calibration.refused:
        lines.append(f"# NOT calibrated: {calibration.refused}; [device] is the configured one.")
        return "\n".join(lines) + "\n"
    fit = calibration.fit
    assert fit is not None
    for name, entry in fit.report().items():
        if not isinstance(entry, dict) or "value" not in entry or name == "floor_cross_slope":
            continue
        if entry["estimated"]:
            carried = ", ".join(
                f"{c} {v:.0%}" for c, v in entry["carried_by"].items() if v >= 0.05
            )
            lines.append(
                f"#   {name}: {entry['value']:.4f} +- {entry['sigma']:.4f} "
                f"(configured {entry['nominal']:.4f}; information lost without the floor at: "
                f"{carried})"
            )
        else:
            lines.append(f"#   {name}: kept at {entry['nominal']:.4f} ({entry.get('not_estimated', '')})")
    return "\n".join(lines) + "\n"


def calibrate_file(
    capture_path: str | Path,
    out_dir: str | Path,
    config: VilmaConfig,
    *,
    progress: StageProgress | None = None,
    plots: bool = True,
    inputs: Inputs | None = None,
) -> dict[str, Any]:
    """``vilma-opt calibrate`` as a library call: device.toml (the configuration with its
    [device] calibrated, usable as ``--config``), theta.csv (theta under the calibrated device),
    calibration.json and calibration.png into ``out_dir``, published together."""
    from ..config import config_to_toml
    from ..io import write_theta
    from ..io.atomic import atomic_path, write_json
    from .folder import output_dir
    from .refine import _json_default
    from .source import open_capture

    known = ["device.toml", "theta.csv", "calibration.json"]
    with output_dir(
        out_dir, "calibrate", {"the capture": capture_path, **(inputs or {})}, known
    ) as stage:
        if progress:
            progress("read", 0, 1)
        watched = open_capture(capture_path, config)
        if progress:
            progress("read", 1, 1)
        source = watched.source
        spill = None if isinstance(source, MemorySource) else scratch_dir(stage)
        calibration = calibrate_source(source, config, spill_dir=spill, progress=progress)
        watched.check_unchanged()
        if not calibration.changed:  # nothing to write that would not look like a calibration
            raise InputFileError(capture_path, "cannot calibrate the device: " + not_calibrated(calibration))
        calibrated = calibrated_config(config, calibration)
        with atomic_path(stage.path("device.toml")) as tmp:
            tmp.write_text(
                calibration_header(calibration, str(capture_path)) + config_to_toml(calibrated),
                encoding="utf-8",
            )
        write_theta(stage.path("theta.csv"), calibration.run.theta, source.time_origin_ns)
        report = {
            "vilma_opt": __version__,
            "capture": {
                "source": str(capture_path),
                "profiles": int(source.n_profiles),
                "beams": int(source.n_beams),
            },
            **calibration.report(),
        }
        if spill is not None:
            shutil.rmtree(spill, ignore_errors=True)
        if plots:
            from ..plots import plot_calibration

            plot_calibration(stage.path("calibration.png"), calibration)
        write_json(stage.path("calibration.json"), report, default=_json_default)
    return report
