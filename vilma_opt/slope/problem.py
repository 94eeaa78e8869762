"""The joint slope-heading problem: theta (one per profile) and the slow states, robust least squares.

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
two sides couple theta a turn or more apart; that coupling is left out of the matrix that is
factorised and each side's own theta curvature counted twice instead, which majorises the true
matrix ((a + b)^2 <= 2a^2 + 2b^2). That matrix is theta's 7-band block, a sparse theta-state
coupling and a small slow block: it is factorised by eliminating theta with a banded Cholesky
(Schur complement) and the slow block densely, and used as the preconditioner of conjugate
gradients on the exact matrix, so each step is the exact Gauss-Newton step. Theta is kept
non-decreasing by a primal active set (held differences as a stiff band-1 penalty; warm-started
from the previous step); should the set not settle, the step is the convex QP solved by
CasADi's ``piqp`` conic interface. Every step is line-searched on the true robust objective.
The matrices stay fixed in structure within a solve (association and knots frozen), so every
factorisation is O(P) in theta and O(K^3) in the slow block: long paths are solved in windows
(:mod:`vilma_opt.slope`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.linalg import (
    blas,
    cho_factor,
    cho_solve,
    cho_solve_banded,
    cholesky_banded,
    lapack,
)

from ..refine.problem import (
    Loss,
    banded_inverse_diagonal,
    interpolation_weights,
    irls_weight,
    newton_weight,
    rho,
    third_difference_coefficients,
)
from ..refine.solvers import backtrack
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
        return z[:P], z[P:P + N_STATES * K].reshape(N_STATES, K).T, z[P + N_STATES * K:]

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


def surfaces(obs, tau: np.ndarray, theta: np.ndarray, grid: SlowStates, r0: float, scale: np.ndarray,
             level: np.ndarray | None = None) -> Surfaces:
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
                sides.append((k_t, a_t, ctx.grid.weights(ctx.r0_m * ctx.theta0[k_t] * (1 - a_t)
                                                          + ctx.r0_m * ctx.theta0[k_t + 1] * a_t)[0]))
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
                out.append(self._surface(ctx.ceiling, theta, V, grid, levels, jacobian, floor=False))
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
        return Term(name, name, u, Loss.CAUCHY, ctx.robust_delta, np.concatenate(rows),
                    np.concatenate(cols), np.concatenate(vals))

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
        return Term(pr.source, pr.source, u, Loss.CAUCHY, self.ctx.robust_delta, np.concatenate(rows),
                    np.concatenate(cols), np.concatenate(vals), np.concatenate(hr), np.concatenate(h_cols),
                    np.concatenate(h_vals))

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
                t = Term("prior", "jerk", u, pri.jerk_loss, pri.jerk_delta, np.repeat(np.arange(m), 4),
                         idx.ravel(), self._jerk.ravel())
            out.append(t)
        if pri.anchor is not None:
            t0, value, sigma = pri.anchor
            k, a = interpolation_weights(ctx.tau_s, np.array([t0]))
            u = np.array([((1 - a[0]) * theta[k[0]] + a[0] * theta[k[0] + 1] - value) / sigma])
            out.append(Term("prior", "anchor", u, rows=np.zeros(2, np.int64) if jac else None,
                            cols=np.array([k[0], k[0] + 1]) if jac else None,
                            vals=np.array([1 - a[0], a[0]]) / sigma if jac else None))
        # second derivatives of pitch, roll, heading along s (step-invariant scaling)
        if K >= 3:
            kk = np.arange(1, K - 1)
            coef = np.array([1.0, -2.0, 1.0]) * np.sqrt(step) / step**2
            for j, sig in zip((PITCH, ROLL, HEADING), pri.curvature_sigma):
                v = V[:, j]
                u = (v[kk - 1] - 2 * v[kk] + v[kk + 1]) * np.sqrt(step) / step**2 / sig
                if jac:
                    m = kk.size
                    cols = np.stack([L.state(j, kk - 1), L.state(j, kk), L.state(j, kk + 1)], 1).ravel()
                    out.append(Term("prior", f"curvature_{j}", u, rows=np.repeat(np.arange(m), 3), cols=cols,
                                    vals=np.tile(coef / sig, m)))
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
            (LATERAL, fx, ((HEADING, -ch * cp + sh * sr * sp_), (PITCH, sh * sp_ - ch * sr * cp), (ROLL, -ch * cr * sp_))),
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
                out.append(Term("prior", f"kinematics_{j}", u, rows=np.concatenate(rows), cols=np.concatenate(cols),
                                vals=np.concatenate(vals)))
            else:
                out.append(Term("prior", f"kinematics_{j}", u))
        # gauge: heading, lateral and elevation given (zero at the capture's start)
        gauge = np.array(pri.gauge if pri.gauge else [(ctx.grid.origin_s_m, 0.0, 0.0, 0.0)], float)
        kg, ag = ctx.grid.weights(gauge[:, 0])
        m = kg.size
        for j, col in zip((HEADING, LATERAL, ELEVATION), (1, 2, 3)):
            u = ((1 - ag) * V[kg, j] + ag * V[kg + 1, j] - gauge[:, col]) / pri.gauge_sigma
            if jac:
                out.append(Term("prior", f"gauge_{j}", u, rows=np.repeat(np.arange(m), 2),
                                cols=np.column_stack([L.state(j, kg), L.state(j, kg + 1)]).ravel(),
                                vals=np.column_stack([1 - ag, ag]).ravel() / pri.gauge_sigma))
            else:
                out.append(Term("prior", f"gauge_{j}", u))
        # ceiling levels are horizontal unless the data insist (a ramp's ceiling follows it)
        nl = L.n_levels
        if nl:
            tilts = self._levels[nl:] if self._levels is not None else np.zeros(2 * nl)
            u = tilts / pri.level_tilt_sigma
            if jac:
                cols = np.r_[L.tilt(np.arange(nl), 0), L.tilt(np.arange(nl), 1)]
                out.append(Term("prior", "level_tilt", u, rows=np.arange(2 * nl), cols=cols,
                                vals=np.full(2 * nl, 1.0 / pri.level_tilt_sigma)))
            else:
                out.append(Term("prior", "level_tilt", u))
        # weak absolute pitch and roll
        w = np.sqrt(step) / pri.absolute_sigma
        for j in (PITCH, ROLL):
            u = V[:, j] * w
            if jac:
                out.append(Term("prior", f"absolute_{j}", u, rows=np.arange(K), cols=L.state(j, np.arange(K)),
                                vals=np.full(K, w)))
            else:
                out.append(Term("prior", f"absolute_{j}", u))
        return out

    # -- assembled quantities ---------------------------------------------------------------

    def cost(self, z: np.ndarray) -> float:
        return float(sum(t.cost() for t in self.terms(z, jacobian=False)))


def assemble(terms: list[Term], n: int, *, newton: bool, exclude: str | None = None, majoriser: bool = False):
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
    J = sp.csr_matrix((np.concatenate(vals_all), (np.concatenate(rows_all), np.concatenate(cols_all))),
                      shape=(offset, n))
    wh = np.concatenate(wh_all)
    g = J.T @ np.concatenate(gu_all)
    H = (J.T @ sp.diags(wh) @ J).tocsr()
    if not majoriser:
        return H, g, cost
    H_maj = H
    if hr:
        Jh = sp.csr_matrix((np.concatenate(hv), (np.concatenate(hr), np.concatenate(hc))), shape=(h_offset, n))
        H_maj = (H + Jh.T @ sp.diags(np.concatenate(hw)) @ Jh).tocsr()
    return H, g, cost, H_maj


def _theta_bands(H_tt: sp.spmatrix, n: int) -> np.ndarray:
    """Upper banded storage (4, n) of theta's block (bandwidth 3 by construction)."""
    H = sp.csr_matrix(H_tt)
    bands = np.zeros((4, n))
    for o in range(4):
        d = H.diagonal(o)
        bands[3 - o, o:] = d
    return bands


@dataclass(frozen=True, eq=False)
class Step:
    delta: np.ndarray
    ok: bool
    used_qp: bool


class SchurSolver:
    """Solves H d = -g by eliminating theta's banded block (see the module docstring)."""

    def __init__(self, layout: Layout):
        self.L = layout

    def factor(self, H: sp.csr_matrix, damping: float = 1e-9, scale: tuple[float, float] | None = None):
        """Factor H (Levenberg-Marquardt damping ``damping`` times the mean diagonal of each
        block, or of ``scale``'s blocks: a stiff penalty added to H must not inflate it)."""
        P = self.L.n_theta
        H = H.tocsc()
        H_tt = H[:P, :P]
        bands = _theta_bands(H_tt, P)
        H_ts = H[:P, P:].tocsc()
        H_ss = H[P:, P:].toarray()
        if scale is None:
            scale = (float(bands[3].mean()), float(np.mean(np.diag(H_ss))) if H_ss.size else 0.0)
        bands[3] += damping * max(scale[0], 1e-12)
        H_ss[np.diag_indices_from(H_ss)] += damping * max(scale[1], 1e-12) + 1e-12
        cb = cholesky_banded(bands, check_finite=False)  # H_tt = U' U
        # S = H_ss - H_st H_tt^-1 H_ts = H_ss - Z' Z with U' Z = H_ts (banded triangular solve)
        Z, info = lapack.dtbtrs(cb, H_ts.toarray(), uplo="U", trans="T", diag="N")
        if info != 0:
            raise np.linalg.LinAlgError(f"banded triangular solve failed ({info})")
        S = H_ss - blas.dsyrk(1.0, Z, trans=1)  # upper triangle
        cf = cho_factor(np.triu(S) + np.triu(S, 1).T, check_finite=False)
        return bands, H_ts.tocsr(), Z, cf, cb

    def solve(self, fac, g: np.ndarray) -> np.ndarray:
        """-H^-1 g (the Gauss-Newton step for gradient g)."""
        _, H_ts, _, cf, cb = fac
        P = self.L.n_theta
        g_t, g_s = g[:P], g[P:]
        x_t0 = cho_solve_banded((cb, False), g_t, check_finite=False)
        d_s = -cho_solve(cf, g_s - H_ts.T @ x_t0, check_finite=False)
        d_t = -cho_solve_banded((cb, False), g_t + H_ts @ d_s, check_finite=False)
        return np.concatenate([d_t, d_s])

    def marginal_sigma(self, fac, *, block: int = 256, margin: int = 128, covariance: bool = False):
        """sqrt of the diagonal of H^-1: theta (banded blocks, plus the slow states' share) and slow;
        with ``covariance`` also the slow states' full covariance (the Schur complement's inverse)."""
        bands, _, Z, cf, cb = fac
        Y, _ = lapack.dtbtrs(cb, Z, uplo="U", trans="N", diag="N")  # H_tt^-1 H_ts = U^-1 Z
        n_s = Y.shape[1]
        S_inv = cho_solve(cf, np.eye(n_s), check_finite=False)
        var_s = np.diag(S_inv).copy()
        P = self.L.n_theta
        var_t = banded_inverse_diagonal(bands[:, :P], block=block, margin=margin)
        var_t += np.sum((Y @ S_inv) * Y, axis=1)
        if covariance:
            return np.sqrt(np.maximum(var_t, 0)), np.sqrt(np.maximum(var_s, 0)), S_inv
        return np.sqrt(np.maximum(var_t, 0)), np.sqrt(np.maximum(var_s, 0))


class _MonotoneQP:
    """The step as a CasADi ``piqp`` QP with theta kept monotone; sparsity fixed per solve."""

    def __init__(self, H_pattern: sp.csc_matrix, layout: Layout):
        import casadi as ca

        n, P = layout.size, layout.n_theta
        Hp = sp.csc_matrix(H_pattern)
        Hp.sort_indices()
        self.rows = Hp.indices.copy()
        self.cols = np.repeat(np.arange(n), np.diff(Hp.indptr))
        self.h_sp = ca.Sparsity(n, n, Hp.indptr.tolist(), Hp.indices.tolist())
        D1 = sp.diags([-np.ones(P - 1), np.ones(P - 1)], [0, 1], shape=(P - 1, P))
        A = sp.hstack([D1, sp.csr_matrix((P - 1, n - P))]).tocsc()
        A.sort_indices()
        a_sp = ca.Sparsity(A.shape[0], n, A.indptr.tolist(), A.indices.tolist())
        self.a_dm = ca.DM(a_sp, A.data)
        opts = {"error_on_fail": False, "verbose": False,
                "piqp": {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-11, "max_iter": 500}}
        self.solver = ca.conic("slope_qp", "piqp", {"h": self.h_sp, "a": a_sp}, opts)
        self.P = P
        self.n = n

    def solve(self, H: sp.csr_matrix, g: np.ndarray, theta: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, bool]:
        import casadi as ca

        Hr = sp.csr_matrix(H)
        data = np.asarray(Hr[self.rows, self.cols]).ravel()
        scale = 1.0 / max(float(np.mean(np.abs(Hr.diagonal()))), 1e-300)
        d1 = np.diff(theta)
        out = self.solver(h=ca.DM(self.h_sp, data * scale), g=g * scale, a=self.a_dm, lba=-d1,
                          uba=np.full(d1.size, np.inf), lbx=-radius, ubx=radius)
        return np.asarray(out["x"]).ravel(), bool(self.solver.stats().get("success", False))


def _pcg(H: sp.csr_matrix, b: np.ndarray, precond, x0: np.ndarray, *, tol: float = 1e-8, max_iter: int = 20):
    """Conjugate gradients on H x = b from x0, preconditioned by ``precond(r) ~ H^-1 r``."""
    x = x0.copy()
    r = b - H @ x
    nb = max(float(np.linalg.norm(b)), 1e-300)
    if np.linalg.norm(r) <= tol * nb:
        return x
    zv = precond(r)
    p = zv.copy()
    rz = float(r @ zv)
    for _ in range(max_iter):
        Hp = H @ p
        den = float(p @ Hp)
        if den <= 0:
            break
        alpha = rz / den
        x += alpha * p
        r -= alpha * Hp
        if np.linalg.norm(r) <= tol * nb:
            break
        zv = precond(r)
        rz_new = float(r @ zv)
        p = zv + (rz_new / rz) * p
        rz = rz_new
    return x


class _StepSolver:
    """Gauss-Newton steps with theta kept non-decreasing (see :func:`solve`).

    The free step, when it is monotone; otherwise a primal active set: the differences that would
    turn negative are held at zero by a stiff penalty (a band-1 term, so the Schur step stays
    banded) and released when the held solution would separate them again. The set is
    warm-started from the previous step's. Each linear solve factors the majoriser (Schur) and
    runs preconditioned conjugate gradients on the exact matrix, so steps are exact Gauss-Newton
    steps though far theta-theta couplings never enter a factorisation.
    """

    def __init__(self, layout: Layout, allow_backwards: bool):
        self.L = layout
        self.schur = SchurSolver(layout)
        self.allow_backwards = allow_backwards
        self.active = np.zeros(max(layout.n_theta - 1, 0), bool)

    def _solve(self, H, H_maj, g, scale=None):
        fac = self.schur.factor(H_maj, scale=scale)
        x0 = self.schur.solve(fac, g)  # -M^-1 g
        if H is H_maj:
            return x0
        return _pcg(H, -g, lambda r: -self.schur.solve(fac, r), x0)

    def step(self, H, H_maj, g, theta, *, max_rounds: int = 12) -> tuple[np.ndarray, str]:
        P = theta.size
        if self.allow_backwards or P < 2:
            return self._solve(H, H_maj, g), "free"
        active = self.active.copy()
        if not active.any():
            step = self._solve(H, H_maj, g)
            d = np.diff(theta + step[:P])
            if d.min() >= -1e-12:
                return step, "free"
            active = d < -1e-12
        # Held differences settle at d = -lambda / mu (lambda the constraint's multiplier): mu
        # large enough that the residual violation (~1e-9 rad) does not matter, small enough
        # that the multiplier's sign stays far above rounding (theta ~ 1e2 rad: 1e-14).
        diag = H_maj.diagonal()
        scale = (float(diag[:P].mean()), float(diag[P:].mean()) if diag.size > P else 0.0)
        mu = 1e6 * max(scale[0], 1e-12)
        n = H.shape[0]
        th_pad = np.r_[theta, np.zeros(n - P)]
        for _ in range(max_rounds):
            k = np.flatnonzero(active)
            D = sp.csr_matrix((np.r_[-np.ones(k.size), np.ones(k.size)], (np.r_[np.arange(k.size), np.arange(k.size)],
                               np.r_[k, k + 1])), shape=(k.size, n))
            pen = mu * (D.T @ D)
            ga = g + mu * (D.T @ (D @ th_pad))  # of mu/2 |D (theta + d)|^2
            step = self._solve((H + pen).tocsr(), (H_maj + pen).tocsr(), ga, scale)
            d = np.diff(theta + step[:P])
            release = np.zeros(P - 1, bool)
            release[k] = d[k] > 1e-12  # lambda = -mu d < 0: the optimum would separate them
            new_active = (active & ~release) | (d < -1e-10)
            if np.array_equal(new_active, active):
                self.active = active
                return step, "active" if active.any() else "free"
            active = new_active
        self.active = active
        return step, "qp"


@dataclass(frozen=True, eq=False)
class SolveResult:
    z: np.ndarray
    status: str
    iterations: int
    cost: float
    cost_by_source: dict
    seconds: float
    qp_steps: int
    active: np.ndarray | None = None  # theta differences held at zero at the end (the wheel at rest)


def solve(ctx: Context, z0: np.ndarray, *, max_iterations: int = 30, rel_tol: float = 1e-6,
          trust_theta: float = 0.2, trust_angle: float = 0.05, trust_length: float = 0.5,
          active: np.ndarray | None = None) -> SolveResult:
    """Robust Gauss-Newton on the joint problem (module docstring)."""
    start = time.perf_counter()
    L = ctx.layout
    ev = Evaluator(ctx)
    z = np.asarray(z0, float).copy()
    P = L.n_theta
    if not ctx.allow_backwards:
        z[:P] = np.maximum.accumulate(z[:P])
    stepper = _StepSolver(L, ctx.allow_backwards)
    if active is not None and active.size == stepper.active.size:
        stepper.active = active.copy()
    radius = np.concatenate([
        np.full(P, trust_theta), np.full(3 * L.n_knots, trust_angle), np.full(2 * L.n_knots, trust_length),
        np.full(L.n_levels, trust_length), np.full(2 * L.n_levels, trust_angle),
    ])
    cost = ev.cost(z)
    status, it, qp = "max_iterations", 0, None
    qp_steps = 0
    newton = False
    for it in range(1, max_iterations + 1):
        terms = ev.terms(z, jacobian=True)
        H, g, cost, H_maj = assemble(terms, L.size, newton=newton, majoriser=True)
        try:
            step, used = stepper.step(H, H_maj, g, z[:P])
        except (np.linalg.LinAlgError, ValueError):
            if newton:
                newton = False
                continue
            status = "failed"
            break
        if used == "qp":  # the active set did not settle: the exact QP (CasADi piqp)
            if qp is None:
                qp = _MonotoneQP(abs(H) + sp.eye(L.size, format="csr"), L)
            step, ok = qp.solve(H + sp.eye(L.size) * 1e-9 * max(float(H.diagonal().mean()), 1e-12), g, z[:P], radius)
            qp_steps += 1
            if not ok and newton:
                newton = False
                continue
        scale = float(np.max(np.abs(step) / radius))
        if scale > 1.0:
            step = step / scale
        if not np.all(np.isfinite(step)):
            status = "failed"
            break
        trial, t_cost, accepted = backtrack(ev.cost, z, step, cost, float(g @ step),
                                            monotone=None if ctx.allow_backwards else P)
        if not accepted:
            if newton:
                newton = False
                continue
            status = "converged" if np.max(np.abs(step[:P])) < 1e-4 else "stalled"
            break
        moved = float(np.max(np.abs(trial - z)[:P])) if P else 0.0
        moved_s = float(np.max(np.abs(trial - z)[P:])) if L.n_slow else 0.0
        newton = moved < 0.01
        decrease = cost - t_cost
        z, cost = trial, t_cost
        if (moved < 1e-7 and moved_s < 1e-7) or decrease <= rel_tol * max(cost, 1e-300):
            status = "converged"
            break
    by_source: dict[str, float] = {}
    for t in ev.terms(z, jacobian=False):
        by_source[t.source] = by_source.get(t.source, 0.0) + t.cost()
    return SolveResult(z, status, it, cost, by_source, time.perf_counter() - start, qp_steps, stepper.active)
