"""Whole-capture pipelines: the stages chained as the commands run them.

The refine pipeline: a start found with no guess of theta (:mod:`vilma_opt.start`: floor lines,
rests and the global branch resolution, with the paper's estimates as candidates), the CasADi
refinement (restarted where it loses the floor lines), per-point reconstruction (Eq. 8 at every
beam's own time) and the Sec. 3.3 filters. Library code: no printing; progress through a
callback, timings in the result.

Memory is bounded for any capture length: the beams are read in chunks of profiles
(:class:`~vilma_opt.model.CaptureSource`) in two passes only --

1. :func:`scan_capture`: per-profile channel distances and zenith instants (the paper's
   estimate), floor lines and profile changes (the start) and the floor candidates (the
   refinement; spilled to disk for streamed captures);
2. :func:`stream_cloud`: reconstruction, filters and cloud writers, chunk by chunk;

between them, everything is per profile (theta, floor observations, the windowed solver).
``refine_to_folder`` / ``refine_file`` stream to files; ``run_refine`` runs the same stages
and keeps the cloud in memory (for library users and tests).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .config import (
    ChannelStatistic,
    InitialPhase,
    StartMethod,
    ReconstructMode,
    RefineModel,
    RollingDirection,
    VilmaConfig,
    config_to_toml,
)
from .errors import ConfigError, InputFileError
from .estimate import ThetaEstimate, estimate_from_channels
from .filtering import FilteredCloud, filter_cloud
from .io import open_source, write_theta, write_trajectory
from .io.atomic import StagedOutputDir, write_json
from .io.cloud_stream import CloudStreamWriter
from .model import (
    Capture,
    CaptureSource,
    Cloud,
    MemorySource,
    ThetaSeries,
    as_source,
    iter_chunks,
    usable_beams,
)
from .reconstruct import reconstruct, trajectory_from_theta
from .refine import RefineResult, Rests, backwards_error, observe_options, refine_from_candidates
from .refine.observe import CandidateStore, FloorObservations, beam_steps, floor_candidates
from .start import NoStart, Start, StartData, StartScanner, choose_start, lost_stretches
from .start.recover import blind_rest_ambiguities, refine_with_recovery, upright_start_ambiguity, widen_sigma

StageProgress = Callable[[str, float, float], None]
ExtraOutputs = Callable[[StagedOutputDir, "ThetaRun", dict], None]

CHUNK_PROFILES = 512  # profiles per chunk of the streaming passes (~4.4 M beams at full resolution)


@dataclass(frozen=True, eq=False)
class CaptureScan:
    """What one pass over a capture's beams gives: per-profile values and the floor candidates.

    Everything later stages need from the beams before theta is known; the beams are read once
    more only to reconstruct the cloud.
    """

    source: str
    n_profiles: int
    n_beams: int
    d_up_m: np.ndarray  # (P,) the paper's up-channel distance (estimate.channel_statistic)
    d_down_m: np.ndarray  # (P,) and down-channel distance
    zenith_t_s: np.ndarray  # (P,) each profile's zenith instant
    valid_per_profile: np.ndarray  # (P,) int32 usable returns of each profile
    duration_s: float
    candidates: CandidateStore
    head: Capture  # the first profiles (the start checks)
    start_data: StartData  # floor lines and profile changes (vilma_opt.start), no theta needed
    d_robust_m: np.ndarray  # (P, 2) up and down channel at estimate.channel_percentile

    @property
    def n_valid(self) -> int:
        return int(self.valid_per_profile.sum())


def scan_capture(
    source: CaptureSource,
    config: VilmaConfig,
    *,
    chunk_profiles: int = CHUNK_PROFILES,
    spill_dir: Path | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> CaptureScan:
    """One pass over the beams, chunk by chunk (see :class:`CaptureScan`)."""
    from .estimate import channel_distances, channel_percentile

    n = source.n_profiles
    if n < 3:
        raise InputFileError(source.source, f"{n} profiles; theta needs at least 3")
    options = observe_options(config.refine)
    head = usable_beams(source.chunk(0, min(n, 64)), config.device)
    steps = beam_steps(head)
    store = CandidateStore(spill_dir)
    start = StartScanner(source.n_beams, config.device, config.start)
    d_up, d_down, zenith = np.empty(n), np.empty(n), np.empty(n)
    robust = np.empty((n, 2))
    valid = np.empty(n, np.int32)
    last_dt = 0.0
    percentile = channel_percentile(config.estimate)
    for a, chunk in iter_chunks(source, chunk_profiles, device=config.device):
        b = a + chunk.n_profiles
        d_up[a:b], d_down[a:b] = channel_distances(chunk, config.device, percentile=percentile)
        robust[a:b] = np.column_stack(channel_distances(
            chunk, config.device, percentile=config.estimate.channel_percentile))
        start.add(chunk)
        zenith[a:b] = chunk.zenith_t_s()
        valid[a:b] = chunk.valid.sum(axis=1)
        store.add(floor_candidates(chunk, options, steps=steps, first_profile=a))
        last_dt = float(chunk.point_dt_s[-1].max())
        if progress:
            progress(b, n)
    t = source.profile_t_s
    return CaptureScan(
        source=source.source, n_profiles=n, n_beams=source.n_beams, d_up_m=d_up, d_down_m=d_down,
        zenith_t_s=zenith, valid_per_profile=valid, duration_s=float(t[-1] - t[0] + last_dt),
        candidates=store, head=head, start_data=start.finish(), d_robust_m=robust,
    )


@dataclass(frozen=True, eq=False)
class ThetaRun:
    """theta of one capture: the paper's estimate, the start and the refinement (no cloud yet)."""

    scan: CaptureScan
    estimate: ThetaEstimate | None  # the paper's (None: it failed on this capture; see estimate_error)
    refined: RefineResult
    start_upright: bool  # theta(0) = 0 was held (the paper's assumption, checked)
    seconds: dict[str, float]
    slope: Any = None  # refine.model = "slope-heading": the vilma_opt.slope result (theta and states)
    start: Start | None = None
    estimate_error: str | None = None
    recovery: list[dict[str, Any]] = field(default_factory=list)
    ambiguous: list = field(default_factory=list)  # vilma_opt.start.recover.Ambiguity
    slope_rejected: str | None = None  # refine.model = "slope-heading" ran but its result was not used: why

    @property
    def theta(self) -> ThetaSeries:
        return self.slope.theta if self.slope is not None else self.refined.theta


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
    seconds: dict[str, float] = {}

    def stage(name: str):
        return (lambda done, total: progress(name, done, total)) if progress else None

    t0 = time.perf_counter()
    scan = scan_capture(source, config, spill_dir=spill_dir, progress=stage("scan"))
    seconds["scan"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    estimate, estimate_error = None, None
    try:
        estimate = estimate_from_channels(
            scan.d_up_m, scan.d_down_m, scan.zenith_t_s, config.device, config.estimate, source=scan.source
        )
    except InputFileError as exc:
        if config.start.method is StartMethod.PAPER:
            raise
        estimate_error = exc.problem
    seconds["estimate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        start = choose_start(
            scan.start_data, scan.zenith_t_s, source.profile_t_s, config.device, config.start,
            candidates=_paper_candidates(scan, config, estimate),
            initial_zero=config.estimate.initial_phase is InitialPhase.ZERO,
            given=None if initial is None else ThetaSeries(
                t_s=scan.zenith_t_s, theta_rad=initial.interpolate(scan.zenith_t_s)),
        )
    except NoStart as exc:
        raise InputFileError(scan.source, f"{exc} ({estimate_error})" if estimate_error else str(exc)) from None
    seconds["start"] = time.perf_counter() - t0
    rests = Rests(start.rest_pairs, config.start.rest_sigma_rad) if config.start.rests else None
    t0 = time.perf_counter()
    refined, recovery, ambiguous = _refine_with_recovery(scan, start, rests, config, source, stage("refine"))
    seconds["refine"] = time.perf_counter() - t0
    if config.input.rolling_direction is RollingDirection.BACKWARD:
        # The data of a backward roll equal a forward roll's through the mirror image of the
        # scene (theta -> -theta, y -> -y): solved as that, then turned back.
        refined = replace(refined, theta=_reversed(refined.theta))
        if estimate is not None:
            estimate = replace(estimate, theta=_reversed(estimate.theta))
    run = ThetaRun(scan, estimate, refined, start.upright, seconds, start=start, estimate_error=estimate_error,
                   recovery=recovery, ambiguous=ambiguous)
    if config.refine.model is RefineModel.SLOPE_HEADING:
        run = _refine_slope_heading(source, run, config, progress)
    return run


def _paper_candidates(scan: CaptureScan, config: VilmaConfig, paper: ThetaEstimate | None) -> dict[str, ThetaSeries]:
    """The paper's estimate and its robust variant (channel percentiles), each with the start
    phase the paper assumes (theta(0) = 0) or detected from the data when that does not hold."""
    out: dict[str, ThetaSeries] = {}
    variants = [("paper", scan.d_up_m, scan.d_down_m, config.estimate)]
    if config.estimate.channel_statistic is ChannelStatistic.MINIMUM:
        robust_cfg = config.estimate.model_copy(update={"channel_statistic": ChannelStatistic.PERCENTILE})
        variants.append(("paper, robust channels", scan.d_robust_m[:, 0], scan.d_robust_m[:, 1], robust_cfg))
    for name, d_up, d_down, cfg in variants:
        for phase in (InitialPhase.ZERO, InitialPhase.DETECT):
            if name == "paper" and phase is cfg.initial_phase and paper is not None:
                out[f"{name}, start {phase.value}"] = paper.theta
                continue
            try:
                est = estimate_from_channels(
                    d_up, d_down, scan.zenith_t_s, config.device, cfg.model_copy(update={"initial_phase": phase}),
                    source=scan.source)
            except InputFileError:
                continue
            out[f"{name}, start {phase.value}"] = est.theta
    return out


def _refine_with_recovery(scan: CaptureScan, start: Start, rests, config: VilmaConfig, source: CaptureSource,
                          progress) -> tuple[RefineResult, list[dict[str, Any]], list]:
    """Refine from the start, checked against it and restarted where it lost its way
    (:mod:`vilma_opt.start.recover`); a wheel rolling backwards is an error only where the
    start's monotone motion cannot explain the floor lines either."""
    blind_rests = start.blind_rests(config.device)
    blind = start.blind()
    local_config = config.refine.model_copy(update={"min_turns": 0.0})  # a window may turn less than once

    def solve(guess: ThetaSeries, window: tuple[int, int] | None = None) -> RefineResult:
        """Refine from ``guess``; with ``window`` = (lo, hi), profiles [lo, hi) alone (a local
        comparison: the ends are free)."""
        if window is None:
            return refine_from_candidates(
                scan.candidates, guess, config.device, config.refine, source=scan.source,
                start_t_s=float(source.profile_t_s[0]), start_upright=start.upright, progress=progress, rests=rests,
                check_backwards=False, blind=blind,
                supplement=lambda g, have: FloorObservations.concatenate(
                    [start.floor_observations(g, have, config.device), blind_rests]),
            )
        lo, hi = window
        t = guess.t_s
        t_lo, t_hi = float(t[lo]) - 0.01, float(t[hi - 1]) + 0.01

        def local(obs: FloorObservations) -> FloorObservations:
            return obs.select((obs.t_s >= t_lo) & (obs.t_s <= t_hi))

        return refine_from_candidates(
            scan.candidates.window(lo, hi), ThetaSeries(t_s=t[lo:hi], theta_rad=guess.theta_rad[lo:hi]),
            config.device, local_config, source=scan.source,
            start_t_s=float(source.profile_t_s[0]) if lo == 0 else None, start_upright=start.upright and lo == 0,
            rests=None if rests is None else rests.window(lo, hi), check_backwards=False,
            blind=None if blind is None else blind.window(t_lo, t_hi),
            supplement=lambda g, have: local(FloorObservations.concatenate(
                [start.floor_observations(g, have, config.device), blind_rests])),
        )

    refined, history, ambiguous = refine_with_recovery(
        solve, start, passes=config.start.recovery_passes, jerk_scale=config.refine.jerk_scale_rad_s3,
        jerk_delta=config.refine.jerk_huber_delta)
    for interval in refined.backwards_s:
        if start.branch is None or start.explains(*interval) is False:
            raise backwards_error(scan.source, interval)
    ambiguous = (upright_start_ambiguity(refined.theta, start) + ambiguous
                 + blind_rest_ambiguities(refined.theta, start))
    return replace(refined, theta=widen_sigma(refined.theta, ambiguous)), history, ambiguous


def _refine_slope_heading(source: CaptureSource, run: ThetaRun, config: VilmaConfig,
                          progress: StageProgress | None) -> ThetaRun:
    """``refine.model = "slope-heading"``: pitch, roll, heading, drift and elevation solved jointly
    with theta (:mod:`vilma_opt.slope`), from one more pass over the beams."""
    from .slope import refine_slope_heading

    if config.input.rolling_direction is RollingDirection.BACKWARD:
        raise ConfigError("refine.model = 'slope-heading' supports forward rolling only "
                          "(input.rolling_direction = 'forward')")
    t0 = time.perf_counter()
    slope = refine_slope_heading(
        source, run, config.device, config.slope, refine_config=config.refine,
        progress=(lambda done, total: progress("slope", done, total)) if progress else None,
    )
    seconds = {**run.seconds, "slope": time.perf_counter() - t0}
    # The model starts from the 1-DoF theta and can lose its way where its own observations
    # mislead it: its theta (floor-relative, like the floor lines') must explain the floor
    # lines as well as the 1-DoF theta does, or its result is not used, and the report says so.
    if run.start is not None:
        lost = sum(b - a for a, b in lost_stretches(slope.theta, run.start))
        lost_1dof = sum(b - a for a, b in lost_stretches(run.refined.theta, run.start))
        if lost - lost_1dof > _SLOPE_LOST_S:
            return replace(run, seconds=seconds, slope_rejected=(
                f"its theta lost the floor lines over {lost:.2f} s (the 1-DoF theta over {lost_1dof:.2f} s); "
                "the 1-DoF result is written instead"))
    return replace(run, slope=slope, seconds=seconds)


_SLOPE_LOST_S = 0.3  # more floor lines lost than the 1-DoF theta loses: the slope-heading result is not used


def _reversed(theta: ThetaSeries) -> ThetaSeries:
    return ThetaSeries(t_s=theta.t_s, theta_rad=-theta.theta_rad, sigma_rad=theta.sigma_rad)


@dataclass(frozen=True, eq=False)
class RefineRun:
    """:func:`run_refine`'s result: theta and the cloud, in memory."""

    capture: Capture
    estimate: ThetaEstimate | None
    refined: RefineResult
    cloud: Cloud  # after filtering (all points when filtering is off)
    filtered: FilteredCloud | None
    seconds: dict[str, float] = field(default_factory=dict)
    start_upright: bool = True  # theta(0) = 0 was held (the paper's assumption, checked)
    slope: Any = None  # refine.model = "slope-heading": the vilma_opt.slope result

    @property
    def theta(self) -> ThetaSeries:
        return self.slope.theta if self.slope is not None else self.refined.theta


def run_refine(
    capture: Capture,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    progress: StageProgress | None = None,
) -> RefineRun:
    """Estimate (paper), refine, reconstruct per point and filter one capture, in memory.

    The same stages as :func:`refine_to_folder` (which streams the cloud to files); tests check
    that both give the same theta and the same cloud.
    """
    run = refine_source(capture, config, initial=initial, progress=progress)
    seconds = dict(run.seconds)

    def stage(name: str):
        return (lambda done, total: progress(name, done, total)) if progress else None

    t0 = time.perf_counter()
    if run.slope is not None:
        from .slope import reconstruct as reconstruct_slope

        cloud = reconstruct_slope(usable_beams(capture, config.device), run.slope, chunk_profiles=CHUNK_PROFILES)
    else:
        cloud = reconstruct(
            usable_beams(capture, config.device),
            run.theta,
            config.device,
            ReconstructMode.PER_POINT,
            chunk_profiles=CHUNK_PROFILES,
            progress=stage("reconstruct"),
        )
    seconds["reconstruct"] = time.perf_counter() - t0
    filtered = None
    if config.filter.enabled:
        t0 = time.perf_counter()
        filtered = filter_cloud(cloud, run.theta, config.filter, progress=stage("filter"))
        cloud = filtered.cloud
        seconds["filter"] = time.perf_counter() - t0
    return RefineRun(capture, run.estimate, run.refined, cloud, filtered, seconds, run.start_upright, run.slope)


# -- the cloud, streamed --------------------------------------------------------------------


def stream_cloud(
    source: CaptureSource,
    theta: ThetaSeries,
    config: VilmaConfig,
    writers: list[CloudStreamWriter],
    *,
    work_dir: Path | None = None,
    mode: ReconstructMode = ReconstructMode.PER_POINT,
    chunk_profiles: int | None = None,
    progress: Callable[[float, float], None] | None = None,
    slope_model: Any = None,
) -> dict[str, Any]:
    """Reconstruct (Eq. 8 in ``mode``, or per point under ``slope_model``, a
    :class:`vilma_opt.slope.SlopeHeadingResult`), filter and write the cloud chunk by chunk.

    The sin(theta) score carries from chunk to chunk (:class:`~vilma_opt.filtering.SinThetaStream`);
    the statistical outlier filter needs every point's neighbours, so the survivors of step one
    are spilled to ``work_dir`` in spatial tiles and filtered tile by tile
    (:class:`~vilma_opt.filtering.TiledOutlierFilter`), which equals the untiled filter.
    """
    from .filtering import SinThetaStream
    from .reconstruct import reconstruct_chunk

    fcfg = config.filter
    sin = SinThetaStream(theta, score=fcfg.sin_score, accept_score=fcfg.sin_accept_score) if (
        fcfg.enabled and fcfg.sin_theta) else None
    outlier = _outlier_stage(fcfg, work_dir)
    counts = {"reconstructed": 0, "after_sin_filter": 0}
    kept = 0
    for a, chunk in iter_chunks(source, chunk_profiles or CHUNK_PROFILES, device=config.device):
        if slope_model is None:
            cloud = reconstruct_chunk(chunk, theta, config.device, mode, first_profile=a)
        else:
            from .slope import reconstruct_slope_heading

            cloud = reconstruct_slope_heading(chunk, slope_model, first_profile=a)
        counts["reconstructed"] += len(cloud)
        if sin is not None:
            cloud = cloud.select(sin.keep(cloud))
        counts["after_sin_filter"] += len(cloud)
        if outlier is not None:
            outlier.add(cloud)
        else:
            kept += len(cloud)
            for w in writers:
                w.write(cloud)
        if progress:
            progress(a + chunk.n_profiles, source.n_profiles)
    stats: dict[str, Any] = {}
    if outlier is not None:
        for part in outlier.finish():
            kept += len(part)
            for w in writers:
                w.write(part)
        stats = outlier.stats()
    for w in writers:
        w.close()
    return {**counts, "points": kept, "outlier_filter": stats}


class _InMemoryOutlier:
    """Step two for clouds that fit in memory (collects the survivors, filters them at once)."""

    def __init__(self, config):
        self.config = config
        self.parts: list[Cloud] = []
        self.result = None

    def add(self, cloud: Cloud) -> None:
        self.parts.append(cloud)

    def finish(self):
        from .filtering import statistical_outlier_filter

        cloud = Cloud.concatenate(self.parts) if self.parts else None
        self.parts = []
        if cloud is None or len(cloud) <= self.config.outlier_neighbors:
            if cloud is not None:
                yield cloud
            return
        c = self.config
        self.result = statistical_outlier_filter(
            cloud, method=c.outlier_method, neighbors=c.outlier_neighbors,
            std_multiplier=c.outlier_std_multiplier, beam_window=c.grid_beam_window,
            profile_window=c.grid_profile_window, cross_beams=c.grid_cross_beams,
        )
        yield cloud.select(self.result.keep)

    def stats(self) -> dict[str, Any]:
        if self.result is None:
            return {}
        return {"method": self.result.method.value, "threshold_m": self.result.threshold_m,
                "kept": int(self.result.keep.sum()), "tiled": False}


def _outlier_stage(fcfg, work_dir: Path | None):
    """Step two: tiled and spilled to ``work_dir`` (bounded memory, the same decisions) for the
    paper's k-d tree rule; the other methods need the whole cloud in memory."""
    from .config import OutlierMethod
    from .filtering import TiledOutlierFilter

    if not (fcfg.enabled and fcfg.outlier):
        return None
    if work_dir is not None and OutlierMethod(fcfg.outlier_method) is OutlierMethod.PAPER_KDTREE:
        return TiledOutlierFilter(work_dir, fcfg)
    return _InMemoryOutlier(fcfg)


def scratch_dir(stage: StagedOutputDir) -> Path:
    """A work folder inside the staging folder: removed with it, never published."""
    work = stage.staging_dir / ".work"
    work.mkdir(exist_ok=True)
    return work


def open_cloud_writers(stage: StagedOutputDir, theta: ThetaSeries, config: VilmaConfig) -> list[CloudStreamWriter]:
    """One streaming writer per ``output.cloud_formats``, as ``cloud.<format>`` in ``stage``."""
    origin = cloud_origin(theta, config.device)
    writers: list[CloudStreamWriter] = []
    try:
        for fmt in config.output.cloud_formats:
            name = f"cloud.{fmt.value}"
            writers.append(CloudStreamWriter(stage.path(name), origin_xyz=origin, label=stage.final_path(name),
                                             las_scale_m=config.output.las_scale_m))
    except BaseException:
        for w in writers:
            w.abort()
        raise
    return writers


def cloud_origin(theta: ThetaSeries, device) -> np.ndarray:
    """A point of the cloud's region known before the cloud (the LAS offsets): the start pose."""
    traj = trajectory_from_theta(ThetaSeries(t_s=theta.t_s[:1], theta_rad=theta.theta_rad[:1]), device)
    return traj.positions_xyz[0] - device.max_range_m


def refine_to_folder(
    source: CaptureSource | Capture,
    stage: StagedOutputDir,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    progress: StageProgress | None = None,
    read_s: float = 0.0,
    extra_outputs: ExtraOutputs | None = None,
) -> tuple[ThetaRun, dict[str, Any]]:
    """Refine a capture and stream every output into ``stage`` (published by the caller's
    context manager only if this returns). Returns theta and the report (also report.json).

    ``extra_outputs(stage, run, report)`` may add files (the CLI's plots) before publishing.
    """
    source = as_source(source)
    work = scratch_dir(stage)
    spill = None if isinstance(source, MemorySource) else work
    run = refine_source(source, config, initial=initial, spill_dir=spill, progress=progress)
    run.scan.candidates.release()  # theta is solved: free their memory or disk for the cloud pass
    seconds = {"read": read_s, **run.seconds} if read_s else dict(run.seconds)
    t0 = time.perf_counter()
    write_theta(stage.path("theta.csv"), run.theta)
    if run.estimate is not None:
        write_theta(stage.path("theta_paper.csv"), run.estimate.theta)
    if run.slope is not None:
        from .slope import trajectory_slope_heading, write_states_csv

        write_trajectory(stage.path("trajectory.tum"), trajectory_slope_heading(run.slope))
        write_states_csv(stage.path("slope_states.csv"), run.slope)
    else:
        write_trajectory(stage.path("trajectory.tum"), trajectory_from_theta(run.theta, config.device))
    sigma = run.theta.sigma_rad
    if sigma is not None:
        np.savetxt(stage.path("theta_sigma.csv"), np.column_stack([run.theta.t_s, sigma]),
                   fmt=("%.9f", "%.9f"), delimiter=",", header="t,sigma", comments="")
    writers = open_cloud_writers(stage, run.theta, config)
    try:
        cloud = stream_cloud(
            source, run.theta, config, writers, work_dir=work,
            progress=(lambda d, t: progress("cloud", d, t)) if progress else None, slope_model=run.slope,
        )
    except BaseException:
        for w in writers:
            w.abort()
        raise
    seconds["cloud"] = time.perf_counter() - t0
    report = _report(run, config, cloud, seconds)
    if run.slope is not None:
        report["slope_heading"] = run.slope.report()
    elif run.slope_rejected:
        report["slope_heading"] = {"rejected": run.slope_rejected}
    write_json(stage.path("report.json"), report, default=_json_default)
    stage.path("config.toml").write_text(config_to_toml(config))
    shutil.rmtree(work, ignore_errors=True)
    if extra_outputs is not None:
        extra_outputs(stage, run, report)
    return run, report


def refine_file(
    capture_path: str | Path,
    out_dir: str | Path,
    config: VilmaConfig,
    *,
    initial: ThetaSeries | None = None,
    progress: StageProgress | None = None,
    extra_outputs: ExtraOutputs | None = None,
) -> dict[str, Any]:
    """``vilma-opt refine`` as a library call: read, refine, write all outputs into ``out_dir``.

    Native ``.npz`` captures are read chunk by chunk (any length); other formats are read whole.
    Outputs are staged and published together only when every stage succeeded (a failed or
    killed run leaves the folder as it was). Returns the report written to report.json.
    """
    with StagedOutputDir(out_dir) as stage:
        t0 = time.perf_counter()
        source = open_source(capture_path, config)
        _, report = refine_to_folder(
            source, stage, config, initial=initial, progress=progress, read_s=time.perf_counter() - t0,
            extra_outputs=extra_outputs,
        )
    return report


def _report(run: ThetaRun, config: VilmaConfig, cloud: dict[str, Any], seconds: dict[str, float]) -> dict[str, Any]:
    scan = run.scan
    no_returns = scan.valid_per_profile == 0
    return {
        "vilma_opt": __version__,
        "capture": {
            "source": scan.source,
            "profiles": scan.n_profiles,
            "beams": scan.n_beams,
            "duration_s": scan.duration_s,
            "valid_points": scan.n_valid,
            "profiles_without_returns": int(no_returns.sum()),
        },
        "initial_estimate": run.estimate.diagnostics() if run.estimate is not None else {"error": run.estimate_error},
        "start": {
            "phase": "upright: theta(0) = 0 held" if run.start_upright else "detected from the floor lines",
            **(run.start.report() if run.start is not None else {}),
            "recovery": run.recovery,
            "ambiguous": [a.report() for a in run.ambiguous],
        },
        "refine": run.refined.report(config.refine.weak_sigma_rad),
        "reconstruct": {"mode": ReconstructMode.PER_POINT.value},
        "cloud": {
            **cloud,
            "filtered": bool(config.filter.enabled),
            "kept_fraction": (cloud["points"] / cloud["reconstructed"]) if cloud.get("reconstructed") else 0.0,
            "formats": [f.value for f in config.output.cloud_formats],
        },
        "floor_candidates": {"count": scan.candidates.n_candidates, "spilled": scan.candidates.spill_dir is not None},
        "seconds": seconds,
        "distance_rolled_m": float(
            config.device.rolling_radius_m * (run.theta.theta_rad[-1] - run.theta.theta_rad[0])
        ),
    }


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value).__name__)
