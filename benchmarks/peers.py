"""Peers of the refinement: the smoothers a practitioner would put on the paper's theta instead.

Each peer takes what a user of the paper's method has, one raw theta per profile at the profile
instants (:attr:`~vilma_opt.estimate.ThetaEstimate.raw_theta_rad`, Eq. 7 with phase tracking,
NaN where the profile saw no floor, at :meth:`~vilma_opt.model.Capture.zenith_t_s`), smooths it
and returns a monotone :class:`~vilma_opt.model.ThetaSeries` at every instant. The benchmarks
(``benchmarks/run.py``) hold them against :func:`~vilma_opt.refine.refine_theta`.

Every peer is tuned by one fixed rule, the same for every capture and never fitted to a truth:

* the noise level ``noise_rad`` of the samples is measured from the data
  (:func:`robust_noise_rad`: the median absolute third difference of consecutive samples, which
  a smooth motion does not reach);
* the smoothness is physical: the wheel's angular jerk is about ``jerk_scale_rad_s3`` (a push
  raises the acceleration by ~10 rad/s^2 within ~0.2 s, 50-100 rad/s^3; an off-centre mass
  swings it by ~1.5 rad/s^2 at ~4 rad/s, ~6 rad/s^3), or the acceleration about
  ``accel_scale_rad_s2`` for the l1 trend filter, whose penalty is on slope changes;
* or, for the smoothing spline, generalised cross-validation (scipy's own choice of ``lam``).

Each output ends with the monotone clamp (a running maximum), so every peer returns a valid,
non-decreasing theta(t): the wheel never rolls back.

References: Eilers, "A perfect smoother", Anal. Chem. 75 (2003) 3631 (Whittaker-Eilers);
Rauch, Tung, Striebel, AIAA J. 3 (1965) 1445 (RTS smoother); Kim, Koh, Boyd, Gorinevsky,
"l1 trend filtering", SIAM Rev. 51 (2009) 339, as implemented by the PyPI package
``trendfilter`` (cvxpy); Wahba, *Spline models for observational data* (1990) (GCV).
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
from scipy.linalg import solveh_banded

from vilma_opt.errors import DataError
from vilma_opt.model import ThetaSeries
from vilma_opt.numerics import third_difference_matrix

JERK_SCALE_RAD_S3 = 100.0
ACCEL_SCALE_RAD_S2 = 2.0
_MIN_NOISE_RAD = 1e-4


def _samples(
    t_s: np.ndarray, theta_rad: np.ndarray, need: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, theta, seen): checked float arrays and the mask of observed (finite) samples."""
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(theta_rad, dtype=np.float64)
    if t.ndim != 1 or t.shape != y.shape:
        raise DataError(f"peers need (P,) times and (P,) theta values, got {t.shape} and {y.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise DataError("peer input times must be finite and strictly increasing")
    seen = np.isfinite(y)
    if seen.sum() < need:
        raise DataError(f"{int(seen.sum())} observed theta samples; this smoother needs {need}")
    return t, y, seen


def monotone_clamp(theta_rad: np.ndarray) -> np.ndarray:
    """The running maximum: the smallest change that makes a series non-decreasing from its
    start."""
    return np.maximum.accumulate(np.asarray(theta_rad, dtype=np.float64))


def robust_noise_rad(theta_rad: np.ndarray) -> float:
    """White-noise level of a smooth series' observed samples, from their third differences.

    ``1.4826 * median|D3 y| / sqrt(20)`` (a third difference of white noise has variance
    20 sigma^2; the median ignores the few jumps), floored at 0.1 mrad.
    """
    y = np.asarray(theta_rad, dtype=np.float64)
    y = y[np.isfinite(y)]
    if y.size < 8:
        return _MIN_NOISE_RAD
    d3 = np.diff(y, 3)
    return max(float(1.4826 * np.median(np.abs(d3)) / np.sqrt(20.0)), _MIN_NOISE_RAD)


def isotonic_spline(
    t_s: np.ndarray, theta_rad: np.ndarray, *, lam: float | None = None
) -> ThetaSeries:
    """Isotonic regression of the observed samples, then a cubic smoothing spline.

    The least-squares monotone fit (``scipy.optimize.isotonic_regression``, pool adjacent
    violators) replaces the paper's running maximum; ``scipy.interpolate.make_smoothing_spline``
    then smooths its steps, with ``lam`` chosen by generalised cross-validation unless given.
    The spline is evaluated at every instant (it bridges the no-floor profiles) and clamped.
    """
    from scipy.interpolate import make_smoothing_spline
    from scipy.optimize import isotonic_regression

    t, y, seen = _samples(t_s, theta_rad, need=5)
    mono = isotonic_regression(y[seen], increasing=True).x
    spline = make_smoothing_spline(t[seen], mono, lam=lam)
    return ThetaSeries(t_s=t, theta_rad=monotone_clamp(spline(t)))


def whittaker_monotone(
    t_s: np.ndarray,
    theta_rad: np.ndarray,
    *,
    jerk_scale_rad_s3: float = JERK_SCALE_RAD_S3,
    noise_rad: float | None = None,
) -> ThetaSeries:
    """Whittaker-Eilers smoother with a jerk penalty, then the monotone clamp.

    Minimises ``sum_i w_i (y_i - z_i)^2 / noise^2 + sum_k (jerk_k(z) / jerk_scale)^2`` with
    ``jerk_k`` the third divided difference at the real instants (rad/s^3, the refinement's own
    prior, :func:`~vilma_opt.numerics.third_difference_matrix`) and ``w_i = 0`` where no
    floor was seen. One banded SPD solve, O(P). ``noise_rad`` defaults to
    :func:`robust_noise_rad` of the samples.
    """
    t, y, seen = _samples(t_s, theta_rad, need=4)
    noise = robust_noise_rad(y) if noise_rad is None else float(noise_rad)
    D3 = third_difference_matrix(t) / jerk_scale_rad_s3
    w = seen / noise**2
    A = (D3.T @ D3 + sp.diags(w)).tocsr()
    rhs = w * np.where(seen, y, 0.0)
    z = solveh_banded(_upper_bands(A, 3), rhs, check_finite=False)
    return ThetaSeries(t_s=t, theta_rad=monotone_clamp(z))


def _upper_bands(A: sp.spmatrix, width: int) -> np.ndarray:
    """Upper banded storage of a symmetric matrix for ``scipy.linalg.solveh_banded``."""
    n = A.shape[0]
    bands = np.zeros((width + 1, n))
    for k in range(width + 1):
        bands[width - k, k:] = A.diagonal(k)
    return bands


def rts_constant_acceleration(
    t_s: np.ndarray,
    theta_rad: np.ndarray,
    *,
    jerk_scale_rad_s3: float = JERK_SCALE_RAD_S3,
    noise_rad: float | None = None,
) -> ThetaSeries:
    """Kalman filter and Rauch-Tung-Striebel smoother, constant-acceleration (white-jerk) model.

    State (theta, omega, alpha); the jerk is white with spectral density
    ``q = jerk_scale^2 * dt_median`` (rad^2/s^5: a jerk of ``jerk_scale`` per profile step, the
    Whittaker peer's prior), the measurement is theta with variance ``noise_rad^2``; profiles
    without a floor are prediction-only steps. The filter starts from the first sample at rest
    with a wide prior on speed and acceleration. Exact on a noise-free constant-acceleration
    signal (the model's own).
    """
    t, y, seen = _samples(t_s, theta_rad, need=3)
    noise = robust_noise_rad(y) if noise_rad is None else float(noise_rad)
    q = jerk_scale_rad_s3**2 * float(np.median(np.diff(t))) if t.size > 1 else 1.0
    mean, _cov = _rts(t, np.where(seen, y, np.nan), q, noise**2)
    return ThetaSeries(t_s=t, theta_rad=monotone_clamp(mean[:, 0]))


def _transition(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    Q = q * np.array(
        [
            [dt**5 / 20, dt**4 / 8, dt**3 / 6],
            [dt**4 / 8, dt**3 / 3, dt**2 / 2],
            [dt**3 / 6, dt**2 / 2, dt],
        ]
    )
    return F, Q


def _rts(t: np.ndarray, y: np.ndarray, q: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward Kalman filter, backward RTS pass; y NaN = no measurement.

    Returns (P, 3), (P, 3, 3)."""
    n = t.size
    first = int(np.argmax(np.isfinite(y)))
    m_f = np.zeros((n, 3))
    P_f = np.zeros((n, 3, 3))
    m = np.array([y[first], 0.0, 0.0])
    P = np.diag([r, 1e2, 1e4])  # speed within ~10 rad/s, acceleration ~100 rad/s^2
    steps = np.diff(t, prepend=t[0])
    # Most captures have one profile period: cache F and Q by step length.
    cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    for k in range(n):
        if k:
            dt = float(steps[k])
            key = round(dt, 12)
            if key not in cache:
                cache[key] = _transition(dt, q)
            F, Q = cache[key]
            m = F @ m
            P = F @ P @ F.T + Q
        if np.isfinite(y[k]):
            s = P[0, 0] + r
            gain = P[:, 0] / s
            m = m + gain * (y[k] - m[0])
            P = P - np.outer(gain, P[0, :])
        m_f[k], P_f[k] = m, P
    m_s, P_s = m_f.copy(), P_f.copy()
    for k in range(n - 2, -1, -1):
        F, Q = cache.get(round(float(steps[k + 1]), 12)) or _transition(float(steps[k + 1]), q)
        P_pred = F @ P_f[k] @ F.T + Q
        G = np.linalg.solve(P_pred, F @ P_f[k]).T  # P_f F^T P_pred^-1 (P_pred symmetric)
        m_s[k] = m_f[k] + G @ (m_s[k + 1] - F @ m_f[k])
        P_s[k] = P_f[k] + G @ (P_s[k + 1] - P_pred) @ G.T
    return m_s, P_s


def l1_trend_filter(
    t_s: np.ndarray,
    theta_rad: np.ndarray,
    *,
    accel_scale_rad_s2: float = ACCEL_SCALE_RAD_S2,
    noise_rad: float | None = None,
    solver: str | None = None,
) -> ThetaSeries:
    """Monotone l1 trend filter of the PyPI package ``trendfilter`` (cvxpy, Clarabel).

    ``trend_filter(t, y, y_err, alpha_2, l_norm=1, monotonic=True)`` minimises
    ``sum huber(isig (z - y)) + alpha_2 * sum |slope_{k+1} - slope_k|`` subject to a
    non-negative slope: a piecewise-linear theta, the closest published equivalent of the
    refinement's monotone robust problem (with an l1 penalty on the second instead of the third
    derivative). ``isig = 1 / sqrt(buff^2 + y_err^2)`` with the package's own
    ``buff = 0.01 * median|y|``; ``alpha_2`` is set so that the problem is the MAP fit of
    Gaussian noise ``noise_rad`` and Laplace slope changes of scale ``accel_scale * dt``:
    ``alpha_2 = 2 mean(isig^2) noise^2 / (accel_scale dt)``. Missing samples are filled by
    linear interpolation with ``y_err = 1000 noise`` (no weight). Needs ``pip install
    trendfilter`` (the ``bench`` extra).
    """
    trend_filter = _import_trend_filter()
    t, y, seen = _samples(t_s, theta_rad, need=3)
    noise = robust_noise_rad(y) if noise_rad is None else float(noise_rad)
    filled = np.interp(t, t[seen], y[seen])
    y_err = np.where(seen, noise, 1e3 * noise)
    buff = 0.01 * np.median(np.abs(filled))
    isig2 = 1.0 / (buff**2 + y_err[seen] ** 2)
    dt = float(np.median(np.diff(t)))
    alpha = 2.0 * float(np.mean(isig2)) * noise**2 / (accel_scale_rad_s2 * dt)
    kwargs = {} if solver is None else {"solver": solver}
    fit = trend_filter(t, filled, y_err=y_err, alpha_2=alpha, l_norm=1, monotonic=True, **kwargs)
    z = np.asarray(fit["y_fit"], dtype=np.float64)
    if z.shape != t.shape or not np.all(np.isfinite(z)):
        raise DataError("the l1 trend filter's solver returned no solution")
    return ThetaSeries(t_s=t, theta_rad=monotone_clamp(z))


def _import_trend_filter() -> Callable[..., dict]:
    """``trendfilter.trend_filter``, imported lazily.

    trendfilter 0.3.2's ``__init__`` imports its bokeh plotting, whose theme is read from
    ``bokeh_theme.yaml`` in the *current directory* (the file is not shipped), so a plain import
    fails anywhere else. A stand-in for that one plotting module lets the solver import.
    """
    name = "trendfilter.bokeh_theme"
    if name not in sys.modules and "trendfilter" not in sys.modules:
        sys.modules[name] = types.ModuleType(name)
    try:
        from trendfilter import trend_filter
    except ImportError as exc:
        raise ImportError(
            "the l1 trend filter peer needs the trendfilter package: pip install -e '.[bench]'"
        ) from exc
    return trend_filter


PEERS: dict[str, Callable[..., ThetaSeries]] = {
    "isotonic + spline (GCV)": isotonic_spline,
    "Whittaker-Eilers + clamp": whittaker_monotone,
    "RTS const. accel. + clamp": rts_constant_acceleration,
    "l1 trend filter (trendfilter)": l1_trend_filter,
}
