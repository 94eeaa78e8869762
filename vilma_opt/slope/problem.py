"""The joint slope-heading problem (the cost): theta (one per profile) and the slow states,
robust least squares.

Variables ``z = [theta_0..theta_{P-1}, pitch_0..pitch_{K-1}, roll.., heading.., lateral..,
elevation.., height_0..height_{L-1}, tilt_x_0.., tilt_y_0..]`` (P profiles, K knots, L ceiling
levels: planes of a height and a small tilt, with a prior pulling the tilt to zero).

Terms (each a scaled residual u with a robust loss, see :class:`Term`):

* ``floor`` (one per profile, Cauchy): the world height of the floor line on the wheel's own
  track (the intercept of a quadratic fit across the line, blind to the floor's cross slope and
  cross curvature) minus the floor's height where the line lies, ``e(s + Y)`` (Y: the line's
  distance ahead of the contact). With the slow states zero it is the 1-DoF residual
  ``R0 + A cos theta - B sin theta``; on a curved floor the states predict where the floor
  ahead has gone.
* ``ceiling`` (per profile half, Cauchy): the mean world height of a ceiling line minus its
  level's plane: theta + pitch, roll (the halves' X_m differ by metres) and the elevation.
* ``verticals`` (pairs of returns on one planar near-vertical face seen within half a radian of
  turn, Cauchy): ``n_h . (P_i - P_j)`` with n_h the face's horizontal normal (turning with the
  local heading, so the term is blind to yaw) and P_i, P_j at different heights.
* ``registration`` (point-to-plane pairs between the sweeps of turns k and k + lag, Cauchy):
  ``n . (P_i - Q_j)``.
* priors (quadratic unless said): theta's jerk (Huber, as the 1-DoF refinement), theta(0) = 0
  when the capture starts upright, the second derivatives of pitch, roll and heading along s,
  the kinematics between knots (lateral and elevation follow the angles), the gauge (heading,
  lateral and elevation zero at the start, or tied to the previous window), a weak pull of
  pitch and roll to zero where nothing sees them, and the levels' tilt prior.

Every term carries theta exactly (the gradient is exact). In the Gauss-Newton matrix a pair's
two sides couple theta a turn or more apart; :func:`assemble` also returns the majoriser that
leaves that coupling out and counts each side's own theta curvature twice instead
((a + b)^2 <= 2a^2 + 2b^2), the matrix the steps factorise (:mod:`vilma_opt.slope.solvers`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..numerics import (
    Loss,
    interpolation_weights,
    irls_weight,
    newton_weight,
    rho,
    third_difference_coefficients,
)
from .kinematics import ELEVATION, HEADING, LATERAL, N_STATES, PITCH, ROLL, SlowStates, world_points

SOURCES = ("floor", "ceiling", "verticals", "registration", "prior")


@dataclass(frozen=True)
class Layout:
    n_theta: int
    n_knots: int
    n_levels: int

    @property
    def n_slow(self) -> int:
        return N_STATES * self.n_knots + 3 * self.n_levels

    @property
    def size(self) -> int:
        return self.n_theta + self.n_slow

    def state(self, j: int, k: np.ndarray | int) -> np.ndarray | int:
        return self.n_theta + j * self.n_knots + k

    def level(self, lvl: np.ndarray | int) -> np.ndarray | int:
        return self.n_theta + N_STATES * self.n_knots + lvl

    def tilt(self, lvl: np.ndarray | int, axis: int) -> np.ndarray | int:
        """A level's gradient dz/dx (axis 0) or dz/dy (axis 1)."""
        return self.n_theta + N_STATES * self.n_knots + (1 + axis) * self.n_levels + lvl

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        P, K = self.n_theta, self.n_knots
        return z[:P], z[P : P + N_STATES * K].reshape(N_STATES, K).T, z[P + N_STATES * K :]

    def join(self, theta: np.ndarray, values: np.ndarray, levels: np.ndarray) -> np.ndarray:
        return np.concatenate([theta, np.asarray(values).T.ravel(), levels])


@dataclass(frozen=True, eq=False)
class Term:
    """Scaled residuals u (M,) of one kind and, when linearised, their Jacobian in COO form."""

    source: str
    name: str
    u: np.ndarray
    loss: Loss = Loss.QUADRATIC
    delta: float = 1.0
    rows: np.ndarray | None = None
    cols: np.ndarray | None = None
    vals: np.ndarray | None = None
    # Hessian-only rows (row index into u): see Evaluator._pairs
    h_rows: np.ndarray | None = None
    h_cols: np.ndarray | None = None
    h_vals: np.ndarray | None = None

    def cost(self) -> float:
        return float(np.sum(rho(self.loss, self.u, self.delta)))


@dataclass(frozen=True, eq=False)
class Surfaces:
    """Floor or ceiling observations with their frozen interpolation (see :class:`Context`)."""

    k_theta: np.ndarray
    a_theta: np.ndarray
    a_m: np.ndarray
    b_m: np.ndarray
    xbar_m: np.ndarray
    scale_m: np.ndarray
    k_knot: np.ndarray  # knot of s at the solve's start
    k_ahead: np.ndarray  # knot of s + Y (floor) at the solve's start
    level: np.ndarray  # ceiling: level index (-1: none); floor: unused

    def __len__(self) -> int:
        return int(self.a_m.size)


@dataclass(frozen=True, eq=False)
class Pairs:
    """Point pairs whose world separation along ``normal`` should vanish (registration or
    vertical faces): each side's sensor-frame (X, W) and time."""

    source: str
    x_a: np.ndarray
    w_a: np.ndarray
    t_a: np.ndarray
    x_b: np.ndarray
    w_b: np.ndarray
    t_b: np.ndarray
    normal: np.ndarray  # (N, 3)
    sigma_m: float
    extra: dict = field(default_factory=dict)
    # vertical faces: the normal turns with side a's heading (from ``heading0_rad``, its value at
    # association), so the residual is blind to a rotation about the vertical
    heading0_rad: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.x_a.size)


@dataclass(frozen=True)
class Priors:
    jerk_sigma: float
    jerk_loss: Loss
    jerk_delta: float
    anchor: tuple[float, float, float] | None  # (t, theta, sigma)
    curvature_sigma: tuple[float, float, float]  # pitch, roll, heading (rad/m^2)
    absolute_sigma: float
    kinematic_sigma: float
    gauge_sigma: float = 1e-6
    level_tilt_sigma: float = 0.01  # rad: a ceiling level's tilt
    # (s, heading, lateral, elevation): held at these distances rolled (the capture's start:
    # zeros; a later window: the previous window's solution over their overlap); empty: the
    # grid's origin_s_m at zeros
    gauge: tuple[tuple[float, float, float, float], ...] = ()


@dataclass(frozen=True, eq=False)
class Context:
    """Everything fixed during one solve."""

    layout: Layout
    tau_s: np.ndarray
    grid: SlowStates  # knot grid (values unused)
    r0_m: float
    floor: Surfaces
    ceiling: Surfaces
    pairs: tuple[Pairs, ...]
    priors: Priors
    robust_delta: float
    allow_backwards: bool = False
    theta0: np.ndarray | None = None  # theta at the solve's start (fixes the pairs' knots)
    level_origin: tuple[float, float] = (0.0, 0.0)  # (x, y) where a level's height is its variable


def surfaces(
    obs,
    tau: np.ndarray,
    theta: np.ndarray,
    grid: SlowStates,
    r0: float,
    scale: np.ndarray,
    level: np.ndarray | None = None,
) -> Surfaces:
    """Freeze the interpolation of surface observations for a solve starting at ``theta``."""
    k, a = interpolation_weights(tau, obs.t_s)
    th = (1 - a) * theta[k] + a * theta[np.minimum(k + 1, tau.size - 1)]
    s = r0 * th
    y_ahead = obs.a_m * np.sin(th) + obs.b_m * np.cos(th)
    kk, _ = grid.weights(s)
    ka, _ = grid.weights(s + y_ahead)
    lv = np.full(len(obs), -1, np.int64) if level is None else np.asarray(level, np.int64)
    return Surfaces(k, a, obs.a_m, obs.b_m, obs.xbar_m, scale, kk, ka, lv)


def _knot_a(grid: SlowStates, k: np.ndarray, s: np.ndarray) -> np.ndarray:
    return (s - (grid.s0_m + grid.step_m * k)) / grid.step_m


def _interp(values: np.ndarray, k: np.ndarray, a: np.ndarray) -> np.ndarray:
    return (1 - a)[:, None] * values[k] + a[:, None] * values[k + 1]


class Evaluator:
    """Residuals (and Jacobians) of every term at a point z."""

    def __init__(self, ctx: Context):
        self.ctx = ctx
        self._levels = None
        L = ctx.layout
        # frozen parts of the pair terms: theta's interpolation and the knot of each side
        self._pair_geo = []
        for pr in ctx.pairs:
            sides = []
            for t in (pr.t_a, pr.t_b):
                k_t, a_t = interpolation_weights(ctx.tau_s, t)
                sides.append(
                    (
                        k_t,
                        a_t,
                        ctx.grid.weights(
                            ctx.r0_m * ctx.theta0[k_t] * (1 - a_t)
                            + ctx.r0_m * ctx.theta0[k_t + 1] * a_t
                        )[0],
                    )
                )
            self._pair_geo.append(sides)
        if L.n_theta >= 4:
            self._jerk = third_difference_coefficients(ctx.tau_s) / ctx.priors.jerk_sigma
        else:
            self._jerk = np.zeros((0, 4))

    # -- terms ------------------------------------------------------------------------------

    def terms(self, z: np.ndarray, *, jacobian: bool) -> list[Term]:
        ctx = self.ctx
        theta, V, levels = ctx.layout.split(z)
        grid = ctx.grid.with_values(V)
        out = []
        if len(ctx.floor):
            out.append(self._surface(ctx.floor, theta, V, grid, levels, jacobian, floor=True))
        if len(ctx.ceiling):
            sel = ctx.ceiling.level >= 0
            if sel.any():
                out.append(
                    self._surface(ctx.ceiling, theta, V, grid, levels, jacobian, floor=False)
                )
        for pr, geo in zip(ctx.pairs, self._pair_geo):
            if len(pr):
                out.append(self._pairs(pr, geo, theta, V, grid, jacobian))
        self._levels = levels
        out.extend(self._priors(theta, V, jacobian))
        return out

    def _surface(self, obs: Surfaces, theta, V, grid, levels, jac: bool, *, floor: bool) -> Term:
        ctx, L = self.ctx, self.ctx.layout
        r0 = ctx.r0_m
        sel = np.ones(len(obs), bool) if floor else obs.level >= 0
        kt, at = obs.k_theta[sel], obs.a_theta[sel]
        kt1 = np.minimum(kt + 1, L.n_theta - 1)
        th = (1 - at) * theta[kt] + at * theta[kt1]
        s = r0 * th
        k = obs.k_knot[sel]
        a = _knot_a(grid, k, s)
        st = _interp(V, k, a)
        A, B, xb, sc = obs.a_m[sel], obs.b_m[sel], obs.xbar_m[sel], obs.scale_m[sel]
        p, r, e = st[:, PITCH], st[:, ROLL], st[:, ELEVATION]
        tw = th + p
        sp_, cp, sr, cr = np.sin(p), np.cos(p), np.sin(r), np.cos(r)
        ctw, stw = np.cos(tw), np.sin(tw)
        inner = r0 * cp + A * ctw - B * stw
        height = e - xb * sr + cr * inner
        if floor:
            y_ahead = A * np.sin(th) + B * np.cos(th)
            ka = obs.k_ahead[sel]
            aa = _knot_a(grid, ka, s + y_ahead)
            sa = _interp(V, ka, aa)
            target = sa[:, ELEVATION] - xb * np.sin(sa[:, ROLL])
        else:
            # the ceiling line's mean point: the contact's track, the line's lateral mean, and its
            # distance along the track from the sensor
            nl = self.ctx.layout.n_levels
            lv = obs.level[sel]
            x0, y0 = self.ctx.level_origin
            xp = st[:, LATERAL] + xb - x0
            yp = grid.along_m(s) + A * stw + B * ctw - y0
            gx, gy = levels[nl + lv], levels[2 * nl + lv]
            target = levels[lv] + gx * xp + gy * yp
        u = (height - target) / sc
        name = "floor" if floor else "ceiling"
        if not jac:
            return Term(name, name, u, Loss.CAUCHY, ctx.robust_delta)
        n = u.size
        d_th = (cr * (-A * stw - B * ctw) + r0 * (-cr * sp_)) / sc
        d_p = (cr * (-r0 * sp_ - A * stw - B * ctw)) / sc
        d_r = (-xb * cr - sr * inner) / sc
        d_e = 1.0 / sc
        rows = [np.arange(n)] * 2
        cols = [kt, kt1]
        vals = [d_th * (1 - at), d_th * at]
        for j, d in ((PITCH, d_p), (ROLL, d_r), (ELEVATION, d_e)):
            rows += [np.arange(n)] * 2
            cols += [L.state(j, k), L.state(j, k + 1)]
            vals += [d * (1 - a), d * a]
        if floor:
            d_te = -1.0 / sc
            d_tr = xb * np.cos(sa[:, ROLL]) / sc
            for j, d in ((ELEVATION, d_te), (ROLL, d_tr)):
                rows += [np.arange(n)] * 2
                cols += [L.state(j, ka), L.state(j, ka + 1)]
                vals += [d * (1 - aa), d * aa]
        else:
            rows += [np.arange(n)] * 3
            cols += [L.level(lv), L.tilt(lv, 0), L.tilt(lv, 1)]
            vals += [np.full(n, -1.0) / sc, -xp / sc, -yp / sc]
        return Term(
            name,
            name,
            u,
            Loss.CAUCHY,
            ctx.robust_delta,
            np.concatenate(rows),
            np.concatenate(cols),
            np.concatenate(vals),
        )

    def _side(self, x, w, geo, theta, V, grid, jac):
        k_t, a_t, k = geo
        th = (1 - a_t) * theta[k_t] + a_t * theta[k_t + 1]
        s = self.ctx.r0_m * th
        a = _knot_a(grid, k, s)
        st = _interp(V, k, a)
        along = grid.along_m(s)
        if not jac:
            return world_points(x, w, th, st, along, self.ctx.r0_m), None, st, a
        P, J = world_points(x, w, th, st, along, self.ctx.r0_m, jacobian=True)
        return P, J, st, a

    def _pairs(self, pr: Pairs, geo, theta, V, grid, jac: bool) -> Term:
        """n . (P_a - P_b). Both sides carry theta; in the Gauss-Newton matrix the coupling of
        the two sides' theta (a turn or more apart) falls outside theta's band and is left out
        of the factorised majoriser (see :func:`assemble`), so that stays banded."""
        L = self.ctx.layout
        Pa, Ja, st_a, aa = self._side(pr.x_a, pr.w_a, geo[0], theta, V, grid, jac)
        Pb, Jb, _, ab = self._side(pr.x_b, pr.w_b, geo[1], theta, V, grid, jac)
        normal = pr.normal
        dP = Pa - Pb
        if pr.heading0_rad is not None:
            turn = st_a[:, HEADING] - pr.heading0_rad
            c, sn = np.cos(turn), np.sin(turn)
            nx, ny = pr.normal[:, 0], pr.normal[:, 1]
            normal = np.stack([c * nx - sn * ny, sn * nx + c * ny, pr.normal[:, 2]], axis=1)
            d_turn = (-sn * nx - c * ny) * dP[:, 0] + (c * nx - sn * ny) * dP[:, 1]
        u = np.einsum("ij,ij->i", normal, dP) / pr.sigma_m
        if not jac:
            return Term(pr.source, pr.source, u, Loss.CAUCHY, self.ctx.robust_delta)
        n = u.size
        rows, cols, vals = [], [], []
        far = np.abs(geo[0][0] - geo[1][0]) > 2  # the two sides' theta nodes outside the band
        h_rows, h_cols, h_vals = [], [], []
        for side, J, a, sign in ((geo[0], Ja, aa, 1.0), (geo[1], Jb, ab, -1.0)):
            k_t, a_t, k = side
            d = np.einsum("ij,ijk->ik", normal, J) * (sign / pr.sigma_m)  # (n, 6)
            if sign > 0 and pr.heading0_rad is not None:
                d[:, 1 + HEADING] += d_turn / pr.sigma_m
            rows += [np.arange(n)] * 2
            cols += [k_t, k_t + 1]
            vals += [d[:, 0] * (1 - a_t), d[:, 0] * a_t]
            f = np.flatnonzero(far)
            h_rows += [f] * 2
            h_cols += [k_t[f], k_t[f] + 1]
            h_vals += [d[f, 0] * (1 - a_t[f]), d[f, 0] * a_t[f]]
            for j in range(N_STATES):
                rows += [np.arange(n)] * 2
                cols += [L.state(j, k), L.state(j, k + 1)]
                vals += [d[:, 1 + j] * (1 - a), d[:, 1 + j] * a]
        # Hessian-only rows: the theta part of each side once more, so that with the far
        # theta-theta coupling left out (theta's band) the matrix majorises the true one:
        # (a + b + c)^2 <= (a + b + c)^2 + (a - b)^2 = 2a^2 + 2b^2 + c^2 + 2c(a + b).
        hr = [np.concatenate(h_rows[:2]), np.concatenate(h_rows[2:]) + n]
        return Term(
            pr.source,
            pr.source,
            u,
            Loss.CAUCHY,
            self.ctx.robust_delta,
            np.concatenate(rows),
            np.concatenate(cols),
            np.concatenate(vals),
            np.concatenate(hr),
            np.concatenate(h_cols),
            np.concatenate(h_vals),
        )

    def _priors(self, theta, V, jac: bool) -> list[Term]:
        ctx, L, pri = self.ctx, self.ctx.layout, self.ctx.priors
        K, step = L.n_knots, ctx.grid.step_m
        out = []
        # theta's jerk
        if self._jerk.shape[0]:
            m = self._jerk.shape[0]
            idx = np.arange(m)[:, None] + np.arange(4)[None, :]
            u = np.einsum("ij,ij->i", self._jerk, theta[idx])
            t = Term("prior", "jerk", u, pri.jerk_loss, pri.jerk_delta)
            if jac:
                t = Term(
                    "prior",
                    "jerk",
                    u,
                    pri.jerk_loss,
                    pri.jerk_delta,
                    np.repeat(np.arange(m), 4),
                    idx.ravel(),
                    self._jerk.ravel(),
                )
            out.append(t)
        if pri.anchor is not None:
            t0, value, sigma = pri.anchor
            k, a = interpolation_weights(ctx.tau_s, np.array([t0]))
            u = np.array([((1 - a[0]) * theta[k[0]] + a[0] * theta[k[0] + 1] - value) / sigma])
            out.append(
                Term(
                    "prior",
                    "anchor",
                    u,
                    rows=np.zeros(2, np.int64) if jac else None,
                    cols=np.array([k[0], k[0] + 1]) if jac else None,
                    vals=np.array([1 - a[0], a[0]]) / sigma if jac else None,
                )
            )
        # second derivatives of pitch, roll, heading along s (step-invariant scaling)
        if K >= 3:
            kk = np.arange(1, K - 1)
            coef = np.array([1.0, -2.0, 1.0]) * np.sqrt(step) / step**2
            for j, sig in zip((PITCH, ROLL, HEADING), pri.curvature_sigma):
                v = V[:, j]
                u = (v[kk - 1] - 2 * v[kk] + v[kk + 1]) * np.sqrt(step) / step**2 / sig
                if jac:
                    m = kk.size
                    cols = np.stack(
                        [L.state(j, kk - 1), L.state(j, kk), L.state(j, kk + 1)], 1
                    ).ravel()
                    out.append(
                        Term(
                            "prior",
                            f"curvature_{j}",
                            u,
                            rows=np.repeat(np.arange(m), 3),
                            cols=cols,
                            vals=np.tile(coef / sig, m),
                        )
                    )
                else:
                    out.append(Term("prior", f"curvature_{j}", u))
        # kinematics: lateral and elevation follow the angles (trapezoid between knots)
        p, r, h = V[:, PITCH], V[:, ROLL], V[:, HEADING]
        sp_, cp, sr, cr, sh, ch = np.sin(p), np.cos(p), np.sin(r), np.cos(r), np.sin(h), np.cos(h)
        fx = -sh * cp - ch * sr * sp_
        fe = -cr * sp_
        k0 = np.arange(K - 1)
        sig = pri.kinematic_sigma
        for j, f, derivs in (
            (
                LATERAL,
                fx,
                (
                    (HEADING, -ch * cp + sh * sr * sp_),
                    (PITCH, sh * sp_ - ch * sr * cp),
                    (ROLL, -ch * cr * sp_),
                ),
            ),
            (ELEVATION, fe, ((ROLL, sr * sp_), (PITCH, -cr * cp))),
        ):
            v = V[:, j]
            u = (v[k0 + 1] - v[k0] - 0.5 * step * (f[k0] + f[k0 + 1])) / sig
            if jac:
                m = k0.size
                rows = [np.arange(m)] * 2
                cols = [L.state(j, k0 + 1), L.state(j, k0)]
                vals = [np.full(m, 1.0 / sig), np.full(m, -1.0 / sig)]
                for jj, d in derivs:
                    rows += [np.arange(m)] * 2
                    cols += [L.state(jj, k0), L.state(jj, k0 + 1)]
                    vals += [-0.5 * step * d[k0] / sig, -0.5 * step * d[k0 + 1] / sig]
                out.append(
                    Term(
                        "prior",
                        f"kinematics_{j}",
                        u,
                        rows=np.concatenate(rows),
                        cols=np.concatenate(cols),
                        vals=np.concatenate(vals),
                    )
                )
            else:
                out.append(Term("prior", f"kinematics_{j}", u))
        # gauge: heading, lateral and elevation given (zero at the capture's start)
        gauge = np.array(pri.gauge if pri.gauge else [(ctx.grid.origin_s_m, 0.0, 0.0, 0.0)], float)
        kg, ag = ctx.grid.weights(gauge[:, 0])
        m = kg.size
        for j, col in zip((HEADING, LATERAL, ELEVATION), (1, 2, 3)):
            u = ((1 - ag) * V[kg, j] + ag * V[kg + 1, j] - gauge[:, col]) / pri.gauge_sigma
            if jac:
                out.append(
                    Term(
                        "prior",
                        f"gauge_{j}",
                        u,
                        rows=np.repeat(np.arange(m), 2),
                        cols=np.column_stack([L.state(j, kg), L.state(j, kg + 1)]).ravel(),
                        vals=np.column_stack([1 - ag, ag]).ravel() / pri.gauge_sigma,
                    )
                )
            else:
                out.append(Term("prior", f"gauge_{j}", u))
        # ceiling levels are horizontal unless the data insist (a ramp's ceiling follows it)
        nl = L.n_levels
        if nl:
            tilts = self._levels[nl:] if self._levels is not None else np.zeros(2 * nl)
            u = tilts / pri.level_tilt_sigma
            if jac:
                cols = np.r_[L.tilt(np.arange(nl), 0), L.tilt(np.arange(nl), 1)]
                out.append(
                    Term(
                        "prior",
                        "level_tilt",
                        u,
                        rows=np.arange(2 * nl),
                        cols=cols,
                        vals=np.full(2 * nl, 1.0 / pri.level_tilt_sigma),
                    )
                )
            else:
                out.append(Term("prior", "level_tilt", u))
        # weak absolute pitch and roll
        w = np.sqrt(step) / pri.absolute_sigma
        for j in (PITCH, ROLL):
            u = V[:, j] * w
            if jac:
                out.append(
                    Term(
                        "prior",
                        f"absolute_{j}",
                        u,
                        rows=np.arange(K),
                        cols=L.state(j, np.arange(K)),
                        vals=np.full(K, w),
                    )
                )
            else:
                out.append(Term("prior", f"absolute_{j}", u))
        return out

    # -- assembled quantities ---------------------------------------------------------------

    def cost(self, z: np.ndarray) -> float:
        return float(sum(t.cost() for t in self.terms(z, jacobian=False)))


def assemble(
    terms: list[Term], n: int, *, newton: bool, exclude: str | None = None, majoriser: bool = False
):
    """(H, g, cost) of the robust Gauss-Newton model at the terms' point: H = J' W J exactly,
    g the gradient; with ``majoriser`` also H_maj = H plus each term's Hessian-only rows, which
    majorises H once the far theta-theta couplings are left out (what the Schur solver factors)."""
    rows_all, cols_all, vals_all, wh_all, gu_all = [], [], [], [], []
    hr, hc, hv, hw = [], [], [], []
    offset = h_offset = 0
    cost = 0.0
    for t in terms:
        cost += t.cost()
        if exclude is not None and t.source == exclude:
            continue
        wg = irls_weight(t.loss, t.u, t.delta)
        wh = (newton_weight if newton else irls_weight)(t.loss, t.u, t.delta)
        rows_all.append(t.rows + offset)
        cols_all.append(t.cols)
        vals_all.append(t.vals)
        wh_all.append(wh)
        gu_all.append(wg * t.u)
        offset += t.u.size
        if t.h_rows is not None and t.h_rows.size:
            m = t.u.size
            hr.append(t.h_rows + h_offset)
            hc.append(t.h_cols)
            hv.append(t.h_vals)
            hw.append(np.r_[wh, wh])  # rows i and m + i carry residual i's weight
            h_offset += 2 * m
    J = sp.csr_matrix(
        (np.concatenate(vals_all), (np.concatenate(rows_all), np.concatenate(cols_all))),
        shape=(offset, n),
    )
    wh = np.concatenate(wh_all)
    g = J.T @ np.concatenate(gu_all)
    H = (J.T @ sp.diags(wh) @ J).tocsr()
    if not majoriser:
        return H, g, cost
    H_maj = H
    if hr:
        Jh = sp.csr_matrix(
            (np.concatenate(hv), (np.concatenate(hr), np.concatenate(hc))), shape=(h_offset, n)
        )
        H_maj = (H + Jh.T @ sp.diags(np.concatenate(hw)) @ Jh).tocsr()
    return H, g, cost, H_maj
