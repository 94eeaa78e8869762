"""Compiled inner loops (numba) of the cloud pass's per-point steps.

The paper's sin(theta) score (Sec. 3.3) is a running sum that resets on every accepted point:
each decision depends on the one before, so it cannot be vectorised, and a Python loop runs at
~2-4 M points/s, which for an hour-long capture (2.9 billion points) is a quarter of an hour.
numba compiles the loop once (cached on disk) and runs it at ~300 M points/s. Eq. 8 per point
(:func:`eq8_per_point`) is one parallel pass over the profiles instead of numpy's dozen
full-size temporaries (2.4x, ``benchmarks/results/place.md``).

No kernel of the package releases the GIL (``nogil``): with it released, the CLI's SIGTERM and
SIGINT handlers ran inside the compiled call and ended it in a SystemError or a segmentation
fault (found by tests/io/test_atomic.py). A parallel kernel's threads are numba's own, inside
the one call; the caller (the main thread) holds the GIL throughout.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True)
def _sin_score(s: np.ndarray, limit: float, clamped: bool, total: float, started: bool):
    keep = np.empty(s.size, np.bool_)
    for i in range(s.size):
        if started:
            total = (total if total < limit else 0.0) + s[i]
            if clamped and total < 0.0:
                total = 0.0
        else:  # the first point: S = its own value (itertools.accumulate's first element)
            total = s[i]
            started = True
        keep[i] = total >= limit
    return keep, total


def sin_score_keep(
    s: np.ndarray, limit: float, *, clamped: bool, total: float | None = None
) -> tuple[np.ndarray, float]:
    """Keep mask of the cumulative score over ``s`` (in time order) and S after the last point.

    S_i = (S_{i-1} if S_{i-1} < limit else 0) + s_i (clamped at 0 when ``clamped``); point i is
    kept when S_i >= limit. ``total``: S before the first value (None: the first value starts S).
    """
    values = np.ascontiguousarray(s, dtype=np.float64)
    keep, end = _sin_score(
        values,
        float(limit),
        bool(clamped),
        0.0 if total is None else float(total),
        total is not None,
    )
    return keep, float(end)


# ---------------------------------------------------------------------------- Eq. 8 per point
# The cloud pass places every valid beam (24 M for 30 s at full resolution). In numpy that is
# a dozen full-size temporaries (the mask's gathers, X and Z, the times, theta, sin and cos,
# the three coordinates); here one parallel pass over the profiles computes each point in
# registers, with numpy's operations in numpy's order, so every coordinate is the same float.


@njit(cache=True)
def _interp_extrapolated(t, xp, fp, slope0, slope1):
    """:meth:`vilma_opt.model.ThetaSeries.interpolate` at one time: ``np.interp`` (numpy's
    arithmetic and its special cases) inside, the end slopes outside."""
    n = xp.size
    if n == 1:  # numpy: fp[0] for every t, NaN included
        return fp[0]
    if t != t:
        return t
    if t < xp[0]:
        return fp[0] + slope0 * (t - xp[0])
    if t > xp[n - 1]:
        return fp[n - 1] + slope1 * (t - xp[n - 1])
    if t == xp[n - 1]:
        return fp[n - 1]
    lo, hi = 0, n - 1  # xp[lo] <= t < xp[hi]
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if xp[mid] <= t:
            lo = mid
        else:
            hi = mid
    if xp[lo] == t:
        return fp[lo]
    slope = (fp[lo + 1] - fp[lo]) / (xp[lo + 1] - xp[lo])
    value = slope * (t - xp[lo]) + fp[lo]
    if value != value:  # numpy's fallbacks for a non-finite slope
        value = slope * (t - xp[lo + 1]) + fp[lo + 1]
        if value != value and fp[lo] == fp[lo + 1]:
            value = fp[lo]
    return value


@njit(cache=True, parallel=True)
def _eq8_per_point(
    range_m, angle, valid, intensity, profile_t, point_dt, xp, fp, slope0, slope1, consts
):
    n_rows, n_cols = valid.shape
    counts = np.zeros(n_rows + 1, np.int64)
    for p in prange(n_rows):
        c = 0
        for b in range(n_cols):
            if valid[p, b]:
                c += 1
        counts[p + 1] = c
    starts = np.cumsum(counts)
    n = starts[n_rows]
    xyz = np.empty((n, 3))
    t_s = np.empty(n)
    inten = np.empty(n, np.float32)
    rows = np.empty(n, np.int64)
    cols = np.empty(n, np.int32)
    r0, offset, cos_psi, sin_psi, tilted = consts[0], consts[1], consts[2], consts[3], consts[4]
    for p in prange(n_rows):
        k = starts[p]
        for b in range(n_cols):
            if not valid[p, b]:
                continue
            r = range_m[p, b]
            a = angle[p, b]
            x_m = r * np.sin(a)
            z_m = r * np.cos(a)
            t = profile_t[p] + np.float64(point_dt[p, b])
            th = _interp_extrapolated(t, xp, fp, slope0, slope1)
            s = np.sin(th)
            c = np.cos(th)
            y = s * z_m + (r0 * th + offset * s)
            z = c * z_m + (r0 + offset * c)
            if tilted != 0.0:
                y_wheel = sin_psi * x_m
                y = y + c * y_wheel
                z = z - s * y_wheel
                xyz[k, 0] = cos_psi * x_m
            else:
                xyz[k, 0] = x_m
            xyz[k, 1] = y
            xyz[k, 2] = z
            t_s[k] = t
            inten[k] = intensity[p, b]
            rows[k] = p
            cols[k] = b
            k += 1
    return xyz, t_s, inten, rows, cols


def eq8_per_point(capture, rows: slice, theta, r0: float, offset: float, psi_rad: float):
    """Every valid beam of the profiles ``rows`` of ``capture`` placed by Eq. 8 at theta of
    its own time: ``(xyz, t_s, intensity, rows, cols)`` in the order of
    ``np.nonzero(capture.valid[rows])`` (rows counted from the slice's start).

    Equal, float for float, to :func:`vilma_opt.reconstruct.place_beams` with the per-point
    Eq. 8 (``sensor_to_world(X, Z, theta.interpolate(t))``), as tests/test_reconstruct.py
    checks: the same operations in the same order, no fused multiply-add.
    """
    xp, fp = theta.t_s, theta.theta_rad
    slope0 = slope1 = 0.0
    if xp.size >= 2:
        slope0 = (fp[1] - fp[0]) / (xp[1] - xp[0])
        slope1 = (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
    consts = np.array([r0, offset, math.cos(psi_rad), math.sin(psi_rad), float(psi_rad != 0.0)])
    return _eq8_per_point(
        _frozen(capture.range_m[rows], np.float64),
        _frozen(capture.angle_rad[rows], np.float64),
        _frozen(capture.valid[rows], np.bool_),
        _frozen(capture.intensity[rows], np.float32),
        _frozen(capture.profile_t_s[rows], np.float64),
        _frozen(capture.point_dt_s[rows], np.float32),
        _frozen(xp, np.float64),
        _frozen(fp, np.float64),
        float(slope0),
        float(slope1),
        _frozen(consts, np.float64),
    )


def _frozen(a: np.ndarray, dtype) -> np.ndarray:
    """A read-only C-contiguous view (a copy only if needed): numba compiles one version per
    array flag, and the run must find the one :func:`vilma_opt.run.kernels.warm_up` loaded."""
    view = np.ascontiguousarray(a, dtype=dtype).view()
    view.flags.writeable = False
    return view
