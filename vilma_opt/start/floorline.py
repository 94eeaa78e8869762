"""The floor as a line of the scan plane, found with no guess of theta.

In the sensor frame (X the wheel axis, Z the zenith) a flat floor crossing the scan plane is
the line of constant Z (Eq. 8 with z = 0)::

    Z_f = -R0 / cos(theta) - (R0 - R1),   i.e.   u_f = Z_f + (R0 - R1) = -R0 / cos(theta),

``u`` being the height of a return above the wheel's axis along the zenith. So the floor gives
cos(theta) itself, sign included: below the axis (u < 0) the zenith is up, above it (u > 0)
the zenith points down; |u_f| >= R0 always (the axis is R0 above the floor). Only the branch
(theta or -theta) needs the motion's continuity (:mod:`vilma_opt.start.branch`).

Per profile half (beams left and right of the zenith, recorded at different instants) and per
side of the axis, returns within ``max_range_m`` and ``lateral_m`` of the wheel and outside the
wheel's radius are sorted by |u|; every window of ``window_m`` counts its returns, and the
densest windows, suppressed around each pick, are the candidate lines. Each is refined by a
least-squares line u = u0 + m X through its returns (a cross slope tilts it), clipped at three
sigmas and refitted, and reported at X = 0, under the wheel; a candidate whose returns span
less than ``min_span_m`` of X is dropped (a wall or a post is a line of constant X, and its
returns fill every window of u they cross), and so is one that does not reach the innermost
X visible at its height (the floor passes under the wheel; a face across the path, such as a
door recess or a pillar, is a line of constant u beside the track). A sporadic short or long return,
a rim return (inside the wheel's radius) or a wall (a line of constant X) cannot make a dense
window of constant u: they are outvoted, not gated under a guess. The nearest candidate is the
floor as a rule (the ceiling and every surface higher than 2 R0 sit farther from the axis), but
a kerb or a low step can be nearer, so every candidate is kept with its support and the choice
is left to the global branch resolution, which knows the motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

# Columns of the candidate table (last axis of FloorLines.table).
U0, SLOPE, COUNT, SIGMA, T_MEAN, X_SPAN, X_INNER = range(7)
N_FIELDS = 7


@dataclass(frozen=True)
class FloorLineOptions:
    max_range_m: float = 5.0  # returns farther are not used (grazing floor, other rooms)
    lateral_m: float = 2.5  # |X|: the floor beside the wheel
    window_m: float = 0.03  # width of the |u| windows (noise, cross slope, turn within a half)
    candidates_per_side: int = 2  # dense windows kept per half and side
    min_points: int = 6  # fewest returns of a candidate line
    # |du/dX| of a floor line (cross slope / cos theta). A scan plane turned off the axle by psi
    # (device.scan_plane_tilt_deg, ignored here: u0 at X = 0 is exact without it) adds
    # sin(psi) tan(theta): at 1 deg the lines within 5 deg of a vertical exceed it, where the
    # refinement's own floor candidates, which apply psi, still see the floor.
    max_slope: float = 0.2
    noise_m: float = 0.002  # floor of the line-fit scatter in the clipping
    # a line spans this much of X at least (a wall is a line of constant X)
    min_span_m: float = 0.15
    inner_margin_m: float = 0.3  # the floor reaches this close to the innermost X the scanner sees
    # beams used per profile (a stride over denser profiles): ample for a start
    max_beams: int = 1300


@dataclass(frozen=True, eq=False)
class FloorLines:
    """Candidate floor lines of every profile half: ``table[p, half, j, field]``.

    ``half`` 0 holds the beams left of the zenith (angle < 0), 1 the right ones; ``j`` runs over
    ``2 * candidates_per_side`` slots (empty slots have COUNT = 0). Fields: U0 (m, the line's
    height above the axis at X = 0, signed), SLOPE (du/dX), COUNT (returns on the line), SIGMA
    (their scatter about it, m), T_MEAN (their mean instant, s), X_SPAN (the extent in |X| of
    their bulk, 10th to 90th percentile, m), X_INNER (the 10th percentile of their |X|, m).
    """

    table: np.ndarray  # (P, 2, J, N_FIELDS) float64

    @property
    def n_profiles(self) -> int:
        return int(self.table.shape[0])

    @staticmethod
    def concatenate(parts: list[FloorLines]) -> FloorLines:
        return FloorLines(np.concatenate([p.table for p in parts]))

    def cos_theta(self, r0_m: float) -> np.ndarray:
        """cos(theta) each candidate says, -R0 / u0 (NaN for empty slots or |u0| < R0 - 1 cm)."""
        u0 = self.table[..., U0]
        ok = (self.table[..., COUNT] > 0) & (np.abs(u0) >= r0_m - 0.01)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(ok, np.clip(-r0_m / u0, -1.0, 1.0), np.nan)

    def best(self) -> np.ndarray:
        """(P, 2) index of the nearest supported candidate of each half (-1 if none): the
        floor as a rule (see the module docstring)."""
        count = self.table[..., COUNT]
        dist = np.where(count > 0, np.abs(self.table[..., U0]), np.inf)
        j = np.argmin(dist, axis=-1)
        return np.where(np.isfinite(np.min(dist, axis=-1)), j, -1)


def detect_floor_lines(chunk, device, options: FloorLineOptions = FloorLineOptions()) -> FloorLines:
    """Candidate floor lines of every profile half of ``chunk`` (a :class:`~vilma_opt.model.Capture`
    whose invalid beams are marked; see the module docstring)."""
    table = _detect(
        np.ascontiguousarray(chunk.range_m, np.float64),
        np.ascontiguousarray(chunk.angle_rad, np.float64),
        np.ascontiguousarray(chunk.valid),
        np.ascontiguousarray(chunk.profile_t_s, np.float64),
        np.ascontiguousarray(chunk.point_dt_s, np.float32),
        float(device.rolling_radius_m),
        float(device.sensor_offset_m),
        float(options.max_range_m),
        float(options.lateral_m),
        float(options.window_m),
        int(options.candidates_per_side),
        int(options.min_points),
        float(options.max_slope),
        float(options.noise_m),
        float(options.min_span_m),
        float(options.inner_margin_m),
        math.tan(math.radians(device.dead_angle_deg / 2)),
        max(1, -(-chunk.n_beams // options.max_beams)),
    )
    return FloorLines(table)


@njit(cache=True)
def _detect(
    rng,
    ang,
    valid,
    t0,
    dt,
    r0,
    offset,
    max_range,
    lateral,
    window,
    k_side,
    min_points,
    max_slope,
    noise,
    min_span,
    inner_margin,
    dead_tan,
    stride,
):
    n_prof, n_beam = rng.shape
    out = np.zeros((n_prof, 2, 2 * k_side, 7))
    au = np.empty(n_beam)
    # the returns of one profile, bucketed by half and side of the axis in one pass
    counts = np.zeros(4, np.int64)
    gx = np.empty((4, n_beam))
    gu = np.empty((4, n_beam))
    gt = np.empty((4, n_beam))
    for p in range(n_prof):
        counts[:] = 0
        for b in range(0, n_beam, stride):
            if not valid[p, b]:
                continue
            r = rng[p, b]
            if r > max_range:
                continue
            a = ang[p, b]
            x = r * np.sin(a)
            if abs(x) > lateral:
                continue
            u = r * np.cos(a) + offset
            if abs(u) < r0 - 0.01:
                continue
            g = 2 * (1 if a >= 0.0 else 0) + (1 if u > 0.0 else 0)
            k = counts[g]
            gx[g, k] = x
            gu[g, k] = u
            gt[g, k] = t0[p] + dt[p, b]
            counts[g] = k + 1
        for g in range(4):
            n = counts[g]
            if n < min_points:
                continue
            half, side = g // 2, g % 2
            for i in range(n):
                au[i] = abs(gu[g, i])
            order = np.argsort(au[:n])
            sa = au[:n][order]
            sx = gx[g, :n][order]
            su = gu[g, :n][order]
            st = gt[g, :n][order]
            _candidates(
                sa,
                sx,
                su,
                st,
                window,
                k_side,
                min_points,
                max_slope,
                noise,
                min_span,
                inner_margin,
                dead_tan,
                offset,
                side == 1,
                out[p, half, side * k_side : (side + 1) * k_side],
            )
    return out


@njit(cache=True)
def _candidates(
    sa,
    sx,
    su,
    st,
    window,
    k_side,
    min_points,
    max_slope,
    noise,
    min_span,
    inner_margin,
    dead_tan,
    offset,
    zenith_side,
    slots,
):
    n = sa.size
    count = np.empty(n, np.int64)
    j = 0
    for i in range(n):  # returns in [sa[i], sa[i] + window]
        if j < i:
            j = i
        while j + 1 < n and sa[j + 1] <= sa[i] + window:
            j += 1
        count[i] = j - i + 1
    free = np.ones(n, np.bool_)
    filled = 0
    for _ in range(k_side):
        best, best_i = 0, -1
        for i in range(n):
            if free[i] and count[i] > best:
                best, best_i = count[i], i
        if best_i < 0 or best < min_points:
            break
        lo = sa[best_i]
        hi = lo + window
        for i in range(n):  # suppress windows that overlap this one (a window apart)
            if sa[i] > lo - window and sa[i] < hi + window:
                free[i] = False
        if _fit_line(
            sa, sx, su, st, lo, hi, window, min_points, max_slope, noise, min_span, slots[filled]
        ):
            # The floor passes under the wheel: its line reaches the innermost X the scanner
            # sees at that height (X = 0 on the zenith side, the dead angle's edge below the
            # axis). A face across the path (a door recess, a pillar) is a line of constant u
            # too, but beside the track.
            z = abs(slots[filled, 0] - offset)
            inner = 0.0 if zenith_side else z * dead_tan
            if slots[filled, 6] <= inner + inner_margin:
                filled += 1
            else:
                slots[filled, :] = 0.0


@njit(cache=True)
def _fit_line(sa, sx, su, st, lo, hi, window, min_points, max_slope, noise, min_span, slot):
    """Least-squares u = u0 + m X through the returns of [lo, hi], clipped at 3 sigma and
    refitted twice over the returns near the line. False if too few, or spanning less than
    ``min_span`` of X (a wall, a post: lines of constant X cross every window)."""
    n = sa.size
    inlier = np.zeros(n, np.bool_)
    for i in range(n):
        inlier[i] = sa[i] >= lo and sa[i] <= hi
    u0, m, sig = 0.0, 0.0, 0.0
    for it in range(3):
        k = 0
        mx = 0.0
        mu = 0.0
        for i in range(n):
            if inlier[i]:
                k += 1
                mx += sx[i]
                mu += su[i]
        if k < min_points:
            return False
        mx /= k
        mu /= k
        sxx = 0.0
        sxu = 0.0
        for i in range(n):
            if inlier[i]:
                sxx += (sx[i] - mx) ** 2
                sxu += (sx[i] - mx) * (su[i] - mu)
        m = sxu / sxx if sxx > 1e-6 * k else 0.0
        if abs(m) > max_slope:
            m = 0.0
        u0 = mu - m * mx
        ss = 0.0
        for i in range(n):
            if inlier[i]:
                ss += (su[i] - u0 - m * sx[i]) ** 2
        sig = np.sqrt(ss / max(k - 2, 1))
        if it == 2:
            break
        gate = 3.0 * max(sig, noise)
        for i in range(n):
            inlier[i] = abs(su[i] - u0 - m * sx[i]) <= gate
    k = 0
    tsum = 0.0
    ax = np.empty(n)
    for i in range(n):
        if inlier[i]:
            ax[k] = abs(sx[i])
            k += 1
            tsum += st[i]
    if k < min_points:
        return False
    # the extent of the bulk of the returns: a wall's returns at one X and a few stray returns
    # elsewhere are no line, so the middle half of them (25th to 75th percentile of |X|) must
    # span half of min_span, as an even spread along min_span does
    ax = np.sort(ax[:k])
    if ax[int(0.75 * (k - 1) + 0.5)] - ax[int(0.25 * (k - 1))] < 0.5 * min_span:
        return False
    xmin, xmax = ax[int(0.1 * (k - 1))], ax[int(0.9 * (k - 1) + 0.5)]
    slot[0] = u0
    slot[1] = m
    slot[2] = k
    slot[3] = sig
    slot[4] = tsum / k
    slot[5] = xmax - xmin
    slot[6] = xmin
    return True
