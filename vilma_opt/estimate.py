"""The paper's intrinsic theta estimate (Lehtola et al., Sec. 3.2, Eq. 6-7) and its noise treatment.

This is the baseline every refinement is measured against, so it follows the text step by step
and keeps its limits. Per profile:

1. ``d_m`` per channel: the minimum valid range in the *up channel* (``|a| <= up_width/2``, about
   the zenith) and in the *down channel* (``|a| >= fov/2 - down_width``, the beams beside the dead
   angle). That is the paper, literally, and the baseline; it takes a single sporadic short
   return (dust, a mixed pixel, the rim: about 0.2 % of a real scanner's returns, so with 2000
   beams half the profiles have one in a channel) for the floor. ``estimate.channel_statistic =
   "percentile"`` takes an order statistic instead (``channel_percentile``, 5 % by default: at
   1201 beams the 2nd percentile is still the up channel's 2nd-smallest range), the robust
   variant; everything after step 1 is the same.
2. Eq. 6, the tilt from the nearest vertical: ``arccos(R0 / d)`` with ``d = d_m + (R0 - R_i)``;
   ``R_i = R1`` for the up channel (zenith down, the scanner R0 - R1 from the axis on the line to
   the floor) and ``R_i = R2`` for the down channel (zenith up).
   Our reading: the scan plane contains the wheel axis, so the up channel's nearest floor point is
   on the zenith beam and Eq. 6 is *exact* there (``d_m = R0 / cos(phi) - (R0 - R1)`` at a tilt
   ``phi`` from the nadir). The down channel's beams are about 30 deg off the scanner's nadir, so
   with ``R2`` its upright minimum Eq. 6 is only an approximation (a few degrees high at mid
   tilts); ``arccos`` is also infinitely steep at the vertical, so millimetres of range error give
   degrees of tilt there. ``d <= R0`` (noise) is read as a tilt of 0. R2 must be the device's
   measured upright minimum: for the paper's R0, R1 and a 300 deg field of view the geometry
   gives 0.4277 m, and the paper's rounded 0.42 m makes Eq. 6 read at least 14 deg upright.
3. Eq. 7 and the phase: a profile sees the floor when either channel's ``d_m`` is at most
   ``no_floor_distance_m`` (paper: about 1.0 m); where both exceed it the scanner is parallel to
   the floor and the phase changes. Between two such gaps the phase is the channel that is closer;
   a change of the closer channel that lasts at least 3 profiles is a phase change too (near a
   side wall the down channel sees the wall within 1 m across the gap, which would otherwise
   swallow a whole run and lose a turn). Two neighbouring runs of one phase are one run with a
   dropout, since a monotonic roll alternates. Eq. 7 as written gives theta only in [0, pi]; tracking the changes
   at pi/2 + 2 pi n and 3 pi/2 + 2 pi n, as the text says, is done by the branch: within a run the
   wheel passes the vertical at the run's minimum of ``d_m``, so
   ``theta = v - tilt`` before it and ``v + tilt`` after it, with ``v = 2 pi n`` for an upright run
   (down channel closer) and ``pi + 2 pi n`` upside down; ``v`` grows by pi from run to run, i.e.
   by 2 pi per turn. The profile at the minimum takes the side of its closer neighbour.
4. The start: the paper assumes ``theta(0) = 0`` (zenith up), so the first upright run is all on
   the rising side and the series is anchored at 0 (``InitialPhase.ZERO``). ``DETECT`` reads the
   first run instead (its phase, and whether it passes its vertical) and starts in [-pi, pi).
5. Noise treatment, step one: the monotonic increase is enforced by a running maximum.
6. Step two: where ``|theta''|`` exceeds pi/16 the series is interpolated linearly, over the
   discrepancy, to the next stable set (over 10 consecutive points under the threshold; of the
   sets after the discrepancy the one with the lowest mean theta, which for a monotonic series is
   the next). theta'' is the second difference of consecutive profiles (rad per profile^2), scaled
   by the nominal profile period where profiles are unevenly spaced: at 95 Hz and about one turn
   per second smooth rolling gives ~1e-3 rad per profile^2 and a 1/16 pi jump is a glitch, while
   per second^2 pi/16 would flag every push and every turn of an off-centre wheel. Profiles
   without a floor observation have no theta'' and are filled the same way. Before the first
   stable set the series runs from the anchor ``theta(0) = 0`` (ZERO) or is extrapolated back with
   that set's slope (DETECT); after the last it is extrapolated with the last set's slope.

Each profile's theta belongs to its zenith beam's instant (:meth:`Capture.zenith_t_s`).

The scanner's mount: its zenith offset is in the channels' angles (the beams are read through
:func:`~vilma_opt.model.usable_beams`); a scan plane turned off the axle
(``device.scan_plane_tilt_deg`` psi) is left out, as the paper knows none: it shortens the up
channel's nearest floor range by the factor ``1 - sin(psi)^2 tan(tilt)^2 / 2`` (1.5e-4 tan^2 at
1 deg), far inside this estimate's errors; the refinement applies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from .config import ChannelStatistic, DeviceConfig, EstimateConfig, InitialPhase
from .errors import InputFileError
from .model import Capture, ThetaSeries, as_source, iter_chunks, usable_beams
from .numerics import ProgressFn, true_runs


class Phase(IntEnum):
    """Which channel sees the floor."""

    NO_FLOOR = 0
    UPRIGHT = 1  # zenith up, the down channel closer: theta near 2 pi n
    UPSIDE_DOWN = 2  # zenith down, the up channel closer: theta near pi + 2 pi n


@dataclass(frozen=True, eq=False)
class Segment:
    """A run of profiles between two phase changes (indices [start, stop))."""

    start: int
    stop: int
    phase: Phase
    vertical_rad: float  # theta at the run's vertical: 2 pi n upright, pi + 2 pi n upside down
    split: int  # first profile on the rising side (after the vertical)


@dataclass(frozen=True, eq=False)
class ThetaEstimate:
    """The estimate and every intermediate per profile, shape (P,) each."""

    theta: ThetaSeries
    d_up_m: np.ndarray  # up-channel d_m (inf: no valid beam)
    d_down_m: np.ndarray  # down-channel d_m
    phase: np.ndarray  # int8 Phase of the run each profile belongs to (NO_FLOOR outside runs)
    tilt_rad: np.ndarray  # Eq. 6 from the run's channel; NaN without a floor observation
    raw_theta_rad: np.ndarray  # Eq. 7 with phase tracking, before noise treatment; NaN: no floor
    monotonic_theta_rad: np.ndarray  # after step one (running maximum)
    accel_rad: np.ndarray  # theta'' per profile^2 of the monotonic series (NaN where undefined)
    patched: np.ndarray  # bool: replaced by step two (outside every stable set)
    no_floor: np.ndarray  # bool: no floor observation (both channels beyond the threshold)
    segments: tuple[Segment, ...]
    initial_phase: InitialPhase
    start_upright: bool  # the first profile sees the floor in the down channel

    @property
    def n_profiles(self) -> int:
        return int(self.phase.size)

    def diagnostics(self) -> dict[str, Any]:
        """A small JSON-ready summary: what was patched and where the floor was not seen."""
        t = self.theta.t_s
        gaps = [[float(t[a]), float(t[b - 1])] for a, b in true_runs(self.no_floor)]
        theta = self.theta.theta_rad
        return {
            "profiles": self.n_profiles,
            "patched_profiles": int(self.patched.sum()),
            "patched_fraction": float(self.patched.mean()),
            "no_floor_profiles": int(self.no_floor.sum()),
            "no_floor_intervals_s": gaps,
            "monotonic_clamped_profiles": int(
                np.count_nonzero(self.monotonic_theta_rad > self.raw_theta_rad)
            ),
            "runs": len(self.segments),
            "run_phases": "".join("U" if s.phase is Phase.UPRIGHT else "D" for s in self.segments),
            "initial_phase": self.initial_phase.value,
            "start_upright": self.start_upright,
            "theta_start_rad": float(theta[0]),
            "theta_end_rad": float(theta[-1]),
            "turns": float((theta[-1] - theta[0]) / (2 * math.pi)),
        }


def channel_distances(
    capture: Capture,
    device: DeviceConfig,
    *,
    chunk_profiles: int = 4096,
    percentile: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(P,) d_m of the up and the down channel: the minimum valid range there (the paper), inf if
    none; with ``percentile``, that percentile of the channel's valid ranges instead (the robust
    variant, ``estimate.channel_statistic = "percentile"``: a single short return no longer
    decides)."""
    up_half = math.radians(device.up_channel_width_deg) / 2
    down_from = math.radians(device.field_of_view_deg / 2 - device.down_channel_width_deg)
    d_up = np.empty(capture.n_profiles)
    d_down = np.empty(capture.n_profiles)
    for a in range(0, capture.n_profiles, chunk_profiles):
        b = min(a + chunk_profiles, capture.n_profiles)
        angle = np.abs(capture.angle_rad[a:b])
        r = np.where(capture.valid[a:b], capture.range_m[a:b], np.inf)
        with np.errstate(invalid="ignore"):
            channels = (angle <= up_half, angle >= down_from)
        for out, inside in zip((d_up, d_down), channels):
            out[a:b] = _channel_statistic(r, inside, percentile)
    return d_up, d_down


def _channel_statistic(r: np.ndarray, inside: np.ndarray, percentile: float | None) -> np.ndarray:
    """Per row, the minimum (or the ``percentile``, lower interpolation) of ``r`` where ``inside``."""
    if percentile is None:
        return np.where(inside, r, np.inf).min(axis=1)
    cols = np.flatnonzero(inside.any(axis=0))
    values = np.sort(np.where(inside[:, cols], r[:, cols], np.inf), axis=1)
    n = np.isfinite(values).sum(axis=1)
    k = np.floor(percentile / 100.0 * np.maximum(n - 1, 0)).astype(np.int64)
    out = (
        np.take_along_axis(values, k[:, None], axis=1)[:, 0]
        if cols.size
        else np.full(r.shape[0], np.inf)
    )
    return np.where(n > 0, out, np.inf)


def channel_percentile(config: EstimateConfig) -> float | None:
    """The percentile :func:`channel_distances` takes for ``config`` (None: the paper's minimum)."""
    return (
        config.channel_percentile
        if config.channel_statistic is ChannelStatistic.PERCENTILE
        else None
    )


def tilt_from_distance(d_m: np.ndarray, rolling_radius_m: float, r_i_m: float) -> np.ndarray:
    """Eq. 6: the tilt from the nearest vertical, ``arccos(R0 / (d_m + R0 - R_i))``; 0 where d <= R0."""
    d = np.asarray(d_m, float) + (rolling_radius_m - r_i_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(d > rolling_radius_m, rolling_radius_m / d, 1.0)
    return np.arccos(ratio)


def estimate_theta(
    capture: Capture,
    device: DeviceConfig,
    config: EstimateConfig | None = None,
    *,
    progress: ProgressFn | None = None,
) -> ThetaEstimate:
    """theta(t) from the scan data alone, as the paper does it (see the module docstring).

    Raises :class:`InputFileError` naming the capture when the floor is never seen or theta is
    never stable.
    """
    if capture.n_profiles < 3:
        raise InputFileError(
            capture.source, f"{capture.n_profiles} profiles; theta needs at least 3"
        )
    capture = usable_beams(capture, device)
    config = config or EstimateConfig()
    d_up, d_down = channel_distances(capture, device, percentile=channel_percentile(config))
    if progress:
        progress(1, 4)
    return estimate_from_channels(
        d_up, d_down, capture.zenith_t_s(), device, config, source=capture.source, progress=progress
    )


def estimate_source(
    source,
    device: DeviceConfig,
    config: EstimateConfig | None = None,
    *,
    chunk_profiles: int = 512,
    progress: ProgressFn | None = None,
) -> ThetaEstimate:
    """:func:`estimate_theta` of a :class:`~vilma_opt.model.CaptureSource` read chunk by chunk
    (any capture length: only the per-profile channel distances are kept)."""
    source = as_source(source)
    config = config or EstimateConfig()
    n = source.n_profiles
    if n < 3:
        raise InputFileError(source.source, f"{n} profiles; theta needs at least 3")
    d_up, d_down, zenith = np.empty(n), np.empty(n), np.empty(n)
    for a, chunk in iter_chunks(source, chunk_profiles, device=device):
        b = a + chunk.n_profiles
        d_up[a:b], d_down[a:b] = channel_distances(
            chunk, device, percentile=channel_percentile(config)
        )
        zenith[a:b] = chunk.zenith_t_s()
        if progress:
            progress(b, n)
    return estimate_from_channels(d_up, d_down, zenith, device, config, source=source.source)


def estimate_from_channels(
    d_up: np.ndarray,
    d_down: np.ndarray,
    zenith_t_s: np.ndarray,
    device: DeviceConfig,
    config: EstimateConfig | None = None,
    *,
    source: str = "<memory>",
    progress: ProgressFn | None = None,
) -> ThetaEstimate:
    """The paper's estimate from the per-profile channel distances (:func:`channel_distances`)
    and each profile's zenith instant: everything after the beams are read, so a capture of any
    length is estimated from per-profile values (the streaming pipeline computes them chunk by
    chunk)."""
    config = config or EstimateConfig()
    n_profiles = int(np.asarray(d_up).size)
    if n_profiles < 3:
        raise InputFileError(source, f"{n_profiles} profiles; theta needs at least 3")
    limit = config.no_floor_distance_m
    sees_floor = np.minimum(d_up, d_down) <= limit
    if not sees_floor.any():
        raise InputFileError(
            source,
            f"the floor is never seen: no profile has a range of {limit} m or less in the up or "
            f"down channel (check the device's channel widths and field of view, or "
            f"estimate.no_floor_distance_m)",
        )
    r0 = device.rolling_radius_m
    tilt_up = tilt_from_distance(d_up, r0, device.ptf_floor_distance_m)
    tilt_down = tilt_from_distance(d_down, r0, device.upright_down_channel_distance_m)
    segments = _segments(d_up, d_down, sees_floor, limit, config.initial_phase)
    phase = np.zeros(n_profiles, np.int8)
    tilt = np.full(n_profiles, np.nan)
    raw = np.full(n_profiles, np.nan)
    for seg in segments:
        upright = seg.phase is Phase.UPRIGHT
        d_sel, tilt_sel = (d_down, tilt_down) if upright else (d_up, tilt_up)
        idx = np.arange(seg.start, seg.stop)
        idx = idx[d_sel[idx] <= limit]
        phase[seg.start : seg.stop] = seg.phase
        tilt[idx] = tilt_sel[idx]
        sign = np.where(idx >= seg.split, 1.0, -1.0)  # Eq. 7, tracked across the vertical
        raw[idx] = seg.vertical_rad + sign * tilt_sel[idx]
    if progress:
        progress(2, 4)
    t = np.asarray(zenith_t_s, np.float64)
    mono = enforce_monotonic(raw)
    accel = theta_accel(t, mono)
    anchor = 0.0 if config.initial_phase is InitialPhase.ZERO else None
    final, patched = patch_unstable(
        t,
        mono,
        accel,
        threshold=config.max_theta_accel_rad,
        over_points=config.stable_set_over_points,
        start_anchor_rad=anchor,
        source=source,
    )
    if progress:
        progress(4, 4)
    return ThetaEstimate(
        theta=ThetaSeries(t_s=t, theta_rad=final),
        d_up_m=d_up,
        d_down_m=d_down,
        phase=phase,
        tilt_rad=tilt,
        raw_theta_rad=raw,
        monotonic_theta_rad=mono,
        accel_rad=accel,
        patched=patched,
        no_floor=np.isnan(raw),
        segments=tuple(segments),
        initial_phase=config.initial_phase,
        start_upright=bool(sees_floor[0] and d_down[0] < d_up[0]),
    )


def _segments(
    d_up: np.ndarray,
    d_down: np.ndarray,
    sees_floor: np.ndarray,
    limit: float,
    initial: InitialPhase,
) -> list[Segment]:
    runs: list[list[Any]] = []
    for a, b, phase in _phase_runs(d_up, d_down, sees_floor):
        if runs and runs[-1][2] is phase:
            runs[-1][1] = b  # no phase change: a dropout inside one run
        else:
            runs.append([a, b, phase])
    out: list[Segment] = []
    for k, (a, b, phase) in enumerate(runs):
        d_sel = d_down if phase is Phase.UPRIGHT else d_up
        split = _vertical_split(d_sel, a, b, limit)
        if k == 0:
            vertical, split = _first_vertical(phase, split, a, initial)
        else:
            vertical = out[-1].vertical_rad + math.pi
        out.append(Segment(a, b, phase, vertical, split))
    return out


_MIN_PHASE_PROFILES = 3  # a closer-channel change must last this long to count (noise flicker)


def _phase_runs(
    d_up: np.ndarray, d_down: np.ndarray, sees_floor: np.ndarray
) -> list[tuple[int, int, Phase]]:
    """[start, stop) and phase of each run of floor profiles with one closer channel (Eq. 7).

    A change of the closer channel inside a floor run is a phase change too (a wall within 1 m
    of the down channel can bridge the no-floor gap); changes shorter than
    ``_MIN_PHASE_PROFILES`` are flicker and keep the phase before them.
    """
    out: list[tuple[int, int, Phase]] = []
    for a, b in true_runs(sees_floor):
        up = d_up[a:b] < d_down[a:b]
        edges = [0, *(np.flatnonzero(np.diff(up.astype(np.int8))) + 1).tolist(), b - a]
        pieces = [[edges[i], edges[i + 1], bool(up[edges[i]])] for i in range(len(edges) - 1)]
        merged: list[list[Any]] = []
        for piece in pieces:
            short = piece[1] - piece[0] < _MIN_PHASE_PROFILES
            if merged and (short or merged[-1][2] == piece[2]):
                merged[-1][1] = piece[1]
            else:
                merged.append(piece)
        if len(merged) > 1 and merged[0][1] - merged[0][0] < _MIN_PHASE_PROFILES:
            merged[1][0] = merged[0][0]  # a short first piece joins the next one
            merged.pop(0)
        for i, j, is_up in merged:
            out.append((a + i, a + j, Phase.UPSIDE_DOWN if is_up else Phase.UPRIGHT))
    return out


def _first_vertical(
    phase: Phase, split: int, start: int, initial: InitialPhase
) -> tuple[float, int]:
    if initial is InitialPhase.ZERO:
        if phase is Phase.UPRIGHT:
            return 0.0, start  # theta(0) = 0: the whole first run is past the vertical
        return math.pi, split  # the assumption is broken (see start_upright); keep going
    if phase is Phase.UPRIGHT:
        return 0.0, split
    return (math.pi if split > start else -math.pi), split


def _vertical_split(d_sel: np.ndarray, a: int, b: int, limit: float) -> int:
    """The first profile of run [a, b) past the vertical: at the minimum of d_m, or just after it."""
    idx = np.arange(a, b)
    idx = idx[d_sel[idx] <= limit]
    d = d_sel[idx]
    j = int(np.flatnonzero(d == d.min())[-1])  # the last of ties: a wheel at rest has not passed
    # A run cut by the capture's start or end may rest short of its vertical: its d_m then never
    # climbs out of the noise on one side of the minimum, and that side did not happen.
    tol = 6.0 * _noise_sigma(d)
    if j == len(idx) - 1 or d[j:].max() <= d[j] + tol:
        return int(idx[-1]) + 1  # still falling when the run ends
    if j == 0 or d[: j + 1].max() <= d[j] + tol:
        return int(idx[0])
    before, after = d_sel[idx[j - 1]], d_sel[idx[j + 1]]
    return int(idx[j]) if before < after else int(idx[j]) + 1


def _noise_sigma(d: np.ndarray) -> float:
    """Robust white-noise level of a smooth series from its second differences."""
    if d.size < 5:
        return 0.0
    return float(1.4826 * np.median(np.abs(np.diff(d, 2))) / math.sqrt(6.0))


def enforce_monotonic(theta_rad: np.ndarray) -> np.ndarray:
    """Noise treatment, step one: the running maximum over the observed samples (NaN kept)."""
    out = np.array(theta_rad, float)
    seen = np.isfinite(out)
    out[seen] = np.maximum.accumulate(out[seen])
    return out


def theta_accel(t_s: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """theta'' in rad per profile^2: the second difference of consecutive samples.

    Scaled by the median sample period, so uneven spacing (a dropped profile) is not read as an
    acceleration; NaN where a sample or a neighbour is NaN; the end samples take their
    neighbour's value.
    """
    t = np.asarray(t_s, float)
    th = np.asarray(theta_rad, float)
    out = np.full(th.shape, np.nan)
    if th.size < 3:
        return out
    period = float(np.median(np.diff(t)))
    dl, dr = t[1:-1] - t[:-2], t[2:] - t[1:-1]
    slope_l = (th[1:-1] - th[:-2]) / dl
    slope_r = (th[2:] - th[1:-1]) / dr
    out[1:-1] = 2.0 * (slope_r - slope_l) / (dl + dr) * period**2
    out[0], out[-1] = out[1], out[-2]
    return out


def patch_unstable(
    t_s: np.ndarray,
    theta_rad: np.ndarray,
    accel_rad: np.ndarray,
    *,
    threshold: float,
    over_points: int,
    start_anchor_rad: float | None,
    source: str = "<memory>",
) -> tuple[np.ndarray, np.ndarray]:
    """Noise treatment, step two: interpolate across every part outside the stable sets.

    Returns the patched series and the (P,) mask of patched samples.
    """
    t = np.asarray(t_s, float)
    with np.errstate(invalid="ignore"):
        stable = np.abs(accel_rad) < threshold
    sets = [(a, b) for a, b in true_runs(stable) if b - a > over_points]
    if not sets:
        raise InputFileError(
            source,
            f"theta is never stable: no run of over {over_points} profiles with |theta''| under "
            f"{threshold:.4g} rad per profile^2",
        )
    out = np.array(theta_rad, float)
    patched = np.ones(out.size, bool)
    for a, b in sets:
        patched[a:b] = False
    means = np.array([out[a:b].mean() for a, b in sets])
    lowest_after = _suffix_argmin(means)
    i = 0
    while i < len(sets) - 1:
        j = int(lowest_after[i + 1])  # of the sets after this discrepancy, the lowest mean theta
        left, right = sets[i][1] - 1, sets[j][0]
        _interpolate(out, t, left, right)
        patched[left + 1 : right] = True
        i = j
    first, last = sets[0][0], sets[-1][1] - 1
    if first > 0:
        if start_anchor_rad is not None:
            out[0] = start_anchor_rad
            _interpolate(out, t, 0, first)
        else:
            out[:first] = out[first] + _slope(t, out, *sets[0], over_points, head=True) * (
                t[:first] - t[first]
            )
    if last < out.size - 1:
        slope = _slope(t, out, *sets[-1], over_points, head=False)
        out[last + 1 :] = out[last] + slope * (t[last + 1 :] - t[last])
    return out, patched


def _suffix_argmin(values: np.ndarray) -> np.ndarray:
    """For every i, the index of the first minimum of values[i:]."""
    out = np.empty(values.size, np.int64)
    best = values.size - 1
    for i in range(values.size - 1, -1, -1):
        if values[i] <= values[best]:
            best = i
        out[i] = best
    return out


def _interpolate(theta: np.ndarray, t: np.ndarray, left: int, right: int) -> None:
    if right - left > 1:
        inner = slice(left + 1, right)
        theta[inner] = np.interp(t[inner], [t[left], t[right]], [theta[left], theta[right]])


def _slope(
    t: np.ndarray, theta: np.ndarray, a: int, b: int, over_points: int, *, head: bool
) -> float:
    """Non-negative mean slope over the first (head) or last points of the stable set [a, b)."""
    n = min(b - a, over_points + 1)
    i, j = (a, a + n - 1) if head else (b - n, b - 1)
    return max(0.0, float((theta[j] - theta[i]) / (t[j] - t[i])))


def paper_candidates(
    d_up_m: np.ndarray,
    d_down_m: np.ndarray,
    d_robust_m: np.ndarray,
    zenith_t_s: np.ndarray,
    device: DeviceConfig,
    config: EstimateConfig,
    paper: ThetaEstimate | None,
    *,
    source: str = "<memory>",
) -> dict[str, ThetaSeries]:
    """The paper's estimate and its robust variant (channel percentiles ``d_robust_m``, (P, 2)),
    each with the start phase the paper assumes (theta(0) = 0) or detected from the data when
    that does not hold: the start's candidates (:func:`vilma_opt.start.choose_start`).
    ``paper`` is the estimate already made with ``config`` (None: it failed)."""
    out: dict[str, ThetaSeries] = {}
    variants = [("paper", d_up_m, d_down_m, config)]
    if config.channel_statistic is ChannelStatistic.MINIMUM:
        robust_cfg = config.model_copy(update={"channel_statistic": ChannelStatistic.PERCENTILE})
        variants.append(("paper, robust channels", d_robust_m[:, 0], d_robust_m[:, 1], robust_cfg))
    for name, d_up, d_down, cfg in variants:
        for phase in (InitialPhase.ZERO, InitialPhase.DETECT):
            if name == "paper" and phase is cfg.initial_phase and paper is not None:
                out[f"{name}, start {phase.value}"] = paper.theta
                continue
            try:
                est = estimate_from_channels(
                    d_up,
                    d_down,
                    zenith_t_s,
                    device,
                    cfg.model_copy(update={"initial_phase": phase}),
                    source=source,
                )
            except InputFileError:
                continue
            out[f"{name}, start {phase.value}"] = est.theta
    return out
