"""The one pass over a capture's beams before theta is known.

Per-profile channel distances and zenith instants (the paper's estimate), floor lines and
profile changes (the start, :mod:`vilma_opt.start`) and the floor candidates (the refinement;
spilled to disk for streamed captures). Memory is bounded for any capture length: the beams are
read in chunks of profiles; the beams are read once more only to place the cloud
(:mod:`vilma_opt.run.cloud`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import VilmaConfig
from ..errors import InputFileError
from ..estimate import channel_distances, channel_percentile
from ..model import Capture, CaptureSource, iter_chunks, usable_beams
from ..refine import observe_options
from ..refine.observe import CandidateStore, beam_steps, floor_candidates
from ..start import StartData, StartScanner
from .cloud import CHUNK_PROFILES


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
        if percentile is None:  # the paper's minima: the robust variant is a pass of its own
            robust_p = config.estimate.channel_percentile
            robust[a:b] = np.column_stack(
                channel_distances(chunk, config.device, percentile=robust_p)
            )
        else:  # the configured statistic is the robust one already
            robust[a:b, 0], robust[a:b, 1] = d_up[a:b], d_down[a:b]
        start.add(chunk)
        zenith[a:b] = chunk.zenith_t_s()
        valid[a:b] = chunk.valid.sum(axis=1)
        store.add(floor_candidates(chunk, options, steps=steps, first_profile=a))
        last_dt = float(chunk.point_dt_s[-1].max())
        if progress:
            progress(b, n)
    t = source.profile_t_s
    return CaptureScan(
        source=source.source,
        n_profiles=n,
        n_beams=source.n_beams,
        d_up_m=d_up,
        d_down_m=d_down,
        zenith_t_s=zenith,
        valid_per_profile=valid,
        duration_s=float(t[-1] - t[0] + last_dt),
        candidates=store,
        head=head,
        start_data=start.finish(),
        d_robust_m=robust,
    )
