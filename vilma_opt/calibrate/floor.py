"""The device's geometry from the floor: R0, R1 and the scanner's mounting angles, jointly with
corrections to theta, by Gauss-Newton over the floor returns of a capture.

A floor return at reported angle a and range r is, in the scanner body frame (the mounting
convention of :class:`~vilma_opt.config.DeviceConfig`), ``r (sin(a+d) cos(p), sin(a+d) sin(p),
cos(a+d))`` with d the zenith offset and p the scan plane's tilt about the zenith; rolled to
the world by theta about the axle (the simulator's ``Rx(-theta)``), its height above a flat
floor is

    h = R0 + (R0 - R1) cos(theta) + z cos(theta) - y sin(theta) - b x,

zero on the floor (b: the floor's cross slope, a nuisance). What carries each parameter:

- **R0 and R1** from the floor's distance where it is extreme: at theta = 0 the scanner is
  ``2 R0 - R1`` above the floor, at theta = pi (upside down) ``R1``. There the distance is flat
  in theta, so no error of theta can imitate a wrong radius; elsewhere a wrong radius is
  absorbed by theta, which is why theta has its own corrections in the fit.
- **The zenith offset** from the floor line's slope in (X, Z), the same at every theta.
- **The plane's tilt** from the slope's part that grows as tan(theta), away from 0 and pi.
- **The cross slope** from the slope's part that changes sign with cos(theta).

Theta is not taken as known: the capture is cut into windows of 30 deg of theta (one centred
on every multiple of 30 deg, so on 0 and pi), and in each window theta is the refined theta
plus a quadratic in theta (three unknowns a window, with a weak prior), solved with the device
parameters and eliminated window by window (Schur complement). The refine then runs again
with the calibrated device (:func:`vilma_opt.run.calibrate.calibrate_source`), so theta and the
device end up consistent: the alternation of two exact minimisations of one cost.

The weights are one over each height's variance (the range noise along the beam, scaled by
the beam's vertical share, and the floor's flatness), with robust clipping of the rest. Each
parameter's sigma is the larger of the cluster-robust (sandwich) one, clustered by profile (a
profile's returns share its theta error and its patch of floor, so they are not independent),
and the model's scaled by the residuals' own variance. What carried a parameter: the share of
its information lost without each class of windows (exact: the windows' eliminated
informations add).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import CalibrateConfig, DeviceConfig, RefineConfig
from ..model import CaptureSource, ThetaSeries, as_source, iter_chunks

PARAMS = ("rolling_radius", "ptf_floor_distance", "zenith_offset", "scan_plane_tilt", "floor_cross_slope")
"""The parameters, as :class:`~vilma_opt.config.CalibrationParameter` names; values in m, rad, m/m."""
R0, R1, DELTA, PSI, BANK = range(5)
_WINDOW_RAD = math.pi / 6  # windows of 30 deg centred on every multiple of 30 deg
_PRIOR = np.array([0.05, 0.2, 1.0])  # rad, rad/rad, rad/rad^2: weak priors on theta's correction


@dataclass(frozen=True)
class FloorFitOptions:
    """How floor returns are chosen and how the fit is guarded (:meth:`from_config`)."""

    gate_m: float = 0.05  # |height| under the start geometry and theta
    max_range_m: float = 0.8  # of the floor along the beam: farther returns graze it, and
    # clutter on the floor (skirting, cables) enters the gate
    points_per_profile: int = 96  # floor returns kept per profile, evenly over the beams
    min_window_points: int = 40
    clip_sigmas: float = 3.0
    iterations: int = 8
    # A parameter is estimated only where its sigma would be below this; otherwise it keeps the
    # nominal value and the fit says why.
    max_sigma: tuple[float, ...] = (2.0e-4, 2.0e-4, math.radians(0.02), math.radians(0.02), 1e-3)
    min_extreme_windows: int = 2  # windows at theta ~ 0 and at theta ~ pi each, for R0 and R1
    range_noise_m: float = 0.002  # along the beam: a height error g * this (g: the beam's
    floor_flatness_m: float = 0.001  # vertical share), plus the floor's own, in quadrature

    @classmethod
    def from_config(
        cls, cfg: CalibrateConfig, refine: RefineConfig | None = None
    ) -> FloorFitOptions:
        radius = cfg.max_sigma_radius_mm * 1e-3
        angle = math.radians(cfg.max_sigma_angle_deg)
        return cls(
            gate_m=cfg.floor_gate_m,
            max_range_m=cfg.max_floor_range_m,
            points_per_profile=cfg.points_per_profile,
            max_sigma=(radius, radius, angle, angle, 1e-3),
            **(
                {"range_noise_m": refine.range_noise_m, "floor_flatness_m": refine.floor_flatness_m}
                if refine is not None
                else {}
            ),
        )


@dataclass(frozen=True, eq=False)
class FloorPoints:
    """Floor returns of a capture, raw (the scanner's own angles), with theta's guess."""

    range_m: np.ndarray
    angle_rad: np.ndarray  # as reported by the scanner (no mounting correction)
    t_s: np.ndarray
    profile: np.ndarray
    theta_rad: np.ndarray  # the refined theta at the return's instant

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass(frozen=True, eq=False)
class FloorFit:
    """What the floor says about the device: estimates, sigmas, and which windows carried them."""

    values: np.ndarray  # (5,) in PARAMS order, SI units (nominal where not estimated)
    sigma: np.ndarray  # (5,) one-sigma (module docstring); NaN where not estimated
    estimated: np.ndarray  # (5,) bool
    reasons: dict[str, str]  # why a parameter kept its nominal value
    nominal: np.ndarray  # (5,)
    share: dict[str, dict[str, float]]  # parameter -> window class -> share of its information
    n_points: int
    n_windows: dict[str, int]  # window class -> count
    residual_rms_m: float
    theta_correction_rms_rad: float
    iterations: int
    notes: list[str] = field(default_factory=list)

    def device(self, base: DeviceConfig) -> DeviceConfig:
        """``base`` with the estimated parameters (the cross slope is the floor's, not kept)."""
        v = self.values
        return base.model_copy(
            update={
                "distance_per_turn_m": float(2.0 * math.pi * v[R0]),
                "ptf_floor_distance_m": float(v[R1]),
                "zenith_offset_deg": float(math.degrees(v[DELTA])),
                "scan_plane_tilt_deg": float(math.degrees(v[PSI])),
            }
        )

    def report(self) -> dict[str, Any]:
        """Each parameter in the units of its [device] key, with its sigma and what carried it."""
        out: dict[str, Any] = {}
        for i, p in enumerate(PARAMS):
            name, k = REPORT_UNITS[p]
            entry: dict[str, Any] = {
                "value": float(self.values[i] * k),
                "nominal": float(self.nominal[i] * k),
                "change": float((self.values[i] - self.nominal[i]) * k),
                "sigma": float(self.sigma[i] * k) if self.estimated[i] else None,
                "estimated": bool(self.estimated[i]),
                "carried_by": {c: round(v, 4) for c, v in self.share.get(p, {}).items()},
            }
            if p in self.reasons:
                entry["not_estimated"] = self.reasons[p]
            out[name] = entry
        out["floor_points"] = self.n_points
        out["windows"] = self.n_windows
        out["residual_rms_mm"] = self.residual_rms_m * 1e3
        out["theta_correction_rms_mrad"] = self.theta_correction_rms_rad * 1e3
        out["gauss_newton_steps"] = self.iterations
        if self.notes:
            out["notes"] = list(self.notes)
        return out


REPORT_UNITS = {
    "rolling_radius": ("R0_mm", 1e3),
    "ptf_floor_distance": ("R1_mm", 1e3),
    "zenith_offset": ("zenith_offset_deg", 180 / math.pi),
    "scan_plane_tilt": ("scan_plane_tilt_deg", 180 / math.pi),
    "floor_cross_slope": ("floor_cross_slope", 1.0),
}


def nominal_values(device: DeviceConfig) -> np.ndarray:
    return np.array(
        [
            device.rolling_radius_m,
            device.ptf_floor_distance_m,
            math.radians(device.zenith_offset_deg),
            math.radians(device.scan_plane_tilt_deg),
            0.0,
        ]
    )


def _raw_device(device: DeviceConfig) -> DeviceConfig:
    """``device`` without its mounting angles: the beams as the scanner reported them."""
    return device.model_copy(update={"zenith_offset_deg": 0.0, "scan_plane_tilt_deg": 0.0})


def _height_terms(values, a, theta):
    """(h0, g): the scanner's height above the floor and each beam's dh/dr, so that a return at
    range r is ``h0 + r g`` above the floor (see :func:`_model`)."""
    r0, r1, d, p, b = (float(v) for v in values)
    ad = a + d
    sa, ca = np.sin(ad), np.cos(ad)
    c, s = np.cos(theta), np.sin(theta)
    h0 = r0 + (r0 - r1) * c
    g = ca * c - sa * math.sin(p) * s - b * sa * math.cos(p)
    return h0, g


def vertical_share(values: np.ndarray, a: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """g = dh/dr of each beam: how much of a range error becomes a height error."""
    return _height_terms(values, a, theta)[1]


def heights(values: np.ndarray, pts: FloorPoints, theta: np.ndarray) -> np.ndarray:
    """World height of each return under ``values`` (PARAMS order) and ``theta``."""
    return _model(values, pts.range_m, pts.angle_rad, theta, jacobian=False)[0]


def _model(values, r, a, theta, *, jacobian: bool):
    """Height ``h`` of each return, and (``jacobian``) its derivatives by the device parameters
    and by theta, taken at the floor's own range along the beam, not the measured one.

    ``h = h0 + r g`` is linear in the range (``h0`` the scanner's height, ``g`` the beam's
    vertical share), so ``h = g (r - r_floor)`` with ``r_floor = -h0 / g``: the range residual,
    weighted by ``g``. Differentiating the model's ``r_floor`` with the weight held (rather
    than ``h`` with the measured ``r`` in it) keeps the range noise out of the Jacobian: with
    it in, the noise correlates with the theta corrections' columns (errors in variables) and
    pulls R0 and R1 down by ~0.03 mm at 2 mm range noise, growing as its square.
    """
    h0, g = _height_terms(values, a, theta)
    h = h0 + r * g
    if not jacobian:
        return h, None, None
    r0, r1, d, p, b = (float(v) for v in values)
    ad = a + d
    sa, ca = np.sin(ad), np.cos(ad)
    cp, sp = math.cos(p), math.sin(p)
    c, s = np.cos(theta), np.sin(theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        rf = np.where(g < 0, -h0 / g, r)
    x, z = rf * sa, rf * ca
    y = x * sp
    jg = np.empty((h.size, 5))
    jg[:, R0] = 1.0 + c
    jg[:, R1] = -c
    jg[:, DELTA] = -x * c - z * sp * s - b * z * cp
    jg[:, PSI] = -x * cp * s + b * x * sp
    jg[:, BANK] = -x * cp
    dtheta = -(r0 - r1 + z) * s - y * c
    return h, jg, dtheta


def collect_floor_points(
    source: CaptureSource,
    theta: ThetaSeries,
    device: DeviceConfig,
    options: FloorFitOptions = FloorFitOptions(),
    *,
    chunk_profiles: int = 1024,
) -> FloorPoints:
    """The returns within ``gate_m`` of the floor under ``theta`` and ``device`` (its mount
    included), at most ``points_per_profile`` of each profile, evenly over its floor beams."""
    source = as_source(source)
    values = nominal_values(device)
    raw = _raw_device(device)
    parts: list[tuple[np.ndarray, ...]] = []
    k = options.points_per_profile
    for a0, chunk in iter_chunks(source, chunk_profiles, device=raw):
        t = chunk.point_t_s()
        rows, cols = np.nonzero(chunk.valid)
        if rows.size == 0:
            continue
        r = chunk.range_m[rows, cols]
        ang = chunk.angle_rad[rows, cols]
        tt = t[rows, cols]
        th = theta.interpolate(tt)
        # The range cut is on the range the floor would have along the beam, not on the
        # measured one: a cut on a noisy range keeps the short draws near the cut, which would
        # lift the floor by a few hundredths of a millimetre.
        h0, slope = _height_terms(values, ang, th)  # the scanner's height, dh / dr
        with np.errstate(divide="ignore", invalid="ignore"):
            r_floor = np.where(slope < 0, -h0 / slope, np.inf)
        h = h0 + r * slope
        near = (np.abs(h) < options.gate_m) & (r_floor <= options.max_range_m)
        rows, r, ang, tt, th = rows[near], r[near], ang[near], tt[near], th[near]
        if rows.size == 0:
            continue
        # At most k per profile, evenly spread over the profile's floor returns.
        start = np.searchsorted(rows, np.arange(chunk.n_profiles))
        count = np.diff(np.append(start, rows.size))
        rank = np.arange(rows.size) - start[rows]
        step = -(-count[rows] // k)  # ceil
        keep = rank % np.maximum(step, 1) == 0
        parts.append((r[keep], ang[keep], tt[keep], rows[keep] + a0, th[keep]))
    if not parts:
        empty = np.zeros(0)
        return FloorPoints(empty, empty, empty, np.zeros(0, np.int64), empty)
    cat = [np.concatenate(p) for p in zip(*parts)]
    return FloorPoints(cat[0], cat[1], cat[2], cat[3].astype(np.int64), cat[4])


def _window_class(centre_rad: np.ndarray) -> np.ndarray:
    """0: theta ~ 0 (upright), 1: theta ~ pi (upside down), 2: between."""
    phase = np.mod(centre_rad + math.pi, 2 * math.pi) - math.pi
    out = np.full(centre_rad.shape, 2, np.int8)
    out[np.abs(phase) < 1e-9] = 0
    out[np.abs(np.abs(phase) - math.pi) < 1e-9] = 1
    return out


CLASSES = ("theta ~ 0 (2 R0 - R1)", "theta ~ pi (R1)", "between")


def fit_floor(
    pts: FloorPoints,
    device: DeviceConfig,
    options: FloorFitOptions = FloorFitOptions(),
    *,
    hold: tuple[str, ...] = (),
) -> FloorFit:
    """R0, R1, the mounting angles and the floor's cross slope from ``pts`` (see the module).

    ``hold``: parameters (PARAMS names) kept at their nominal values. A parameter the capture
    does not observe (too few passes at theta ~ 0 and pi for R0 and R1, or a sigma above
    ``options.max_sigma``) is held too, and the fit is repeated without it.
    """
    nominal = nominal_values(device)
    values = nominal.copy()
    notes: list[str] = []
    win = np.round(pts.theta_rad / _WINDOW_RAD).astype(np.int64)
    ids, inverse, counts = np.unique(win, return_inverse=True, return_counts=True)
    good = counts >= options.min_window_points
    use = good[inverse]
    centres = ids * _WINDOW_RAD
    cls = _window_class(centres)
    n_windows = {CLASSES[c]: int(np.count_nonzero(good & (cls == c))) for c in range(3)}
    free = np.array([p not in hold for p in PARAMS])
    reasons: dict[str, str] = {p: "held at the configured value" for p in hold}
    if n_windows[CLASSES[0]] < options.min_extreme_windows or n_windows[
        CLASSES[1]
    ] < options.min_extreme_windows:
        free[[R0, R1]] = False
        for p in ("rolling_radius", "ptf_floor_distance"):
            reasons[p] = (
                f"the floor was seen at theta ~ 0 in {n_windows[CLASSES[0]]} and at theta ~ pi "
                f"in {n_windows[CLASSES[1]]} passes; R0 and R1 need "
                f"{options.min_extreme_windows} of each"
            )
    if n_windows[CLASSES[0]] == 0 or n_windows[CLASSES[1]] == 0:
        # Without both phases the cross slope (sign flips with cos theta) and the zenith
        # offset (same sign) cannot be told apart: hold the floor level.
        free[BANK] = False
        notes.append("floor cross slope held at 0: the floor was not seen at both phases")
    if not use.any():
        for i, p in enumerate(PARAMS):
            free[i] = False
            reasons.setdefault(p, "no window with enough floor returns")
        return _result(values, np.full(5, np.nan), free, reasons, nominal, {}, len(pts),
                       n_windows, math.nan, math.nan, 0, notes)
    r, a, th = pts.range_m[use], pts.angle_rad[use], pts.theta_rad[use]
    w_idx = np.unique(inverse[use], return_inverse=True)[1]
    n_w = int(w_idx.max()) + 1
    wcentre = centres[np.unique(inverse[use])]
    wcls = cls[np.unique(inverse[use])]
    u = th - wcentre[w_idx]
    corr = np.zeros((n_w, 3))
    # Weights: one over each height's variance, (g sigma_r)^2 + sigma_floor^2; a return whose
    # normalised residual lies beyond clip_sigmas robust sigmas gets none (a cable, a mixed
    # pixel). The normalisation matters: near the zenith at theta ~ pi a range error is all
    # height, at grazing beams little of it, so one clip on raw heights would cut the first
    # hard and keep the second's outliers.
    var = (vertical_share(values, a, th) * options.range_noise_m) ** 2 + options.floor_flatness_m**2
    # Poses: profiles within POSE_RAD of theta of each other look at one patch of floor. A wheel
    # slowing upside down (its off-centre mass at the bottom) takes hundreds of profiles of the
    # same patch: they share its errors, so they count as one cluster in the sigmas and weigh
    # at most POSE_PROFILES profiles' worth in the fit (else one patch sets R1).
    pose, per_pose = _poses(pts.profile[use], th)
    dilute = np.maximum(per_pose / POSE_PROFILES, 1.0)  # the weight's divisor; the clip below
    # judges each residual by its noise alone (a rest's many returns would else set the scale)
    keep = np.ones(r.size, bool)
    it = 0
    for it in range(1, options.iterations + 1):
        weight = keep / (var * dilute)
        step, jg, jn, res, theta_now = _gauss_newton(
            values, corr, r, a, th, u, w_idx, n_w, weight, free
        )
        values[free] += step[0]
        corr += step[1]
        res = _model(values, r, a, theta_now + _poly(step[1], u, w_idx), jacobian=False)[0]
        z = res / np.sqrt(var)
        scale = 1.4826 * np.median(np.abs(z[keep])) if keep.any() else 1.0
        keep = np.abs(z) <= options.clip_sigmas * max(scale, 1e-6)
        if np.max(np.abs(step[0] / np.array(options.max_sigma)[free]), initial=0.0) < 1e-3 and it > 2:
            break
    # Final linearisation at the solution: sigmas, shares, guards.
    weight = keep / (var * dilute)
    _, jg, jn, res, _ = _gauss_newton(values, corr, r, a, th, u, w_idx, n_w, weight, free)
    sigma, share = _covariance(jg, jn, res, weight, w_idx, n_w, wcls, free, pose)
    est = free.copy()
    for i, p in enumerate(PARAMS):
        if est[i] and not (sigma[i] <= options.max_sigma[i]):
            est[i] = False
            reasons[p] = (
                f"sigma {sigma[i]:.3g} would exceed {options.max_sigma[i]:.3g}: the capture does "
                "not observe it well enough"
            )
    if not np.array_equal(est, free):  # refit with the unobservable ones held nominal
        again = fit_floor(
            pts, device, options, hold=tuple(p for i, p in enumerate(PARAMS) if not est[i])
        )
        again.reasons.update(reasons)
        return again
    resid_rms = float(np.sqrt(np.mean(res[keep] ** 2)))
    corr_rms = float(np.sqrt(np.mean(_poly(corr, u, w_idx) ** 2)))
    return _result(values, sigma, est, reasons, nominal, share, int(np.count_nonzero(keep)),
                   n_windows, resid_rms, corr_rms, it, notes)


POSE_RAD = 0.01  # profiles closer in theta than this see the same floor
POSE_PROFILES = 2.0  # the weight one pose can have, in profiles


def _poses(profile: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each return's pose (consecutive profiles whose mean theta stays within ``POSE_RAD``) and
    the number of profiles in it."""
    ids, inv = np.unique(profile, return_inverse=True)
    mean = np.bincount(inv, theta) / np.bincount(inv)
    pose = np.zeros(ids.size, np.int64)
    start = mean[0] if ids.size else 0.0
    for i in range(1, ids.size):
        if abs(mean[i] - start) > POSE_RAD:
            pose[i], start = pose[i - 1] + 1, mean[i]
        else:
            pose[i] = pose[i - 1]
    count = np.bincount(pose)
    return pose[inv], count[pose][inv].astype(float)


def _poly(corr: np.ndarray, u: np.ndarray, w_idx: np.ndarray) -> np.ndarray:
    c = corr[w_idx]
    return c[:, 0] + u * (c[:, 1] + u * c[:, 2])


def _gauss_newton(values, corr, r, a, th, u, w_idx, n_w, weight, free):
    """One Gauss-Newton step of the weighted fit: the device parameters ``free`` and every
    window's theta correction, the corrections eliminated window by window (Schur)."""
    theta_now = th + _poly(corr, u, w_idx)
    h, jg, dth = _model(values, r, a, theta_now, jacobian=True)
    jg = jg[:, free]
    jn = dth[:, None] * np.stack([np.ones_like(u), u, u * u], axis=1)
    wj_g = jg * weight[:, None]
    wj_n = jn * weight[:, None]
    ng = jg.shape[1]
    # Per-window blocks: D_k = Jn^T W Jn + prior, B_k = Jg^T W Jn, and the gradients.
    D = np.zeros((n_w, 3, 3))
    B = np.zeros((n_w, ng, 3))
    gn = np.zeros((n_w, 3))
    for i in range(3):
        for j in range(3):
            D[:, i, j] = np.bincount(w_idx, wj_n[:, i] * jn[:, j], minlength=n_w)
        gn[:, i] = np.bincount(w_idx, wj_n[:, i] * h, minlength=n_w)
        for g in range(ng):
            B[:, g, i] = np.bincount(w_idx, wj_g[:, g] * jn[:, i], minlength=n_w)
    prior = 1.0 / _PRIOR**2
    D += np.eye(3)[None] * prior[None, :]
    gn += corr * prior[None, :]
    A = wj_g.T @ jg
    ga = wj_g.T @ h
    Dinv = np.linalg.inv(D)
    BD = np.einsum("kgi,kij->kgj", B, Dinv)
    S = A - np.einsum("kgj,khj->gh", BD, B)
    rhs = ga - np.einsum("kgj,kj->g", BD, gn)
    dg = -np.linalg.solve(S, rhs) if ng else np.zeros(0)
    dn = -np.einsum("kij,kj->ki", Dinv, gn + np.einsum("kgi,g->ki", B, dg))
    return (dg, dn), jg, jn, h, theta_now


def _covariance(jg, jn, res, weight, w_idx, n_w, wcls, free, cluster):
    """Sigma of the free parameters (see below), and each window class's share of each
    parameter's (eliminated) information."""
    ng = jg.shape[1]
    sigma = np.full(5, np.nan)
    share: dict[str, dict[str, float]] = {}
    if ng == 0:
        return sigma, share
    sw = np.sqrt(weight)
    g_all, n_all, e_all = jg * sw[:, None], jn * sw[:, None], res * sw
    order = np.argsort(w_idx, kind="stable")
    bounds = np.searchsorted(w_idx[order], np.arange(n_w + 1))
    Sk = np.zeros((n_w, ng, ng))
    prow = np.zeros_like(g_all)  # each return's row of the eliminated design, times its residual
    prior = np.diag(1.0 / _PRIOR**2)
    for k in range(n_w):
        m = order[bounds[k] : bounds[k + 1]]
        g, n_, e = g_all[m], n_all[m], e_all[m]
        P = g - n_ @ np.linalg.solve(n_.T @ n_ + prior, n_.T @ g)  # the window's theta removed
        Sk[k] = P.T @ P
        prow[m] = P * e[:, None]
    S = Sk.sum(axis=0)
    Sinv = np.linalg.pinv(S)
    idx = np.flatnonzero(free)
    # Two honest sigmas, the larger kept: cluster-robust by pose (a profile's returns share its
    # theta error, a rest's profiles their patch of floor) and the model's, scaled by the
    # residuals' own variance. Clusters by window (a dozen passes upside down in 10 s)
    # understated R1's sigma twofold on simulated captures.
    ids, inv = np.unique(cluster, return_inverse=True)
    sc = np.zeros((ids.size, ng))
    np.add.at(sc, inv, prow)
    robust = Sinv @ (sc.T @ sc) @ Sinv * (ids.size / max(ids.size - ng, 1))
    dof = max(int(np.count_nonzero(weight)) - ng - 3 * n_w, 1)
    model = Sinv * float(e_all @ e_all) / dof
    sigma[idx] = np.sqrt(np.maximum(np.maximum(np.diag(robust), np.diag(model)), 0.0))
    # What each class of windows carries: the share of a parameter's (marginal) information
    # lost without it, 1 - var(all) / var(without): 1 where nothing else observes it.
    var_all = np.diag(Sinv)
    for j, i in enumerate(idx):
        share[PARAMS[i]] = {}
    for c in range(3):
        rest = S - Sk[wcls == c].sum(axis=0)
        try:
            var_without = np.diag(np.linalg.inv(rest))
        except np.linalg.LinAlgError:
            var_without = np.full(ng, np.inf)
        for j, i in enumerate(idx):
            lost = 1.0 if not (var_without[j] > 0) else 1.0 - var_all[j] / var_without[j]
            share[PARAMS[i]][CLASSES[c]] = float(np.clip(lost, 0.0, 1.0))
    return sigma, share


def _result(values, sigma, est, reasons, nominal, share, n_points, n_windows, rms, corr_rms,
            it, notes) -> FloorFit:
    return FloorFit(
        values=values,
        sigma=np.where(est, sigma, np.nan),
        estimated=est,
        reasons=reasons,
        nominal=nominal,
        share=share,
        n_points=int(n_points),
        n_windows=n_windows,
        residual_rms_m=float(rms),
        theta_correction_rms_rad=float(corr_rms),
        iterations=int(it),
        notes=notes,
    )
