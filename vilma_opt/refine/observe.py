"""Floor observations: what each profile says about theta, with its uncertainty.

On a flat floor every floor point (X, Z) of a profile satisfies, by Eq. 8 with z = 0,

    R0 + (R0 - R1 + Z) cos(theta(t)) = 0,

at the instant t its beam was recorded, and this holds for every floor beam of the full field
of view, not only the paper's two channels. Each half of a profile (beams left and right of the
zenith) gives one observation at the mean time t_m of its floor beams. Writing each beam's
angle as theta(t_j) = theta(t_m) + delta_j, with the small intra-profile turn delta_j taken from
the current theta guess, the mean height residual of the half is *exactly*

    r_m(theta_m) = R0 + A_m cos(theta_m) - B_m sin(theta_m),
    A_m = mean_j (R0 - R1 + Z_j) cos(delta_j),  B_m = mean_j (R0 - R1 + Z_j) sin(delta_j),

a world height in metres, zero on a flat floor, with no division by cos(theta) (which fails
where the scanner turns parallel to the floor). The floor points are chosen and cleaned
robustly (median and interquartile range of their heights under the guess); the standard error of the mean
height is the observation's uncertainty. Re-extracting after the solve updates delta_j and
the selection with the refined theta.

A scan plane turned by psi about the zenith (``device.scan_plane_tilt_deg``) puts the return
at Y'_j = X_j sin(psi) off it in the wheel's frame (:mod:`vilma_opt.reconstruct`), which adds
-Y'_j sin(theta(t_j)) to its height; the residual keeps its form with

    A_m = mean_j [(R0 - R1 + Z_j) cos(delta_j) - Y'_j sin(delta_j)],
    B_m = mean_j [(R0 - R1 + Z_j) sin(delta_j) + Y'_j cos(delta_j)],

so the solver does not know about the mount. The floor's height then changes along the beams
by up to sin(psi) per metre: the flatness test of the floor candidates allows that much more
slope.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import DeviceConfig
from ..model import Capture, ThetaSeries
from ..numerics import ArrayRows


@dataclass(frozen=True, eq=False)
class FloorObservations(ArrayRows):
    """One row per profile half that saw enough floor.

    t_s: instant described; a_m, b_m: the coefficients of the height residual above;
    sigma_m: standard error of the mean floor height; n_points: floor points used; profile:
    source profile; spread_m: robust scatter of the point heights (a car bonnet or a drain shows
    as a large spread or a biased height).
    """

    t_s: np.ndarray
    a_m: np.ndarray
    b_m: np.ndarray
    sigma_m: np.ndarray
    n_points: np.ndarray
    profile: np.ndarray
    spread_m: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass(frozen=True)
class ObserveOptions:
    gate_m: float = 0.10  # |world z| of a floor candidate under the current theta
    max_slope: float = 0.05  # |d height / d s| along the beams: floor, not wall
    max_floor_range_m: float = 4.0  # beyond, grazing floor returns are noisy and slopes matter
    min_points: int = 8
    clip_sigmas: float = 3.0
    range_noise_m: float = 0.002  # floor on the point scatter used in the standard error
    chunk_profiles: int = 2048


@dataclass(frozen=True, eq=False)
class FloorCandidates:
    """Returns near enough to be floor, with the parts of the floor test theta does not change.

    Built once per capture (:func:`floor_candidates`); every refinement pass then only evaluates
    heights under its theta. For each candidate: its profile, half, time, sensor-frame Z, and
    the times and Z of the returns ``step`` beams before and after it (for the flatness test).
    """

    profile: np.ndarray  # int64 (K,)
    right: np.ndarray  # bool (K,): beam angle >= 0
    t_s: np.ndarray  # float64 (K,)
    z_m: np.ndarray  # float64 (K,)
    # float32 (K,): sensor-frame X, for a scan plane turned off the axle (its height term is
    # X sin(psi), where float32's 0.2 um at 4 m is nothing; it halves the field's memory)
    x_m: np.ndarray
    t_prev_s: np.ndarray
    t_next_s: np.ndarray
    z_prev_m: np.ndarray
    z_next_m: np.ndarray
    ds_m: np.ndarray  # in-plane distance between the two neighbours (inf when one is missing)
    straight: np.ndarray  # bool: Z changes little along the beams (not a wall)
    order: np.ndarray  # int64 (K,): candidates sorted by (profile half, Z)

    def __len__(self) -> int:
        return int(self.t_s.size)


def beam_steps(head: Capture) -> tuple[int, int]:
    """(step, stride) of the floor test from a capture's first profiles: neighbours +-2 deg
    away, and candidate centres thinned to one per 0.28 deg (see :func:`floor_candidates`)."""
    angles = head.angle_rad[: min(64, head.n_profiles)]
    stride = _beam_step(angles, degrees=0.28)
    return _beam_step(angles, degrees=2.0), stride if stride > 2 else 1


def floor_candidates(
    capture: Capture,
    options: ObserveOptions,
    *,
    steps: tuple[int, int] | None = None,
    first_profile: int = 0,
) -> FloorCandidates:
    """Every valid return within ``max_floor_range_m`` and what its floor test needs.

    ``capture`` may be one chunk of a longer capture: ``first_profile`` is its first profile's
    index in the whole, and ``steps`` (:func:`beam_steps` of the whole capture's head) keeps the
    test the same in every chunk.
    """
    # Floor points closer than 0.28 deg (1067 beams over 300 deg) add nothing once the floor's
    # own flatness dominates the error of a profile half; a Faro's 8534 beams are thinned 8:1.
    step, stride = steps or beam_steps(capture)
    noise = 3.0 * np.sqrt(2.0) * options.range_noise_m
    parts = []
    for start in range(0, capture.n_profiles, options.chunk_profiles):
        rows = slice(start, start + options.chunk_profiles)
        valid, r, a = capture.valid[rows], capture.range_m[rows], capture.angle_rad[rows]
        t = capture.profile_t_s[rows, None] + capture.point_dt_s[rows].astype(np.float64)
        x = np.where(valid, r * np.sin(a), np.nan)
        z = np.where(valid, r * np.cos(a), np.nan)
        near = valid & (r <= options.max_floor_range_m)
        near[:, :step] = False
        near[:, near.shape[1] - step :] = False
        if stride > 1:  # every beam's neighbours stay in use; only the centres thin out
            near[:, np.arange(near.shape[1]) % stride != 0] = False
        p, b = np.nonzero(near)
        zp, zn = z[p, b - step], z[p, b + step]
        ds = np.hypot(x[p, b + step] - x[p, b - step], zn - zp)
        with np.errstate(invalid="ignore"):
            straight = np.abs(zn - zp) < 0.5 * ds + noise  # False where a neighbour is missing
        parts.append(
            FloorCandidates(
                profile=p + start + first_profile,
                right=a[p, b] >= 0,
                t_s=t[p, b],
                z_m=z[p, b],
                x_m=x[p, b].astype(np.float32),
                t_prev_s=t[p, b - step],
                t_next_s=t[p, b + step],
                z_prev_m=zp,
                z_next_m=zn,
                ds_m=np.where(np.isfinite(ds), ds, np.inf),
                straight=straight,
                order=np.zeros(0, np.int64),
            )
        )
    fields = [f for f in FloorCandidates.__dataclass_fields__ if f != "order"]
    merged = {k: np.concatenate([getattr(c, k) for c in parts]) for k in fields}
    merged["order"] = _half_z_order(
        merged["profile"] - first_profile, merged["right"], merged["z_m"]
    )
    return FloorCandidates(**merged)


def _half_z_order(profile: np.ndarray, right: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Candidates sorted by (profile half, Z). Within one profile half theta hardly changes, so
    a floor height is monotone in Z there: sorting once gives every pass its per-half
    quantiles without a sort."""
    seg = 2 * profile + right
    span = (np.nanmax(z) - np.nanmin(z)) * (1 + 1e-9) if z.size else 1.0
    return np.argsort(seg + (z - np.nanmin(z if z.size else [0.0])) / (span or 1.0), kind="stable")


class CandidateStore:
    """The floor candidates of a whole capture, chunk by chunk: in memory, or spilled to
    ``spill_dir`` (one uncompressed ``.npz`` per chunk) when the capture does not fit in memory.

    Candidates do not depend on theta, so they are extracted in one pass over the capture and
    every refinement pass re-reads them instead of the beams.
    """

    def __init__(self, spill_dir: Path | None = None):
        self.spill_dir = spill_dir
        self._parts: list[FloorCandidates | Path] = []
        self.n_candidates = 0
        self.nbytes = 0

    def add(self, candidates: FloorCandidates) -> None:
        self.n_candidates += len(candidates)
        self.nbytes += sum(
            getattr(candidates, k).nbytes for k in FloorCandidates.__dataclass_fields__
        )
        if self.spill_dir is None:
            self._parts.append(candidates)
            return
        path = self.spill_dir / f"floor_candidates_{len(self._parts):06d}.npz"
        with open(path, "wb") as fh:
            np.savez(
                fh, **{k: getattr(candidates, k) for k in FloorCandidates.__dataclass_fields__}
            )
        self._parts.append(path)

    def __len__(self) -> int:
        return len(self._parts)

    def release(self) -> None:
        """Drop the candidates (and their spill files) once theta is solved."""
        for part in self._parts:
            if isinstance(part, Path):
                part.unlink(missing_ok=True)
        self._parts = []

    def window(self, lo: int, hi: int) -> CandidateStore:
        """The candidates of profiles [lo, hi) only, in memory (a local re-solve)."""
        out = CandidateStore()
        for part in self:
            keep = (part.profile >= lo) & (part.profile < hi)
            if not keep.any():
                continue
            fields = {
                k: getattr(part, k)[keep]
                for k in FloorCandidates.__dataclass_fields__
                if k != "order"
            }
            fields["order"] = _half_z_order(fields["profile"] - lo, fields["right"], fields["z_m"])
            out.add(FloorCandidates(**fields))
        return out

    def __iter__(self) -> Iterator[FloorCandidates]:
        for part in self._parts:
            if isinstance(part, FloorCandidates):
                yield part
            else:
                with np.load(part) as npz:
                    yield FloorCandidates(
                        **{k: npz[k] for k in FloorCandidates.__dataclass_fields__}
                    )


def observe_all(
    store: CandidateStore, theta: ThetaSeries, device: DeviceConfig, opt: ObserveOptions
) -> FloorObservations:
    """:func:`observe_floor` over every chunk of ``store``, in profile order."""
    parts = [observe_floor(c, theta, device, opt) for c in store]
    return (
        FloorObservations.concatenate(parts)
        if parts
        else observe_floor(_NO_CANDIDATES, theta, device, opt)
    )


def observe_floor(
    candidates: FloorCandidates, theta: ThetaSeries, device: DeviceConfig, opt: ObserveOptions
) -> FloorObservations:
    """Floor observations of every profile half under the theta guess ``theta``."""
    r0, offset = device.rolling_radius_m, device.sensor_offset_m
    sin_psi = np.sin(np.radians(device.scan_plane_tilt_deg))
    c = candidates
    noise = 3.0 * np.sqrt(2.0) * opt.range_noise_m

    def height(t: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th = theta.interpolate(t)
        cos_th = np.cos(th)
        return r0 + (offset + z) * cos_th, th  # Eq. 8: the world height of the return

    h, th = height(c.t_s, c.z_m)
    if sin_psi:  # the return's Y' = X sin(psi) off the scan plane (the module's docstring)
        h = h - (sin_psi * c.x_m.astype(np.float64)) * np.sin(th)
    # Horizontal surfaces. The floor is the line Z = const of the scan plane: along the beams
    # its sensor-frame Z stays put (a wall's changes one for one: ``straight``) and its world
    # height stays put under any guess (a wall's changes with |cos theta|). Neighbours are
    # +-2 deg away, so that range noise does not swamp the test at short range.
    dh = height(c.t_next_s, c.z_next_m)[0] - height(c.t_prev_s, c.z_prev_m)[0]
    with np.errstate(invalid="ignore"):
        # (a turned scan plane slopes the floor's height along the beams by sin(psi) sin(theta))
        max_slope = opt.max_slope + abs(sin_psi)
        flat = c.straight & (np.abs(dh) < max_slope * c.ds_m + noise)
        below = c.z_m * np.cos(th) < -0.05  # the floor is below the sensor, the ceiling above
        keep = flat & below & (np.abs(h) < opt.gate_m)
    idx = c.order[keep[c.order]]  # kept candidates, sorted by (half, Z)
    seg = 2 * c.profile[idx] + c.right[idx]  # two halves per profile (sorted like ``order``)
    tt, th, u, h = c.t_s[idx], th[idx], offset + c.z_m[idx], h[idx]
    v = sin_psi * c.x_m[idx].astype(np.float64) if sin_psi else None
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]]) if seg.size else np.zeros(0, int)
    counts = np.diff(np.r_[starts, seg.size])
    group = np.repeat(np.arange(starts.size), counts)

    # Robust location and scale per half from its (Z-ordered) quartiles: median and IQR.
    med = 0.5 * (h[starts + (counts - 1) // 2] + h[starts + counts // 2])
    iqr = np.abs(h[starts + (3 * (counts - 1)) // 4] - h[starts + (counts - 1) // 4])
    scale = np.maximum(iqr / 1.349, opt.range_noise_m)
    dev = np.abs(h - med[group])
    w = (dev <= opt.clip_sigmas * scale[group]).astype(float)

    def gsum(values: np.ndarray) -> np.ndarray:
        return np.bincount(group, weights=w * values, minlength=starts.size)

    n_in = gsum(np.ones_like(h))
    with np.errstate(invalid="ignore", divide="ignore"):
        t_m = gsum(tt) / n_in
        # theta at t_m under the guess, and each beam's turn away from it
        th_m = theta.interpolate(np.nan_to_num(t_m))
        delta = th - th_m[group]
        cos_d, sin_d = np.cos(delta), np.sin(delta)
        if v is None:
            a = gsum(u * cos_d) / n_in
            b = gsum(u * sin_d) / n_in
        else:
            a = gsum(u * cos_d - v * sin_d) / n_in
            b = gsum(u * sin_d + v * cos_d) / n_in
        mean_h = gsum(h) / n_in
        spread = np.sqrt(np.maximum(gsum((h - mean_h[group]) ** 2) / n_in, 0.0))
        sigma = np.maximum(spread, opt.range_noise_m) / np.sqrt(n_in)
    ok = n_in >= opt.min_points
    return FloorObservations(
        t_s=t_m[ok],
        a_m=a[ok],
        b_m=b[ok],
        sigma_m=sigma[ok],
        n_points=n_in[ok].astype(np.int64),
        profile=(seg[starts] // 2)[ok],
        spread_m=spread[ok],
    )


def _beam_step(angles: np.ndarray, *, degrees: float) -> int:
    spacing = np.nanmedian(np.abs(np.diff(angles, axis=1))) if angles.shape[1] > 1 else np.nan
    if not np.isfinite(spacing) or spacing <= 0:
        return 2
    return int(max(2, round(np.radians(degrees) / spacing)))


_NO_CANDIDATES = FloorCandidates(
    **{
        k: np.zeros(
            0,
            np.int64
            if k in ("profile", "order")
            else bool
            if k in ("right", "straight")
            else np.float32
            if k == "x_m"
            else np.float64,
        )
        for k in FloorCandidates.__dataclass_fields__
    }
)
