"""The uncertainty of a slope-heading solve: Laplace sigmas of theta and the slow states from the
Gauss-Newton matrix at the solution, each source's contribution (how much every state's sigma
grows without it) and information share, and the sigma of the heading's and drift's change."""

from __future__ import annotations

import numpy as np

from ..numerics import irls_weight
from .kinematics import HEADING, LATERAL, STATE_NAMES
from .problem import Context, Evaluator, assemble
from .solvers import SchurSolver


def uncertainty(ctx: Context, z: np.ndarray, sources: set[str], *, with_sources: bool = True):
    """Laplace sigmas (scaled by the fit's chi^2 per degree of freedom when above 1), and for
    each source the growth of every state's median sigma without it."""
    L = ctx.layout
    ev = Evaluator(ctx)
    terms = ev.terms(z, jacobian=True)
    schur = SchurSolver(L)
    _, _, _, H = assemble(terms, L.size, newton=False, majoriser=True)
    fac = schur.factor(H)
    sig_t, sig_s, cov = schur.marginal_sigma(fac, covariance=True)
    m = sum(t.u.size for t in terms)
    chi2 = sum(float(np.sum(irls_weight(t.loss, t.u, t.delta) * t.u**2)) for t in terms) / max(
        m - L.size, 1
    )
    f = np.sqrt(max(chi2, 1.0))
    sig_t, sig_s = sig_t * f, sig_s * f
    K = L.n_knots
    changes = _change_sigmas(cov * f * f, K, ctx.grid.step_m)

    def med(sig_slow: np.ndarray) -> dict[str, float]:
        s = sig_slow[: 5 * K].reshape(5, K).T
        return {name: float(np.median(s[1:-1, j])) for j, name in enumerate(STATE_NAMES)}

    base = med(sig_s)
    base["theta"] = float(np.median(sig_t))
    contributions: dict[str, dict[str, float]] = {}
    shares: dict[str, dict[str, float]] = {}
    info = {}
    for src in ("floor", "ceiling", "verticals", "registration", "prior") if with_sources else ():
        sel = [t for t in terms if t.source == src]
        if not sel:
            continue
        Hs, _, _ = assemble(sel, L.size, newton=False)
        d = Hs.diagonal()[L.n_theta : L.n_theta + 5 * K].reshape(5, K)
        info[src] = {name: float(d[j].sum()) for j, name in enumerate(STATE_NAMES)}
        info[src]["theta"] = float(Hs.diagonal()[: L.n_theta].sum())
        if src == "prior" or src not in sources | {"floor"}:
            continue
        _, _, _, Hx = assemble(terms, L.size, newton=False, exclude=src, majoriser=True)
        try:
            tx, sx = schur.marginal_sigma(schur.factor(Hx))
            without = med(sx * f)
            without["theta"] = float(np.median(tx * f))
            contributions[src] = {
                k: (without[k] / base[k] if base[k] > 0 else float("nan")) for k in base
            }
        except (np.linalg.LinAlgError, ValueError):
            contributions[src] = {k: float("inf") for k in base}
    for name in (*STATE_NAMES, "theta"):
        total = sum(v[name] for v in info.values())
        for src, v in info.items():
            shares.setdefault(src, {})[name] = v[name] / total if total > 0 else 0.0
    return sig_t, sig_s, contributions, shares, changes


def _change_sigmas(
    cov: np.ndarray, K: int, step: float, length_m: float = 10.0
) -> dict[str, float]:
    """Median one-sigma of the heading's and the lateral drift's change over ``length_m`` (what
    the paper's 'per 10 m' measures), from the slow states' covariance."""
    lag = round(length_m / step)
    if K <= lag + 2:
        return {}
    out = {}
    for name, j in (("heading_change_10m_rad", HEADING), ("lateral_change_10m_m", LATERAL)):
        i = j * K + np.arange(1, K - lag - 1)
        var = cov[i, i] + cov[i + lag, i + lag] - 2 * cov[i, i + lag]
        out[name] = float(np.median(np.sqrt(np.maximum(var, 0.0))))
    return out
