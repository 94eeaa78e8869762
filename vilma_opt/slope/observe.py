"""What the slope-heading model reads from the beams, in one pass of chunks.

After the 1-DoF refinement theta is known to about a milliradian, so one more pass over the
capture (chunk by chunk, :func:`collect`) reduces the beams to two kinds of compact data that
later solver passes re-evaluate under any trajectory without reading the beams again:

* :class:`SurfaceObservations`: the floor line near the wheel (one per profile) and the ceiling
  line (one per profile half) that a profile shows. Within one profile the scan plane cuts a
  horizontal surface in a line of constant sensor Z; its returns are picked as in the 1-DoF
  refinement (Z stays put along the beams), must also stay at their height from one profile
  to the next (a face looking along the path does not: it is a line within a profile too), and
  are cleaned by a robust fit of height against X: a quadratic for the floor, whose intercept
  is the floor's height on the wheel's own track (blind to cross slope and cross curvature), a
  line of bounded slope for the ceiling (only the roll tilts it; a tilted line would bridge a
  light or a soffit). Lines that still scatter are left out. Each keeps its inliers' mean time
  t_m, the coefficients ``A = sum l_j W_j cos(delta_j)``, ``B = sum l_j W_j sin(delta_j)`` (W =
  R0 - R1 + Z, delta the intra-profile turn from t_m, l_j the intercept weights or 1/n), the
  lateral position ``X_m`` and the standard error of its height. Under any pose their world
  height is then exact: ``e - X_m sin r + cos r (R0 cos p + A cos(theta + p) - B sin(theta + p))``.
* :class:`Sweep`, one per turn of the wheel: a voxel subsample (in the world under the 1-DoF
  cloud) of every return within ``sweep_max_range_m``, kept as sensor-frame (X, Z) and time.
  A turn of the scan plane about the axis sees everything around the wheel, so consecutive
  turns see the same pillars, walls and cars: scan-to-scan registration and the vertical-surface
  prior work on these.

Memory: about three observations per profile and a capped sample per turn (``sweep_max_points``:
8000 returns, ~190 kB, ~0.45 GB for an hour at 1 m/s); the beams are never held beyond one
chunk and the open sweeps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..config import DeviceConfig, SlopeConfig
from ..model import Capture, CaptureSource, ThetaSeries, as_source, iter_chunks
from ..numerics import ArrayRows

FLOOR, CEILING = 0, 1
_TIGHT_GATE_M = 0.02
_MAX_LINE_SLOPE = 0.05  # a horizontal line tilts across the scan only by the roll


@dataclass(frozen=True, eq=False)
class SurfaceObservations(ArrayRows):
    """One row per profile half that showed enough of a floor (kind 0) or ceiling (kind 1) line."""

    kind: np.ndarray  # int8
    profile: np.ndarray  # int64
    t_s: np.ndarray
    a_m: np.ndarray
    b_m: np.ndarray
    xbar_m: np.ndarray
    sigma_m: np.ndarray  # standard error of the mean height
    spread_m: np.ndarray  # scatter of the inliers about their line
    n_points: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.size)

    @classmethod
    def empty(cls) -> SurfaceObservations:
        return _EMPTY_SURFACE


_EMPTY_SURFACE = SurfaceObservations(
    kind=np.zeros(0, np.int8),
    profile=np.zeros(0, np.int64),
    t_s=np.zeros(0),
    a_m=np.zeros(0),
    b_m=np.zeros(0),
    xbar_m=np.zeros(0),
    sigma_m=np.zeros(0),
    spread_m=np.zeros(0),
    n_points=np.zeros(0, np.int64),
)


@dataclass(frozen=True, eq=False)
class Sweep:
    """A voxel subsample of the returns of one turn (sensor frame and time)."""

    index: int
    x_m: np.ndarray  # float32
    z_m: np.ndarray  # float32
    t_s: np.ndarray  # float64
    profile: np.ndarray  # int64

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass(frozen=True, eq=False)
class SlopeData:
    """Everything :func:`collect` extracted: surface observations and per-turn sweeps."""

    surfaces: SurfaceObservations
    sweeps: list[Sweep]
    n_profiles: int
    seconds: float = 0.0
    counts: dict = field(default_factory=dict)

    @property
    def floor(self) -> SurfaceObservations:
        return self.surfaces.select(self.surfaces.kind == FLOOR)

    @property
    def ceiling(self) -> SurfaceObservations:
        return self.surfaces.select(self.surfaces.kind == CEILING)


def _beam_step(angles: np.ndarray, degrees: float) -> int:
    spacing = np.nanmedian(np.abs(np.diff(angles, axis=1))) if angles.shape[1] > 1 else np.nan
    if not np.isfinite(spacing) or spacing <= 0:
        return 1
    return int(max(1, round(np.radians(degrees) / spacing)))


def collect(
    source: CaptureSource | Capture,
    theta: ThetaSeries,
    device: DeviceConfig,
    config: SlopeConfig,
    *,
    chunk_profiles: int = 512,
    progress: Callable[[float, float], None] | None = None,
) -> SlopeData:
    """One pass over ``source``'s beams under ``theta`` (floor-relative, from the 1-DoF refine)."""
    import time

    t0 = time.perf_counter()
    source = as_source(source)
    head = source.chunk(0, min(source.n_profiles, 64))
    steps = (
        max(2, _beam_step(head.angle_rad, 2.0)),  # neighbours for the straight-line test
        _beam_step(head.angle_rad, config.surface_beam_step_deg),  # candidate thinning
        _beam_step(head.angle_rad, config.sweep_beam_step_deg),  # sweep thinning
    )
    zenith = theta.theta_rad
    turn0 = float(zenith[0])
    builder = _SweepBuilder(config, theta, device)
    parts = []
    for a, chunk in iter_chunks(
        source, chunk_profiles, device=device
    ):  # the beams every stage sees
        parts.append(_surfaces(chunk, a, theta, device, config, steps))
        prof_theta = theta.interpolate(chunk.zenith_t_s())
        sweep_id = np.floor((prof_theta - turn0) / (2 * np.pi * config.sweep_turns)).astype(
            np.int64
        )
        builder.add(chunk, a, sweep_id, steps[2])
        if progress:
            progress(a + chunk.n_profiles, source.n_profiles)
    sweeps = builder.finish()
    surfaces = SurfaceObservations.concatenate(parts)
    counts = {
        "floor_observations": int(np.count_nonzero(surfaces.kind == FLOOR)),
        "ceiling_observations": int(np.count_nonzero(surfaces.kind == CEILING)),
        "sweeps": len(sweeps),
        "sweep_points": int(sum(len(s) for s in sweeps)),
        "partial_sweeps_left_out": builder.dropped,
    }
    return SlopeData(surfaces, sweeps, source.n_profiles, time.perf_counter() - t0, counts)


def _surfaces(
    chunk: Capture,
    first: int,
    theta: ThetaSeries,
    device: DeviceConfig,
    cfg: SlopeConfig,
    steps: tuple[int, int, int],
) -> SurfaceObservations:
    step, stride, _ = steps
    r0, off = device.rolling_radius_m, device.sensor_offset_m
    noise = cfg.range_noise_m
    valid, rng, ang = chunk.valid, chunk.range_m, chunk.angle_rad
    n_b = valid.shape[1]
    centre = valid.copy()
    centre[:, :step] = False
    centre[:, n_b - step :] = False
    if stride > 1:
        centre[:, np.arange(n_b) % stride != 0] = False
    near = centre & (rng <= max(cfg.floor_max_range_m, cfg.ceiling_max_range_m))
    p, b = np.nonzero(near)
    if p.size == 0:
        return _EMPTY_SURFACE
    t_all = chunk.profile_t_s[:, None] + chunk.point_dt_s.astype(np.float64)
    x_all = np.where(valid, rng * np.sin(ang), np.nan)
    z_all = np.where(valid, rng * np.cos(ang), np.nan)
    x, z, r = x_all[p, b], z_all[p, b], rng[p, b]
    t = t_all[p, b]
    zp, zn = z_all[p, b - step], z_all[p, b + step]
    ds = np.hypot(x_all[p, b + step] - x_all[p, b - step], zn - zp)
    with np.errstate(invalid="ignore"):
        straight = np.abs(zn - zp) < 0.5 * ds + 3.0 * np.sqrt(2.0) * noise
    th = theta.interpolate(t)
    w = off + z
    h = r0 + w * np.cos(th)  # height above the contact under the flat model
    level = _level_across_profiles(chunk, p, b, theta, r0, off, noise)
    with np.errstate(invalid="ignore"):
        floor = (
            straight
            & level
            & (np.abs(h) < cfg.floor_gate_m)
            & (np.abs(x) <= cfg.floor_max_lateral_m)
            & (r <= cfg.floor_max_range_m)
            & (z * np.cos(th) < -0.05)
        )
        ceiling = (
            straight
            & level
            & (h >= cfg.ceiling_min_height_m)
            & (r <= cfg.ceiling_max_range_m)
            & (r >= 0.5)
        )
    out = []
    for kind, mask, clip in (
        (FLOOR, floor, cfg.floor_gate_m),
        (CEILING, ceiling, cfg.ceiling_clip_m),
    ):
        if not mask.any():
            continue
        if kind == FLOOR:  # the whole floor line of a profile: its height on the wheel's track
            group = 2 * p[mask].astype(np.int64)
        else:  # each half of a ceiling line: their lateral means differ by metres (roll)
            group = 2 * p[mask].astype(np.int64) + (x[mask] >= 0)
        obs = _reduce(
            group,
            t[mask],
            x[mask],
            w[mask],
            h[mask],
            th[mask],
            theta,
            noise,
            clip,
            cfg.min_surface_points,
            intercept=kind == FLOOR,
            max_spread=cfg.max_line_spread_m,
        )
        if obs is None:
            continue
        g, tm, a_m, b_m, xbar, sigma, spread, n = obs
        out.append(
            SurfaceObservations(
                kind=np.full(g.size, kind, np.int8),
                profile=g // 2 + first,
                t_s=tm,
                a_m=a_m,
                b_m=b_m,
                xbar_m=xbar,
                sigma_m=sigma,
                spread_m=spread,
                n_points=n,
            )
        )
    return SurfaceObservations.concatenate(out)


def _level_across_profiles(
    chunk: Capture,
    p: np.ndarray,
    b: np.ndarray,
    theta: ThetaSeries,
    r0: float,
    off: float,
    noise: float,
) -> np.ndarray:
    """True where the return of beam b stays at its height in the neighbouring profiles.

    Within one profile a horizontal surface and a face looking along the path (a beam's side, a
    light box, a kerb) both show as a line of constant Z. From one profile to the next the scan
    plane turns: a horizontal surface's return then moves along the track at constant height,
    a face's return moves up or down it. The test: |dh| < 0.3 |dy| + noise between profiles
    p - 1 and p + 1 (one of them at a chunk's edge), heights and positions under the 1-DoF theta.
    """
    n_p = chunk.n_profiles
    rows = np.unique(np.concatenate([p, np.clip(p - 1, 0, n_p - 1), np.clip(p + 1, 0, n_p - 1)]))
    lookup = np.full(n_p, -1)
    lookup[rows] = np.arange(rows.size)
    valid = chunk.valid[rows]
    rng, ang = np.where(valid, chunk.range_m[rows], np.nan), chunk.angle_rad[rows]
    t = chunk.profile_t_s[rows, None] + chunk.point_dt_s[rows].astype(np.float64)
    th = theta.interpolate(t)
    w = off + rng * np.cos(ang)
    y = r0 * th + w * np.sin(th)
    hh = w * np.cos(th)
    lo, hi = np.clip(p - 1, 0, n_p - 1), np.clip(p + 1, 0, n_p - 1)
    ia, ib = lookup[lo], lookup[hi]
    dh, dy = hh[ib, b] - hh[ia, b], y[ib, b] - y[ia, b]
    with np.errstate(invalid="ignore"):
        return (np.abs(dh) < 0.3 * np.abs(dy) + 3.0 * np.sqrt(2.0) * noise) & (hi > lo)


def _group_median(values: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """Median of ``values`` per group (NaN for empty groups); one float sort of group + rank."""
    med = np.full(n_groups, np.nan)
    if values.size == 0:
        return med
    finite = np.isfinite(values)
    v = np.where(finite, values, np.nanmax(values[finite]) if finite.any() else 0.0)
    lo_v, span = float(v.min()), float(np.ptp(v)) or 1.0
    order = np.argsort(group + 0.999 * (v - lo_v) / span, kind="stable")
    g = group[order]
    counts = np.bincount(g, minlength=n_groups)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    vs = v[order]
    lo = starts + np.maximum(counts - 1, 0) // 2
    hi = starts + counts // 2
    has = counts > 0
    med[has] = 0.5 * (vs[np.minimum(lo[has], vs.size - 1)] + vs[np.minimum(hi[has], vs.size - 1)])
    return med


def _moments(g, wgt, x, n_g, order):
    return [np.bincount(g, wgt * x**k, n_g) for k in range(order + 1)]


def _fit(g, wgt, x, h, n_g, degree, max_slope=None):
    """Per-group weighted least squares h = c0 + c1 x (+ c2 x^2): coefficients and the inverse
    normal matrices (None where a group cannot carry the degree). ``max_slope`` bounds a line's
    slope (degree 1), the intercept then refitted."""
    m = _moments(g, wgt, x, n_g, 2 * degree)
    mh = [np.bincount(g, wgt * h * x**k, n_g) for k in range(degree + 1)]
    d = degree + 1
    N = np.empty((n_g, d, d))
    for i in range(d):
        for j in range(d):
            N[:, i, j] = m[i + j]
    rhs = np.stack(mh, axis=1)
    cond_ok = m[0] >= 2 * d
    N_safe = np.where(cond_ok[:, None, None], N, np.eye(d)[None])
    with np.errstate(invalid="ignore", divide="ignore"):
        det = np.linalg.det(N_safe)
        scale = np.prod([np.maximum(N_safe[:, i, i], 1e-30) for i in range(d)], axis=0)
        ok = cond_ok & (np.abs(det) > 1e-10 * scale)
        N_inv = np.linalg.inv(np.where(ok[:, None, None], N_safe, np.eye(d)[None]))
    coef = np.einsum("gij,gj->gi", N_inv, rhs)
    coef[~ok] = 0.0
    coef[~ok, 0] = np.where(m[0][~ok] > 0, mh[0][~ok] / np.maximum(m[0][~ok], 1e-30), 0.0)
    if max_slope is not None and degree == 1:
        clipped = np.clip(coef[:, 1], -max_slope, max_slope)
        moved = clipped != coef[:, 1]
        coef[moved, 1] = clipped[moved]
        coef[moved, 0] = (mh[0][moved] - clipped[moved] * m[1][moved]) / np.maximum(
            m[0][moved], 1e-30
        )
    return coef, N_inv, ok


def _reduce(
    group,
    t,
    x,
    w,
    h,
    th,
    theta: ThetaSeries,
    noise: float,
    clip: float,
    min_points: int,
    *,
    intercept: bool,
    max_spread: float = np.inf,
):
    """Robust per-group fit of the line's height against X (a median start, then three clipped
    least-squares fits; a quadratic when ``intercept``), then the aggregates of its inliers:

    * ``intercept``: the fit's value at X = 0 as an exact linear combination sum_j l_j h_j of the
      inliers (least-squares intercept weights l_j, sum l_j = 1, sum l_j X_j = 0, sum l_j X_j^2
      = 0): A = sum l_j W_j cos(delta_j), B = sum l_j W_j sin(delta_j), X_m = 0; immune to the
      floor's cross slope and cross curvature;
    * otherwise the inliers' plain mean (A, B and X_m as means).
    """
    uniq, g = np.unique(group, return_inverse=True)
    n_g = uniq.size
    degree = 2 if intercept else 1
    # A line may cross two levels (a ceiling light, a beam soffit, a kerb): the median picks the
    # majority, a first fit about it is clipped at a fixed tight gate (below any level step worth
    # the name) before the scale is learnt from the inliers, or a compromise line survives.
    start = np.abs(h - _group_median(h, g, n_g)[g]) < clip
    keep = start
    for it in range(4):
        coef, _, _ = _fit(
            g, keep.astype(float), x, h, n_g, degree, None if intercept else _MAX_LINE_SLOPE
        )
        res = h - sum(coef[g, k] * x**k for k in range(degree + 1))
        if it == 0:
            keep = start & (np.abs(res) <= _TIGHT_GATE_M)
            continue
        sub = np.flatnonzero(keep)  # the scale from the current inliers only
        mad = np.full(n_g, np.inf)
        if sub.size:
            mad_sub = _group_median(np.abs(res[sub]), g[sub], n_g)
            mad = np.where(np.isfinite(mad_sub), mad_sub, np.inf)
        scale = np.maximum(1.4826 * mad, noise)
        keep = start & (np.abs(res) <= 3.0 * scale[g])
    wgt = keep.astype(float)
    n = np.bincount(g, wgt, n_g)
    coef, N_inv, fit_ok = _fit(g, wgt, x, h, n_g, degree, None if intercept else _MAX_LINE_SLOPE)
    res = h - sum(coef[g, k] * x**k for k in range(degree + 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        tm = np.bincount(g, wgt * t, n_g) / n
        th_m = theta.interpolate(np.nan_to_num(tm))
        delta = th - th_m[g]
        spread = np.sqrt(np.bincount(g, wgt * res * res, n_g) / np.maximum(n - degree - 1, 1))
        if intercept:
            basis = np.stack([x**k for k in range(degree + 1)], axis=1)  # (N, d)
            lam = wgt * np.einsum("nd,nd->n", N_inv[g, 0, :], basis)
            a_m = np.bincount(g, lam * w * np.cos(delta), n_g)
            b_m = np.bincount(g, lam * w * np.sin(delta), n_g)
            xbar = np.bincount(g, lam * x, n_g)
            gain = np.sqrt(np.bincount(g, lam * lam, n_g))
            # both sides of the track: an intercept extrapolated from one side is not measured
            left = np.bincount(g, wgt * (x < -0.1), n_g)
            right = np.bincount(g, wgt * (x > 0.1), n_g)
            ok = (n >= min_points) & fit_ok & (left >= min_points // 3) & (right >= min_points // 3)
        else:
            a_m = np.bincount(g, wgt * w * np.cos(delta), n_g) / n
            b_m = np.bincount(g, wgt * w * np.sin(delta), n_g) / n
            xbar = np.bincount(g, wgt * x, n_g) / n
            gain = 1.0 / np.sqrt(n)
            ok = n >= min_points
        sigma = np.maximum(spread, noise) * gain
    ok &= np.isfinite(sigma) & np.isfinite(a_m) & (spread <= max_spread)
    if not ok.any():
        return None
    return (
        uniq[ok],
        tm[ok],
        a_m[ok],
        b_m[ok],
        xbar[ok],
        sigma[ok],
        spread[ok],
        n[ok].astype(np.int64),
    )


class _SweepBuilder:
    """Collects sweep samples chunk by chunk; a sweep is voxelised and stored as soon as a later
    one starts, so at most one chunk and the open sweeps are held."""

    def __init__(self, cfg: SlopeConfig, theta: ThetaSeries, device: DeviceConfig):
        self.cfg, self.theta, self.device = cfg, theta, device
        self.open: dict[int, list[tuple]] = {}
        self.done: list[Sweep] = []
        self.dropped = 0  # partial sweeps (less than half a sweep turned) left out

    def add(self, chunk: Capture, first: int, sweep_id: np.ndarray, stride: int) -> None:
        cfg = self.cfg
        valid = (
            chunk.valid
            & (chunk.range_m >= cfg.sweep_min_range_m)
            & (chunk.range_m <= cfg.sweep_max_range_m)
        )
        if stride > 1:
            valid = valid & (np.arange(valid.shape[1]) % stride == 0)[None, :]
        p, b = np.nonzero(valid)
        r, a = chunk.range_m[p, b], chunk.angle_rad[p, b]
        t = chunk.profile_t_s[p] + chunk.point_dt_s[p, b].astype(np.float64)
        x, z = r * np.sin(a), r * np.cos(a)
        ids = sweep_id[p]
        for k in np.unique(ids):
            sel = ids == k
            self.open.setdefault(int(k), []).append((x[sel], z[sel], t[sel], p[sel] + first))
        current = int(sweep_id.max()) if sweep_id.size else 0
        for k in sorted(self.open):
            if k < current:
                self._finish(k)

    def finish(self) -> list[Sweep]:
        for k in sorted(self.open):
            self._finish(k)
        self.done.sort(key=lambda s: s.index)
        return self.done

    def _finish(self, k: int) -> None:
        """Voxelise sweep k in the world of the 1-DoF cloud: one random return per voxel."""
        from ..reconstruct import sensor_to_world

        parts = self.open.pop(k)
        x = np.concatenate([q[0] for q in parts])
        if x.size == 0:
            return
        z = np.concatenate([q[1] for q in parts])
        t = np.concatenate([q[2] for q in parts])
        prof = np.concatenate([q[3] for q in parts])
        cfg = self.cfg
        # A sweep cut short by the capture's end (a few profiles of a turn) sees too little to
        # register: its pairs tie the last profiles' theta to a sliver of the scene, where the
        # jerk prior has one side only, and pulled them tens of mrad off. Half a sweep or more.
        turned = np.ptp(self.theta.interpolate(np.array([t.min(), t.max()])))
        if turned < np.pi * cfg.sweep_turns:
            self.dropped += 1
            return
        xyz = sensor_to_world(x, z, self.theta.interpolate(t), self.device)
        ijk = np.floor(xyz / cfg.sweep_voxel_m).astype(np.int64)
        ijk -= ijk.min(axis=0)
        span = ijk.max(axis=0) + 1
        keys = (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]  # one integer per voxel
        rng = np.random.default_rng(k)
        perm = rng.permutation(x.size)
        _, first = np.unique(keys[perm], return_index=True)
        pick = perm[first]
        if pick.size > cfg.sweep_max_points:
            pick = rng.choice(pick, cfg.sweep_max_points, replace=False)
        pick = np.sort(pick)
        self.done.append(
            Sweep(k, x[pick].astype(np.float32), z[pick].astype(np.float32), t[pick], prof[pick])
        )
