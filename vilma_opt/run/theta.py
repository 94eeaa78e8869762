"""theta of one capture: the paper's estimate, the start and the refinement chained.

A start found with no guess of theta (:mod:`vilma_opt.start`: floor lines, rests and the
global branch resolution, with the paper's estimates as candidates), the CasADi refinement
(restarted where it loses the floor lines) and, with ``refine.model = "slope-heading"``, the
slope-heading model on top. Library code: no printing; progress through a callback, timings in
the result.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..config import (
    InitialPhase,
    ReconstructMode,
    RefineModel,
    RollingDirection,
    StartMethod,
    VilmaConfig,
)
from ..errors import ConfigError, InputFileError
from ..estimate import ThetaEstimate, estimate_from_channels, paper_candidates
from ..model import Capture, CaptureSource, ThetaSeries, as_source
from ..numerics import ProgressFn
from ..reconstruct import Eq8Placement, Placement
from ..refine import RefineResult, Rests, backwards_error, refine_from_candidates
from ..refine.observe import FloorObservations
from ..start import NoStart, Start, choose_start, lost_stretches
from ..start.recover import (
    blind_rest_ambiguities,
    refine_with_recovery,
    upright_start_ambiguity,
    widen_sigma,
)
from .scan import CaptureScan, scan_capture

StageProgress = Callable[[str, float, float], None]


def stage_progress(progress: StageProgress | None, name: str) -> ProgressFn | None:
    """``progress`` as the ``(done, total)`` callback of the stage ``name``; None without one."""
    return (lambda done, total: progress(name, done, total)) if progress else None


@dataclass(frozen=True, eq=False)
class ThetaRun:
    """theta of one capture: the paper's estimate, the start and the refinement (no cloud yet)."""

    scan: CaptureScan
    estimate: (
        ThetaEstimate | None
    )  # the paper's (None: it failed on this capture; see estimate_error)
    refined: RefineResult
    start_upright: bool  # theta(0) = 0 was held (the paper's assumption, checked)
    seconds: dict[str, float]
    placement: (
        Placement  # how the beams become points: Eq. 8 under theta, or the slope-heading model
    )
    start: Start | None = None
    estimate_error: str | None = None
    recovery: list[dict[str, Any]] = field(default_factory=list)
    ambiguous: list = field(default_factory=list)  # vilma_opt.start.recover.Ambiguity
    model_note: str | None = None  # refine.model's result was not used: why (report.json says so)
    model_fit: ModelFit | None = None  # whether the 1-DoF model fits the floor; the model used

    @property
    def theta(self) -> ThetaSeries:
        return self.placement.theta


@dataclass(frozen=True)
class ModelFit:
    """Whether the 1-DoF (flat floor) model fits the floor of a capture, and the model used.

    ``misfit``: :func:`~vilma_opt.refine.api.floor_misfit` at the 1-DoF solution; above
    ``threshold`` (``refine.floor_misfit_max``) the floor is not flat there."""

    misfit: float
    threshold: float
    model: RefineModel  # the model whose result was written: THETA or SLOPE_HEADING
    requested: RefineModel  # refine.model
    slope_rejected: bool = False  # the slope-heading model ran, and its result was not used
    slope_possible: bool = True  # False: it does not support this capture (rolling backwards,
    # or a scan plane turned off the axle)

    @property
    def fits(self) -> bool:
        return not self.misfit > self.threshold  # NaN (no floor observation): nothing to say

    def warning(self) -> str | None:
        """What the user must hear: the 1-DoF result was written on a floor it does not fit."""
        if self.fits or self.model is not RefineModel.THETA:
            return None
        what = (
            f"the floor is not flat (or theta is wrong in places): the 1-DoF model does not fit "
            f"(floor misfit {self.misfit:.3g} > {self.threshold:g})"
        )
        if self.slope_rejected:
            return f"{what}, and the slope-heading result was rejected (report.json slope_heading)"
        if not self.slope_possible:
            return (
                f"{what} (the slope-heading model supports forward rolling only, with the scan "
                "plane through the axle)"
            )
        return (
            f"{what}; try --model slope-heading (or refine.model = 'auto'), or --calibrate if "
            "the floor is flat (a device a few mm off misfits too)"
        )

    def report(self) -> dict[str, Any]:
        return {
            "floor_misfit": self.misfit,
            "floor_misfit_max": self.threshold,
            "one_dof_fits": self.fits,
            "model": self.model.value,
            "requested": self.requested.value,
            **({"warning": w} if (w := self.warning()) else {}),
        }


def refine_source(
    source: CaptureSource | Capture,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    spill_dir: Path | None = None,
    progress: StageProgress | None = None,
) -> ThetaRun:
    """The paper's estimate, the start and the CasADi refinement of a capture read chunk by chunk.

    The start (:mod:`vilma_opt.start`) needs no guess of theta: the floor lines, the rests and
    the global branch resolution, with the paper's estimates as candidates; after the solve,
    stretches where the solution no longer explains the floor lines are refined again from the
    start (``start.recovery_passes``). Memory: per-profile arrays and the floor candidates
    (spilled to ``spill_dir`` when given), never the whole beam grid.
    """
    source = as_source(source)
    if config.refine.model is RefineModel.SLOPE_HEADING:
        from ..slope.kinematics import check_mount  # (the slope package loads the solver)

        check_mount(config.device)  # before the pass over the beams
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    scan = scan_capture(
        source, config, spill_dir=spill_dir, progress=stage_progress(progress, "scan")
    )
    seconds["scan"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say_start = stage_progress(progress, "start")
    if say_start:
        say_start(0, 1)
    estimate, estimate_error = None, None
    try:
        estimate = estimate_from_channels(
            scan.d_up_m,
            scan.d_down_m,
            scan.zenith_t_s,
            config.device,
            config.estimate,
            source=scan.source,
        )
    except InputFileError as exc:
        if config.start.method is StartMethod.PAPER:
            raise
        estimate_error = exc.problem
    seconds["estimate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        start = choose_start(
            scan.start_data,
            scan.zenith_t_s,
            source.profile_t_s,
            config.device,
            config.start,
            candidates=paper_candidates(
                scan.d_up_m,
                scan.d_down_m,
                scan.d_robust_m,
                scan.zenith_t_s,
                config.device,
                config.estimate,
                estimate,
                source=scan.source,
            ),
            initial_zero=config.estimate.initial_phase is InitialPhase.ZERO,
            given=None
            if initial is None
            else ThetaSeries(t_s=scan.zenith_t_s, theta_rad=initial.interpolate(scan.zenith_t_s)),
        )
    except NoStart as exc:
        raise InputFileError(
            scan.source, f"{exc} ({estimate_error})" if estimate_error else str(exc)
        ) from None
    seconds["start"] = time.perf_counter() - t0
    if say_start:
        say_start(1, 1)
    rests = Rests(start.rest_pairs, config.start.rest_sigma_rad) if config.start.rests else None
    t0 = time.perf_counter()
    refined, recovery, ambiguous = _refine_with_recovery(
        scan, start, rests, config, source, progress
    )
    seconds["refine"] = time.perf_counter() - t0
    if config.input.rolling_direction is RollingDirection.BACKWARD:
        # The data of a backward roll equal a forward roll's through the mirror image of the
        # scene (theta -> -theta, y -> -y): solved as that, then turned back.
        refined = replace(refined, theta=_reversed(refined.theta))
        if estimate is not None:
            estimate = replace(estimate, theta=_reversed(estimate.theta))
    run = ThetaRun(
        scan,
        estimate,
        refined,
        start.upright,
        seconds,
        Eq8Placement(refined.theta, config.device, ReconstructMode.PER_POINT),
        start=start,
        estimate_error=estimate_error,
        recovery=recovery,
        ambiguous=ambiguous,
    )
    return _choose_model(source, run, config, progress)


def _choose_model(
    source: CaptureSource, run: ThetaRun, config: VilmaConfig, progress: StageProgress | None
) -> ThetaRun:
    """The 1-DoF result, or the slope-heading model on top of it (``refine.model``; ``auto``:
    where the floor misfit says the flat-floor model does not fit), with the judgement."""
    model, misfit = config.refine.model, run.refined.floor_misfit
    threshold = config.refine.floor_misfit_max
    possible = (
        config.input.rolling_direction is not RollingDirection.BACKWARD
        and not config.device.scan_plane_tilt_deg  # (slope.kinematics.check_mount)
    )
    slope = model is RefineModel.SLOPE_HEADING or (
        model is RefineModel.AUTO and misfit > threshold and possible
    )
    if slope:
        run = _refine_slope_heading(source, run, config, progress)
    rejected = slope and run.model_note is not None
    used = RefineModel.SLOPE_HEADING if slope and not rejected else RefineModel.THETA
    fit = ModelFit(misfit, threshold, used, model, rejected, possible)
    return replace(run, model_fit=fit)


def _refine_with_recovery(
    scan: CaptureScan, start: Start, rests, config: VilmaConfig, source: CaptureSource, progress
) -> tuple[RefineResult, list[dict[str, Any]], list]:
    """Refine from the start, checked against it and restarted where it lost its way
    (:mod:`vilma_opt.start.recover`); a wheel rolling backwards is an error only where the
    start's monotone motion cannot explain the floor lines either."""
    blind_rests = start.blind_rests(config.device)
    blind = start.blind()
    local_config = config.refine.model_copy(
        update={"min_turns": 0.0}
    )  # a window may turn less than once

    full_solves = 0

    def solve(guess: ThetaSeries, window: tuple[int, int] | None = None) -> RefineResult:
        """Refine from ``guess``; with ``window`` = (lo, hi), profiles [lo, hi) alone (a local
        comparison: the ends are free)."""
        nonlocal full_solves
        if window is None:
            # the first solve is "refine"; the recovery's solves of the whole capture follow it
            phase = "refine" if full_solves == 0 else "recovery"
            full_solves += 1
            return refine_from_candidates(
                scan.candidates,
                guess,
                config.device,
                config.refine,
                source=scan.source,
                start_t_s=float(source.profile_t_s[0]),
                start_upright=start.upright,
                progress=stage_progress(progress, phase),
                rests=rests,
                check_backwards=False,
                blind=blind,
                supplement=lambda g, have: FloorObservations.concatenate(
                    [start.floor_observations(g, have, config.device), blind_rests]
                ),
            )
        lo, hi = window
        t = guess.t_s
        t_lo, t_hi = float(t[lo]) - 0.01, float(t[hi - 1]) + 0.01

        def local(obs: FloorObservations) -> FloorObservations:
            return obs.select((obs.t_s >= t_lo) & (obs.t_s <= t_hi))

        return refine_from_candidates(
            scan.candidates.window(lo, hi),
            ThetaSeries(t_s=t[lo:hi], theta_rad=guess.theta_rad[lo:hi]),
            config.device,
            local_config,
            source=scan.source,
            start_t_s=float(source.profile_t_s[0]) if lo == 0 else None,
            start_upright=start.upright and lo == 0,
            rests=None if rests is None else rests.window(lo, hi),
            check_backwards=False,
            blind=None if blind is None else blind.window(t_lo, t_hi),
            supplement=lambda g, have: local(
                FloorObservations.concatenate(
                    [start.floor_observations(g, have, config.device), blind_rests]
                )
            ),
        )

    refined, history, ambiguous = refine_with_recovery(
        solve,
        start,
        passes=config.start.recovery_passes,
        jerk_scale=config.refine.jerk_scale_rad_s3,
        jerk_delta=config.refine.jerk_huber_delta,
    )
    for interval in refined.backwards_s:
        if start.branch is None or start.explains(*interval) is False:
            raise backwards_error(scan.source, interval)
    ambiguous = (
        upright_start_ambiguity(refined.theta, start)
        + ambiguous
        + blind_rest_ambiguities(refined.theta, start)
    )
    return replace(refined, theta=widen_sigma(refined.theta, ambiguous)), history, ambiguous


def _refine_slope_heading(
    source: CaptureSource, run: ThetaRun, config: VilmaConfig, progress: StageProgress | None
) -> ThetaRun:
    """``refine.model = "slope-heading"``: pitch, roll, heading, drift and elevation solved jointly
    with theta (:mod:`vilma_opt.slope`), from one more pass over the beams."""
    from ..slope import refine_slope_heading

    if config.input.rolling_direction is RollingDirection.BACKWARD:
        raise ConfigError(
            "refine.model = 'slope-heading' supports forward rolling only "
            "(input.rolling_direction = 'forward')"
        )
    t0 = time.perf_counter()
    # its pass over the beams, then its solve: two phases for the progress bars
    slope = refine_slope_heading(
        source,
        run.refined.theta,
        config.device,
        config.slope,
        refine_config=config.refine,
        start_upright=run.start_upright,
        progress=stage_progress(progress, "slope-heading"),
        collect_progress=stage_progress(progress, "slope-heading: beams"),
    )
    seconds = {**run.seconds, "slope": time.perf_counter() - t0}
    # The model starts from the 1-DoF theta and can lose its way where its own observations
    # mislead it: its theta (floor-relative, like the floor lines') must explain the floor
    # lines as well as the 1-DoF theta does, or its result is not used, and the report says so.
    if run.start is not None:
        lost = sum(b - a for a, b in lost_stretches(slope.theta, run.start))
        lost_1dof = sum(b - a for a, b in lost_stretches(run.refined.theta, run.start))
        if lost - lost_1dof > _SLOPE_LOST_S:
            return replace(
                run,
                seconds=seconds,
                model_note=(
                    f"its theta lost the floor lines over {lost:.2f} s (the 1-DoF theta over {lost_1dof:.2f} s); "
                    "the 1-DoF result is written instead"
                ),
            )
    return replace(run, placement=slope, seconds=seconds)


_SLOPE_LOST_S = (
    0.3  # more floor lines lost than the 1-DoF theta loses: the slope-heading result is not used
)


def _reversed(theta: ThetaSeries) -> ThetaSeries:
    return ThetaSeries(t_s=theta.t_s, theta_rad=-theta.theta_rad, sigma_rad=theta.sigma_rad)
