"""theta(t) from the floor lines alone: the branch and the turn count resolved globally.

The floor lines (:mod:`vilma_opt.start.floorline`) say cos(theta) per profile half; theta
itself, i.e. theta or -theta and the number of turns, needs the motion. This module finds the
whole motion at once, as the shortest path through a grid (dynamic programming, the Viterbi
algorithm), which is the exact global optimum of the discretised problem:

* state at step n (steps of ``step_s``, a few profiles): the angle modulo one turn, in ``bins``
  bins, and the speed, a whole number of bins per step (>= 0: the wheel never rolls back);
* every step's observations (the half profiles recorded during it) are evaluated at the angle
  the step's speed gives at their own instants: for each, the smallest of its candidates'
  costs ``0.5 ((c_j - cos theta) / sigma_j)^2 + prior_j`` and a cap (a wrong line costs at
  most the cap, so a kerb or a ceiling taken for the floor is outvoted by the motion);
* the speed changes at a cost: quadratic for small changes (an off-centre mass), linear
  beyond (a push, a brake: the abrupt changes real pushes give);
* rests found in the data (consecutive profiles identical up to noise,
  :mod:`vilma_opt.start.rest`) hold the speed at zero, and clear motion forbids it.

The turn count is the sum of the speeds, so it is decided with everything else. Long
captures are solved in windows of ``window_steps`` with ``overlap_steps`` beyond each, every
window starting from the state its predecessor committed (bounded memory, linear time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

LINES, BLIND, BLIND_REST = 0, 1, 2  # BranchObservations.kind


@dataclass(frozen=True)
class BranchOptions:
    bins: int = 720  # angle bins per turn (8.7 mrad)
    step_profiles: int = 4  # profiles per step
    max_speed_rad_s: float = 9.0
    speed_sigma_bins: float = 1.0  # speed change per step that costs 1/2
    speed_linear_bins: float = 2.0  # beyond this change the cost grows linearly (pushes, brakes)
    obs_cap: float = 4.0  # cost of an observation that fits no candidate
    rest_cost: float = 30.0  # per bin of speed during a detected rest
    motion_cost: float = 3.0  # of zero speed while clearly moving
    window_steps: int = 1500
    overlap_steps: int = 400
    sub_bins: int = 4  # resolution of the observation lookup tables, per bin


@dataclass(frozen=True, eq=False)
class BranchObservations:
    """Half-profile observations: instant, and per candidate cos(theta), sigma and prior."""

    t_s: np.ndarray  # (M,)
    cos: np.ndarray  # (M, J) NaN: empty slot
    sigma: np.ndarray  # (M, J)
    prior: np.ndarray  # (M, J) added cost of taking this candidate for the floor
    # (M,) int8 what the row says: LINES (its candidates), BLIND (no floor in view: |cos theta|
    # <= cos[m, 0] within sigma[m, 0], a hinge) or BLIND_REST (at rest with no floor in view:
    # cos theta = 0 within sigma[m, 0], see vilma_opt.start.blind_rest_sigma)
    kind: np.ndarray | None = None
    # (M, J) the line fit's own standard error of u (m), before any floor allowance
    fit_u_m: np.ndarray | None = None

    def kinds(self) -> np.ndarray:
        return (
            np.zeros(self.t_s.size, np.int8)
            if self.kind is None
            else np.asarray(self.kind, np.int8)
        )

    def flags(self) -> np.ndarray:
        """(M,) the BLIND rows (hinges)."""
        return self.kinds() == BLIND

    def fit(self) -> np.ndarray:
        return np.zeros_like(self.sigma) if self.fit_u_m is None else self.fit_u_m

    def select(self, mask: np.ndarray) -> BranchObservations:
        return BranchObservations(
            self.t_s[mask],
            self.cos[mask],
            self.sigma[mask],
            self.prior[mask],
            self.kinds()[mask],
            self.fit()[mask],
        )

    def with_sigma(self, sigma: np.ndarray) -> BranchObservations:
        return BranchObservations(self.t_s, self.cos, sigma, self.prior, self.kinds(), self.fit())

    @staticmethod
    def concatenate(parts: list[BranchObservations]) -> BranchObservations:
        width = max(p.cos.shape[1] for p in parts)

        def pad(a: np.ndarray, fill: float) -> np.ndarray:
            return np.pad(a, ((0, 0), (0, width - a.shape[1])), constant_values=fill)

        return BranchObservations(
            np.concatenate([p.t_s for p in parts]),
            np.concatenate([pad(p.cos, np.nan) for p in parts]),
            np.concatenate([pad(p.sigma, 1.0) for p in parts]),
            np.concatenate([pad(p.prior, 0.0) for p in parts]),
            np.concatenate([p.kinds() for p in parts]),
            np.concatenate([pad(p.fit(), 0.0) for p in parts]),
        )

    def cost(self, theta: np.ndarray, cap: float) -> np.ndarray:
        """(M,) each observation's cost under theta at its instant (the terms of the module
        docstring): small where a candidate line fits, ``cap`` where none does."""
        c = np.cos(np.asarray(theta, float))
        e = (np.nan_to_num(self.cos, nan=9.0) - c[:, None]) / self.sigma
        out = np.minimum(np.min(0.5 * e * e + self.prior, axis=1), cap)
        b = self.flags()
        if b.any():
            h = np.maximum(np.abs(c[b]) - self.cos[b, 0], 0.0) / self.sigma[b, 0]
            out[b] = np.minimum(0.5 * h * h, cap)
        return out


@dataclass(frozen=True, eq=False)
class BranchSolution:
    """The path: theta at the step instants and the path's cost."""

    t_s: np.ndarray  # (N,)
    theta_rad: np.ndarray  # (N,)
    speed_rad_s: np.ndarray  # (N,) speed of the step ending at t_s[n] (0 for the first)
    cost: float
    step_cost: np.ndarray  # (N,) observation cost of each step (explained data is low)

    def interpolate(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self.t_s, self.theta_rad)


def solve_branch(
    obs: BranchObservations,
    t_start_s: float,
    t_stop_s: float,
    rate_hz: float,
    *,
    rest: np.ndarray | None = None,
    moving: np.ndarray | None = None,
    rest_t_s: np.ndarray | None = None,
    options: BranchOptions = BranchOptions(),
) -> BranchSolution:
    """The globally cheapest monotone motion through ``obs`` (module docstring).

    ``rest`` / ``moving``: per instant of ``rest_t_s`` (the profiles), True where the data show
    the wheel at rest / clearly moving.
    """
    step_s = options.step_profiles / rate_hz
    n_steps = max(2, int(math.ceil((t_stop_s - t_start_s) / step_s)) + 1)
    T = t_start_s + step_s * np.arange(n_steps)
    bins = options.bins
    delta = 2 * math.pi / bins
    v_max = max(2, int(math.ceil(options.max_speed_rad_s * step_s / delta)))
    # observations of each step: those in [T_n, T_n+1)
    t_obs = np.asarray(obs.t_s, float)
    order = np.argsort(t_obs, kind="stable")
    t_obs = t_obs[order]
    step_of = np.clip(np.floor((t_obs - t_start_s) / step_s).astype(np.int64), 0, n_steps - 2)
    first = np.searchsorted(step_of, np.arange(n_steps), side="left").astype(np.int64)
    frac = np.clip((t_obs - T[step_of]) / step_s, 0.0, 1.0)
    cos = np.nan_to_num(np.asarray(obs.cos, float)[order], nan=9.0)  # 9: never fits
    blind = obs.flags()[order]
    # the grid holds theta to half a bin: a line that fits between two bins must fit both
    # (half a bin of theta is sin(theta) half a bin of cos theta: nothing at a vertical)
    sigma = np.asarray(obs.sigma, float)[order]
    sin2 = np.clip(1.0 - np.minimum(cos, 1.0) ** 2, 0.0, 1.0)
    sigma = np.where(blind[:, None], sigma, np.sqrt(sigma**2 + sin2 * (0.5 * delta) ** 2))
    prior = np.asarray(obs.prior, float)[order]
    # rest / motion per step (all profiles of the step agree)
    rest_step = np.zeros(n_steps, np.int8)
    if rest_t_s is not None and rest is not None:
        s_of = np.clip(
            np.floor((np.asarray(rest_t_s) - t_start_s) / step_s).astype(np.int64), 0, n_steps - 2
        )
        r_all = np.ones(n_steps, bool)
        m_any = np.zeros(n_steps, bool)
        seen = np.zeros(n_steps, bool)
        np.logical_and.at(r_all, s_of, np.asarray(rest, bool))
        np.logical_or.at(seen, s_of, True)
        if moving is not None:
            np.logical_or.at(m_any, s_of, np.asarray(moving, bool))
        rest_step[(r_all & seen)] = 1
        rest_step[m_any & ~(r_all & seen)] = 2
    cos_table = np.cos(np.arange(bins * options.sub_bins) * (delta / options.sub_bins))
    theta_bins = np.zeros(n_steps, np.int64)  # cumulative bins
    speed = np.zeros(n_steps, np.int64)
    step_cost = np.zeros(n_steps)
    total = 0.0
    a = 0
    start_state = (-1, -1)
    while a < n_steps - 1:
        b = min(n_steps - 1, a + options.window_steps)
        end = min(n_steps - 1, b + options.overlap_steps)
        path_i, path_v, cost, obs_cost = _viterbi(
            a,
            end,
            first,
            frac,
            cos,
            sigma,
            prior,
            blind,
            rest_step,
            cos_table,
            bins,
            options.sub_bins,
            v_max,
            options.speed_sigma_bins,
            options.speed_linear_bins,
            options.obs_cap,
            options.rest_cost,
            options.motion_cost,
            start_state[0],
            start_state[1],
        )
        keep = b - a  # steps a+1 .. b committed; the last window commits its overlap too
        last = end == n_steps - 1
        if a == 0:
            theta_bins[0] = path_i[0]
        for k in range(1, (end - a if last else keep) + 1):
            speed[a + k] = path_v[k]
            theta_bins[a + k] = theta_bins[a + k - 1] + path_v[k]
            step_cost[a + k] = obs_cost[k]
        if last:
            total += float(cost)
            break
        start_state = (int(path_i[keep]), int(path_v[keep]))
        a = b
    theta = theta_bins * delta
    # start in [-pi, pi)
    theta -= 2 * math.pi * math.floor((theta[0] + math.pi) / (2 * math.pi))
    return BranchSolution(T, theta, speed * delta / step_s, total, step_cost)


@njit(cache=True)
def _obs_table(first, frac, cos, sigma, prior, blind, n, cos_table, cap, out_idx):
    """Per observation of step n, its cost at every fine angle (sub-bins)."""
    lo, hi = first[n], first[n + 1]
    m = hi - lo
    nf = cos_table.size
    tab = np.empty((m, nf))
    for q in range(m):
        o = lo + q
        out_idx[q] = o
        if blind[o]:  # no floor in view (a hinge)
            for f in range(nf):
                h = max(abs(cos_table[f]) - cos[o, 0], 0.0) / sigma[o, 0]
                tab[q, f] = min(0.5 * h * h, cap)
            continue
        for f in range(nf):
            c = cos_table[f]
            best = cap
            for j in range(cos.shape[1]):
                if cos[o, j] > 2.0:
                    continue
                e = (cos[o, j] - c) / sigma[o, j]
                val = 0.5 * e * e + prior[o, j]
                if val < best:
                    best = val
            tab[q, f] = best
    return tab


@njit(cache=True)
def _viterbi(
    a,
    end,
    first,
    frac,
    cos,
    sigma,
    prior,
    blind,
    rest_step,
    cos_table,
    bins,
    sub,
    v_max,
    sig_v,
    lin_v,
    cap,
    rest_cost,
    motion_cost,
    start_i,
    start_v,
):
    """Steps a..end; returns (angle bin mod one turn, speed) per step, total cost, and each
    step's observation cost along the path."""
    nv = v_max + 1
    n_loc = end - a + 1
    inf = 1e300
    D = np.full((bins, nv), inf)
    if start_i < 0:
        D[:, :] = 0.0
    else:
        D[start_i % bins, min(start_v, v_max)] = 0.0
    back = np.zeros((n_loc, bins, nv), np.int8)
    idx = np.empty(first.size + 1, np.int64)
    # speed-change cost: Huber in bins (quadratic core, linear tails)
    q0 = int(np.floor(lin_v))
    slope = lin_v / (sig_v * sig_v)
    core = np.empty(2 * q0 + 1)
    for d in range(-q0, q0 + 1):
        core[d + q0] = 0.5 * (d / sig_v) ** 2
    tail0 = 0.5 * (lin_v / sig_v) ** 2 - slope * lin_v  # cost(d) = tail0 + slope |d| for |d| > q0
    new = np.empty((bins, nv))
    O = np.empty((bins, nv))
    pre = np.empty(nv)
    pre_arg = np.empty(nv, np.int64)
    suf = np.empty(nv)
    suf_arg = np.empty(nv, np.int64)
    for k in range(1, n_loc):
        n = a + k - 1  # the step from T_n to T_n+1
        m = first[n + 1] - first[n]
        tab = _obs_table(first, frac, cos, sigma, prior, blind, n, cos_table, cap, idx)
        nf = cos_table.size
        for i in range(bins):
            for v in range(nv):
                s = 0.0
                for q in range(m):
                    pos = (i + v * frac[idx[q]]) * sub
                    f = int(pos + 0.5) % nf
                    s += tab[q, f]
                O[i, v] = s
        rs = rest_step[n + 1]
        for i0 in range(bins):  # source angle bin
            # prefix min of D - slope v (targets far above) and suffix min of D + slope v
            best, arg = inf, -1
            for v in range(nv):
                val = D[i0, v] - slope * v
                if val < best:
                    best, arg = val, v
                pre[v], pre_arg[v] = best, arg
            best, arg = inf, -1
            for v in range(nv - 1, -1, -1):
                val = D[i0, v] + slope * v
                if val < best:
                    best, arg = val, v
                suf[v], suf_arg[v] = best, arg
            for v2 in range(nv):  # target speed; the target bin is i0 + v2
                best, arg = inf, -1
                for d in range(-q0, q0 + 1):
                    v = v2 - d
                    if v < 0 or v >= nv:
                        continue
                    val = D[i0, v] + core[d + q0]
                    if val < best:
                        best, arg = val, v
                if v2 - q0 - 1 >= 0:  # sources slower by more than q0: accelerating hard
                    val = pre[v2 - q0 - 1] + slope * v2 + tail0
                    if val < best:
                        best, arg = val, pre_arg[v2 - q0 - 1]
                if v2 + q0 + 1 < nv:  # sources faster by more than q0: braking
                    val = suf[v2 + q0 + 1] - slope * v2 + tail0
                    if val < best:
                        best, arg = val, suf_arg[v2 + q0 + 1]
                extra = O[i0, v2]
                if rs == 1:
                    extra += rest_cost * v2
                elif rs == 2 and v2 == 0:
                    extra += motion_cost
                i2 = (i0 + v2) % bins
                cand = best + extra
                new[i2, v2] = cand
                back[k, i2, v2] = arg
        for i in range(bins):
            for v in range(nv):
                D[i, v] = new[i, v]
    # backtrack from the cheapest final state
    best, bi, bv = inf, 0, 0
    for i in range(bins):
        for v in range(nv):
            if D[i, v] < best:
                best, bi, bv = D[i, v], i, v
    path_i = np.empty(n_loc, np.int64)
    path_v = np.empty(n_loc, np.int64)
    i, v = bi, bv
    for k in range(n_loc - 1, 0, -1):
        path_i[k], path_v[k] = i, v
        vprev = back[k, i, v]
        i = (i - v) % bins
        v = vprev
    path_i[0], path_v[0] = i, v
    oc = np.zeros(n_loc)
    for k in range(1, n_loc):  # each step's observation cost along the path
        n = a + k - 1
        m = first[n + 1] - first[n]
        tab = _obs_table(first, frac, cos, sigma, prior, blind, n, cos_table, cap, idx)
        s = 0.0
        for q in range(m):
            pos = (path_i[k - 1] + path_v[k] * frac[idx[q]]) * sub
            s += tab[q, int(pos + 0.5) % cos_table.size]
        oc[k] = s
    return path_i, path_v, best, oc
