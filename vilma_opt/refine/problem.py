"""The refinement problem: theta at the profile instants as a regularised robust fit.

Decision variables theta_k at the instants tau_k (one per profile). The objective is

    F(theta) = sum_m rho_data(r_m / s_m)  +  sum_k rho_jerk(e_k / sigma_jerk)

* r_m = R0 + A_m cos(theta(t_m)) - B_m sin(theta(t_m)): the mean world height of the floor
  points of observation m (see :mod:`~vilma_opt.refine.observe`), theta(t_m) interpolated
  linearly between the tau_k; zero on a flat floor (Eq. 8 with z = 0). Rows flagged
  ``obs_blind`` say the opposite: no floor in view at t_m, so |cos theta| is at most A_m (the
  scanner near parallel to the floor); their residual is the hinge max(0, |cos| - A_m).
  s_m = sqrt(sigma_m^2 + sigma_floor^2) carries the observation's standard error and how flat
  the floor is.
* e_k = the third divided difference of theta over tau_k..tau_{k+3} times 6, the angular jerk
  in rad/s^3 with the real time steps: a penalty on jumps in angular acceleration.
* subject to theta_{k+1} >= theta_k (the wheel may stop, never roll back) unless allowed.

rho_data is Huber or Cauchy (a profile that saw a car bonnet is down-weighted, not believed);
rho_jerk is quadratic, Huber or L1. Everything here is vectorised sparse algebra; the solvers
live in :mod:`vilma_opt.refine.solvers`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
import scipy.sparse as sp


class Loss(str, Enum):
    QUADRATIC = "quadratic"
    HUBER = "huber"
    L1 = "l1"
    CAUCHY = "cauchy"


def rho(loss: Loss, u: np.ndarray, delta: float) -> np.ndarray:
    """Loss value per residual (already scaled to be dimensionless)."""
    a = np.abs(u)
    if loss is Loss.QUADRATIC:
        return 0.5 * u * u
    if loss is Loss.HUBER:
        return np.where(a <= delta, 0.5 * u * u, delta * (a - 0.5 * delta))
    if loss is Loss.L1:
        return a
    if loss is Loss.CAUCHY:
        return 0.5 * delta**2 * np.log1p((u / delta) ** 2)
    raise ValueError(loss)


def irls_weight(loss: Loss, u: np.ndarray, delta: float, eps: float = 1e-6) -> np.ndarray:
    """Weights w with rho'(u) = w u: each reweighted quadratic majorises the robust loss."""
    a = np.abs(u)
    if loss is Loss.QUADRATIC:
        return np.ones_like(u)
    if loss is Loss.HUBER:
        return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-300))
    if loss is Loss.L1:
        return 1.0 / np.maximum(a, eps)
    if loss is Loss.CAUCHY:
        return 1.0 / (1.0 + (u / delta) ** 2)
    raise ValueError(loss)


def newton_weight(loss: Loss, u: np.ndarray, delta: float) -> np.ndarray:
    """rho''(u) where it exists (Huber: 1 inside the corner, 0 outside); for L1 and Cauchy, whose
    curvature vanishes or turns negative, the IRLS weight (a majoriser) instead."""
    if loss is Loss.QUADRATIC:
        return np.ones_like(u)
    if loss is Loss.HUBER:
        return (np.abs(u) <= delta).astype(float)
    return irls_weight(loss, u, delta)


@dataclass(frozen=True, eq=False)
class Problem:
    """All data of one refinement problem, in arrays ready for any solver."""

    tau_s: np.ndarray  # (P,) instants of the decision variables
    obs_t_s: np.ndarray  # (M,)
    obs_a_m: np.ndarray  # (M,)
    obs_b_m: np.ndarray  # (M,)
    obs_scale_m: np.ndarray  # (M,) s_m, the residual scale (fixed for one solve)
    r0_m: float
    sigma_jerk: float  # rad/s^3
    data_loss: Loss
    data_delta: float
    jerk_loss: Loss
    jerk_delta: float
    allow_backwards: bool
    # (t_s, theta, sigma): theta(t_s) held to theta within sigma, e.g. the paper's theta(0) = 0
    start_anchor: tuple[float, float, float] | None = None
    # profiles k with theta_k+1 - theta_k held to 0 within rest_sigma (rests seen in the data,
    # vilma_opt.start.rest): the wheel stands still there whether or not the floor is in view
    rest_pairs: np.ndarray | None = None
    rest_sigma: float = 1e-4
    # (M,) True for "no floor in view" rows: the profile sees no floor line within range, so
    # |cos theta| <= obs_a_m there; residual max(0, |cos theta| - a) / scale (a hinge)
    obs_blind: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.tau_s.size)

    def interp_matrix(self) -> sp.csr_matrix:
        return interpolation_matrix(self.tau_s, self.obs_t_s)

    def jerk_matrix(self) -> sp.csr_matrix:
        return third_difference_matrix(self.tau_s)

    def residuals(self, theta: np.ndarray, W: sp.csr_matrix, D3: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
        """Scaled data residuals r_m/s_m and scaled jerks e_k/sigma_jerk."""
        th_m = W @ theta
        r = (self.r0_m + self.obs_a_m * np.cos(th_m) - self.obs_b_m * np.sin(th_m)) / self.obs_scale_m
        if self.obs_blind is not None:
            b = self.obs_blind
            r[b] = np.maximum(np.abs(np.cos(th_m[b])) - self.obs_a_m[b], 0.0) / self.obs_scale_m[b]
        e = (D3 @ theta) / self.sigma_jerk
        return r, e

    def cost_terms(self, theta: np.ndarray, W: sp.csr_matrix, D3: sp.csr_matrix) -> tuple[float, float]:
        """(data, jerk) parts of F; the start anchor and the rests, when set, count as data."""
        r, e = self.residuals(theta, W, D3)
        data = float(np.sum(rho(self.data_loss, r, self.data_delta)))
        if self.start_anchor is not None:
            data += 0.5 * float(self.anchor_residual(theta)) ** 2
        if self.rest_pairs is not None and self.rest_pairs.size:
            data += 0.5 * float(np.sum(self.rest_residuals(theta) ** 2))
        return data, float(np.sum(rho(self.jerk_loss, e, self.jerk_delta)))

    def rest_residuals(self, theta: np.ndarray) -> np.ndarray:
        k = self.rest_pairs
        return (theta[k + 1] - theta[k]) / self.rest_sigma

    def prior_bands(self) -> np.ndarray:
        """(4, P) curvature of the start anchor and the rests (quadratic, so fixed), in the
        normal matrix's band layout: the solver's steps and the uncertainty both add it."""
        bands = self.anchor_bands()
        if self.rest_pairs is not None and self.rest_pairs.size:
            k, w = self.rest_pairs, 1.0 / self.rest_sigma**2
            bands[3] += np.bincount(k, minlength=self.n) * w + np.bincount(k + 1, minlength=self.n) * w
            bands[2, 1:] -= np.bincount(k + 1, minlength=self.n)[1:] * w
        return bands

    def prior_gradient(self, theta: np.ndarray) -> np.ndarray:
        """(P,) gradient of the anchor and rest terms."""
        g = np.zeros(self.n)
        if self.start_anchor is not None:
            g += self.anchor_row().T.toarray().ravel() * self.anchor_residual(theta)
        if self.rest_pairs is not None and self.rest_pairs.size:
            k, r = self.rest_pairs, self.rest_residuals(theta) / self.rest_sigma
            g -= np.bincount(k, r, self.n)
            g += np.bincount(k + 1, r, self.n)
        return g

    def anchor_row(self) -> sp.csr_matrix:
        """(1, P) interpolation row of the anchor instant, scaled by 1/sigma."""
        t, _, sigma = self.start_anchor
        return interpolation_matrix(self.tau_s, np.array([t])) / sigma

    def anchor_bands(self) -> np.ndarray:
        """(4, P) Gauss-Newton curvature of the start anchor in the normal matrix's band layout
        (zero without an anchor): the solver's steps and the uncertainty both add it."""
        if self.start_anchor is None:
            return np.zeros((4, self.n))
        ka = interpolation_weights(self.tau_s, np.array([self.start_anchor[0]]))
        return banded_normal_matrix(
            self.n, ka, np.array([1.0 / self.start_anchor[2] ** 2]), np.zeros((0, 4)), np.zeros(0)
        )

    def anchor_residual(self, theta: np.ndarray) -> float:
        _, value, sigma = self.start_anchor
        return float((self.anchor_row() @ theta)[0] - value / sigma)

    def data_slope(self, theta: np.ndarray, W: sp.csr_matrix) -> np.ndarray:
        """d(r_m / s_m) / d theta(t_m) of each scaled data residual (the Jacobian is diag(.) W)."""
        th_m = W @ theta
        out = -(self.obs_a_m * np.sin(th_m) + self.obs_b_m * np.cos(th_m)) / self.obs_scale_m
        if self.obs_blind is not None:
            b = self.obs_blind
            c = np.cos(th_m[b])
            active = np.abs(c) > self.obs_a_m[b]
            out[b] = np.where(active, -np.sign(c) * np.sin(th_m[b]), 0.0) / self.obs_scale_m[b]
        return out

    def normal_bands(self, theta: np.ndarray, W: sp.csr_matrix, data_weight: np.ndarray,
                     jerk_weight: np.ndarray) -> np.ndarray:
        """The Gauss-Newton matrix with these robust weights, in upper banded storage."""
        dr = self.data_slope(theta, W)
        jerk_coef = (
            third_difference_coefficients(self.tau_s) / self.sigma_jerk if self.n >= 4 else np.zeros((0, 4))
        )
        interp = interpolation_weights(self.tau_s, self.obs_t_s)
        return banded_normal_matrix(self.n, interp, data_weight * dr * dr, jerk_coef, jerk_weight)


def interpolation_matrix(tau: np.ndarray, t: np.ndarray) -> sp.csr_matrix:
    """Sparse W with (W theta)[m] = theta linearly interpolated (or extrapolated) at t[m]."""
    n = tau.size
    k, a = interpolation_weights(tau, t)
    rows = np.repeat(np.arange(t.size), 2)
    cols = np.column_stack([k, k + 1]).ravel()
    vals = np.column_stack([1.0 - a, a]).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(t.size, n))


def third_difference_coefficients(tau: np.ndarray) -> np.ndarray:
    """(n-3, 4) weights with jerk_k = sum_i c[k, i] theta[k + i] = 6 * theta[tau_k .. tau_k+3]."""
    n = tau.size
    x = np.stack([tau[i : n - 3 + i] for i in range(4)], axis=1)  # (n-3, 4)
    coef = np.ones_like(x)
    for i in range(4):
        for j in range(4):
            if i != j:
                coef[:, i] /= x[:, i] - x[:, j]
    return 6.0 * coef


def third_difference_matrix(tau: np.ndarray) -> sp.csr_matrix:
    """Sparse D3 with (D3 theta)[k] = 6 * theta[tau_k, .., tau_{k+3}] (the jerk, rad/s^3)."""
    n = tau.size
    if n < 4:
        return sp.csr_matrix((0, n))
    coef = third_difference_coefficients(tau)
    rows = np.repeat(np.arange(n - 3), 4)
    cols = (np.arange(n - 3)[:, None] + np.arange(4)[None, :]).ravel()
    return sp.csr_matrix((coef.ravel(), (rows, cols)), shape=(n - 3, n))


def interpolation_weights(tau: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, a): theta(t) = (1 - a) theta[k] + a theta[k + 1], the rows of interpolation_matrix."""
    k = np.clip(np.searchsorted(tau, t, side="right") - 1, 0, tau.size - 2)
    return k, (t - tau[k]) / (tau[k + 1] - tau[k])


def banded_normal_matrix(
    n: int,
    interp: tuple[np.ndarray, np.ndarray],
    data_weight: np.ndarray,
    jerk_coef: np.ndarray,
    jerk_weight: np.ndarray,
) -> np.ndarray:
    """J' diag(wd) J + Dj' diag(wj) Dj in upper banded storage (4, n): bands[3 - o, j] = H[j - o, j].

    ``data_weight`` already holds wd * (dr/dtheta)^2 per observation, ``jerk_weight`` wj per
    jerk row (of the scaled jerk matrix whose rows are ``jerk_coef``). O(n) with bincount.
    """
    k, a = interp
    bands = np.zeros((4, n))
    bands[3] += np.bincount(k, data_weight * (1 - a) ** 2, n) + np.bincount(k + 1, data_weight * a * a, n)
    bands[2, 1:] += np.bincount(k + 1, data_weight * a * (1 - a), n)[1:]
    rows = np.arange(jerk_coef.shape[0])
    for p in range(4):
        for q in range(p, 4):
            contrib = np.bincount(rows + q, jerk_weight * jerk_coef[:, p] * jerk_coef[:, q], n)
            bands[3 - (q - p)] += contrib
    return bands


def banded_to_sparse(bands: np.ndarray) -> sp.csc_matrix:
    n = bands.shape[1]
    diagonals = [bands[3 - o, o:] for o in range(4)]
    offsets = [0, 1, 2, 3]
    upper = sp.diags(diagonals, offsets, shape=(n, n), format="csc")
    return (upper + sp.triu(upper, 1).T).tocsc()


def banded_inverse_diagonal(bands: np.ndarray, *, block: int = 256, margin: int = 128) -> np.ndarray:
    """The diagonal of H^-1 for a banded positive-definite H (upper bands, ``solveh_banded``
    layout, 3 super-diagonals). The inverse of a banded matrix decays away from its diagonal,
    so blocks with margins give its diagonal to high accuracy at O(n) cost; a block that is not
    positive definite falls back to a least-squares solve."""
    from scipy.linalg import solveh_banded

    u = bands.shape[0] - 1
    n = bands.shape[1]
    diag = np.empty(n)
    for start in range(0, n, block):
        stop = min(n, start + block)
        lo, hi = max(0, start - margin), min(n, stop + margin)
        sub = bands[:, lo:hi].copy()
        for k in range(1, u + 1):
            sub[u - k, :k] = 0.0  # entries that would reach outside the block
        cols = np.arange(start - lo, stop - lo)
        rhs = np.zeros((hi - lo, cols.size))
        rhs[cols, np.arange(cols.size)] = 1.0
        try:
            inv_cols = solveh_banded(sub, rhs, check_finite=False)
        except np.linalg.LinAlgError:
            dense = banded_to_sparse(bands[:, lo:hi]).toarray()
            inv_cols = np.linalg.lstsq(dense, rhs, rcond=None)[0]
        diag[start:stop] = inv_cols[cols, np.arange(cols.size)]
    return diag


def first_difference_matrix(n: int) -> sp.csr_matrix:
    return sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n), format="csr")
