"""The stated refinement problem (vilma_opt/refine/problem.py): its cost is the one written in
the docstrings, and the gradient and curvature the solver steps with are that cost's.

A small problem by hand: 12 instants, a few floor observations, the start anchor and two rest
pairs. The prior terms are quadratic, so central differences of the cost give their gradient
and curvature to rounding (1e-6 relative here).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vilma_opt.numerics import Loss
from vilma_opt.refine.problem import Problem

TAU = np.linspace(0.0, 1.1, 12)
REST_SIGMA = 2e-3
ANCHOR = (0.05, 0.01, 5e-3)  # theta(0.05 s) = 0.01 rad within 5 mrad


def _problem(**changes) -> Problem:
    values = dict(
        tau_s=TAU,
        obs_t_s=np.array([0.12, 0.33, 0.61, 0.95]),
        obs_a_m=np.array([-0.30, -0.31, -0.29, -0.33]),
        obs_b_m=np.array([0.01, -0.02, 0.0, 0.015]),
        obs_scale_m=np.array([0.002, 0.003, 0.002, 0.004]),
        r0_m=0.2502,
        sigma_jerk=50.0,
        data_loss=Loss.QUADRATIC,
        data_delta=3.0,
        jerk_loss=Loss.QUADRATIC,
        jerk_delta=3.0,
        allow_backwards=False,
        start_anchor=ANCHOR,
        rest_pairs=np.array([3, 7]),  # theta_4 = theta_3 and theta_8 = theta_7
        rest_sigma=REST_SIGMA,
    )
    return Problem(**(values | changes))


def _theta() -> np.ndarray:
    return 0.6 * TAU + 0.05 * np.sin(7 * TAU)


def _prior_cost(theta: np.ndarray) -> float:
    """The anchor and the rests, written out: 0.5 ((theta(t_a) - value) / sigma)^2 with theta(t_a)
    linear between the two instants around t_a, plus 0.5 sum ((theta_k+1 - theta_k) / sigma)^2."""
    t, value, sigma = ANCHOR
    at = np.interp(t, TAU, theta)
    rests = (theta[[4, 8]] - theta[[3, 7]]) / REST_SIGMA
    return 0.5 * ((at - value) / sigma) ** 2 + 0.5 * float(np.sum(rests**2))


def test_cost_counts_the_anchor_and_the_rests_as_written():
    problem, theta = _problem(), _theta()
    W, D3 = problem.interp_matrix(), problem.jerk_matrix()
    data, _ = problem.cost_terms(theta, W, D3)
    floor_only, _ = _problem(start_anchor=None, rest_pairs=None).cost_terms(theta, W, D3)
    np.testing.assert_allclose(data - floor_only, _prior_cost(theta), rtol=1e-12)
    np.testing.assert_allclose(
        problem.rest_residuals(theta), (theta[[4, 8]] - theta[[3, 7]]) / REST_SIGMA, rtol=1e-12
    )


def test_prior_gradient_and_curvature_are_the_costs():
    """What the Gauss-Newton steps add for the anchor and the rests (prior_gradient,
    prior_bands in upper banded layout: row 3 the diagonal, row 2 the first superdiagonal) is
    the gradient and Hessian of the prior cost above."""
    problem, theta = _problem(), _theta()
    h, eye = 1e-6, np.eye(TAU.size)

    def f(*steps):
        return _prior_cost(theta + h * sum(steps))

    grad = np.array([(f(e) - f(-e)) / (2 * h) for e in eye])
    np.testing.assert_allclose(problem.prior_gradient(theta), grad, rtol=1e-6, atol=1e-3)
    hess = np.array(
        [[(f(a, b) - f(a, -b) - f(-a, b) + f(-a, -b)) / (4 * h * h) for b in eye] for a in eye]
    )
    bands = problem.prior_bands()
    np.testing.assert_allclose(bands[3], np.diag(hess), rtol=1e-5)
    np.testing.assert_allclose(bands[2, 1:], np.diag(hess, 1), rtol=1e-5, atol=1e-3 * hess.max())
    assert not bands[:2].any()  # nothing couples instants two or more apart


def _dense(bands: np.ndarray) -> np.ndarray:
    """The symmetric matrix of upper banded storage: bands[3 - o, j] = H[j - o, j]."""
    n = bands.shape[1]
    H = np.zeros((n, n))
    for o in range(4):
        H += np.diag(bands[3 - o, o:], o)
        if o:
            H += np.diag(bands[3 - o, o:], -o)
    return H


def _with_blind() -> Problem:
    """Two "no floor in view" rows after the floor rows: |cos theta| <= 0.2 and <= 0.95."""
    p = _problem()
    return _problem(
        obs_t_s=np.r_[p.obs_t_s, 0.45, 0.8],
        obs_a_m=np.r_[p.obs_a_m, 0.2, 0.95],
        obs_b_m=np.r_[p.obs_b_m, 0.0, 0.0],
        obs_scale_m=np.r_[p.obs_scale_m, 0.01, 0.01],
        obs_blind=np.array([False] * 4 + [True, True]),
    )


def test_residuals_slopes_and_curvatures_are_consistent():
    """Floor rows: r = (R0 + a cos th - b sin th) / s; blind rows: the hinge
    max(0, |cos th| - a) / s, active at one of the two instants chosen here. data_slope is
    dr/dth and data_curvature d2r/dth2 (zero on the hinge rows), by central differences."""
    problem, theta = _with_blind(), _theta()
    W, D3 = problem.interp_matrix(), problem.jerk_matrix()
    th = W @ theta
    r, e = problem.residuals(theta, W, D3)
    a, b, s = problem.obs_a_m, problem.obs_b_m, problem.obs_scale_m
    floor = (0.2502 + a * np.cos(th) - b * np.sin(th)) / s
    hinge = np.maximum(np.abs(np.cos(th)) - a, 0.0) / s
    np.testing.assert_allclose(r, np.where(problem.obs_blind, hinge, floor), rtol=1e-12)
    assert (hinge[4:] > 0).tolist() == [True, False]  # one active, one slack
    np.testing.assert_allclose(e, D3 @ theta / 50.0, rtol=1e-12)
    # d/d th_m through theta: move theta uniformly, which moves every th_m by the same h
    h = 1e-6
    r_up = problem.residuals(theta + h, W, D3)[0]
    r_dn = problem.residuals(theta - h, W, D3)[0]
    np.testing.assert_allclose(problem.data_slope(theta, W), (r_up - r_dn) / (2 * h), rtol=1e-6)
    curvature = (problem.data_slope(theta + h, W) - problem.data_slope(theta - h, W)) / (2 * h)
    np.testing.assert_allclose(
        problem.data_curvature(theta, W)[:4], curvature[:4], rtol=1e-5
    )
    assert not problem.data_curvature(theta, W)[4:].any()


@pytest.mark.parametrize("n", [3, 4, 12])
def test_normal_bands_are_the_gauss_newton_matrix(n):
    """J' diag(wd) J + D3' diag(wj) D3 / sigma_jerk^2, J = diag(data_slope) W, with arbitrary
    robust weights, in the banded layout the solver factors; with 4 instants one jerk row, with
    3 none."""
    tau = TAU[:n]
    problem, theta = _with_blind(), _theta()
    problem = replace(problem, tau_s=tau, start_anchor=None, rest_pairs=None)
    theta = theta[:n]
    W, D3 = problem.interp_matrix(), problem.jerk_matrix()
    assert D3.shape == (max(n - 3, 0), n)
    wd = np.linspace(0.2, 1.0, problem.obs_t_s.size)
    wj = np.linspace(1.0, 0.4, max(n - 3, 0))
    J = problem.data_slope(theta, W)[:, None] * W.toarray()
    D = D3.toarray() / 50.0
    expected = J.T @ (wd[:, None] * J) + D.T @ (wj[:, None] * D)
    H = _dense(problem.normal_bands(theta, W, wd, wj))
    np.testing.assert_allclose(H, expected, rtol=1e-10, atol=1e-10 * np.abs(expected).max())


def test_without_anchor_or_rests_the_prior_is_zero():
    problem, theta = _problem(start_anchor=None, rest_pairs=None), _theta()
    bands = problem.prior_bands()
    assert bands.shape == (4, TAU.size) and not bands.any()
    assert not problem.prior_gradient(theta).any()
    anchored = _problem(rest_pairs=None)
    t, value, sigma = ANCHOR
    k = np.searchsorted(TAU, t) - 1
    a = (t - TAU[k]) / (TAU[k + 1] - TAU[k])
    at = (1 - a) * theta[k] + a * theta[k + 1]
    expected = np.zeros(TAU.size)
    expected[[k, k + 1]] = np.array([1 - a, a]) * (at - value) / sigma**2
    np.testing.assert_allclose(anchored.prior_gradient(theta), expected, rtol=1e-12)


def test_robust_costs_use_their_corners():
    """With Huber losses the data and jerk costs are sum rho(u, delta) with each term's own
    corner (10 and 0.2 here): quadratic inside, linear beyond."""
    problem = _problem(
        data_loss=Loss.HUBER,
        data_delta=10.0,
        jerk_loss=Loss.HUBER,
        jerk_delta=0.2,
        start_anchor=None,
        rest_pairs=None,
    )
    theta = _theta()
    W, D3 = problem.interp_matrix(), problem.jerk_matrix()
    r, e = problem.residuals(theta, W, D3)

    def huber(u, d):
        a = np.abs(u)
        return float(np.sum(np.where(a <= d, 0.5 * u * u, d * (a - 0.5 * d))))

    for u, d in ((r, 10.0), (e, 0.2)):  # each loss on both sides of its corner
        assert np.abs(u).min() < d < np.abs(u).max()
    data, jerk = problem.cost_terms(theta, W, D3)
    np.testing.assert_allclose([data, jerk], [huber(r, 10.0), huber(e, 0.2)], rtol=1e-12)


def test_build_problem_states_the_observations_blind_rows_and_rests():
    """build_problem's data rows: each floor observation with the residual scale
    sqrt(sigma^2 + flatness^2 + excess^2), excess = the scatter beyond 2 range sigmas (a bonnet
    counts in full); after them the blind instants as |cos theta| <= cos_max hinge rows within
    their sigma; the rest pairs as indices; the losses and scales from the config."""
    from vilma_opt.config import RefineConfig
    from vilma_opt.refine.api import Blind, Rests, build_problem
    from vilma_opt.refine.observe import FloorObservations
    from vilma_opt.testing.analytic import small_device

    config = RefineConfig()
    device = small_device(601)
    obs = FloorObservations(
        t_s=np.array([0.1, 0.4]),
        a_m=np.array([-0.3, -0.31]),
        b_m=np.array([0.01, -0.02]),
        sigma_m=np.array([2e-4, 3e-4]),
        n_points=np.array([30, 40]),
        profile=np.array([1, 4]),
        spread_m=np.array([0.003, 0.010]),  # below and above 2 x 2 mm
    )
    pairs = np.zeros(TAU.size - 1, bool)
    pairs[[2, 5]] = True
    problem = build_problem(
        TAU,
        obs,
        device,
        config,
        start_anchor=ANCHOR,
        rests=Rests(pairs, sigma_rad=3e-4),
        blind=Blind(np.array([0.7, 0.9]), cos_max=0.15, sigma=0.02),
    )
    noise, flat = config.range_noise_m, config.floor_flatness_m
    excess = np.maximum(obs.spread_m - 2 * noise, 0.0)
    assert excess[0] == 0.0 and excess[1] > 0
    np.testing.assert_array_equal(problem.obs_t_s, [0.1, 0.4, 0.7, 0.9])
    np.testing.assert_array_equal(problem.obs_a_m, [-0.3, -0.31, 0.15, 0.15])
    np.testing.assert_array_equal(problem.obs_b_m, [0.01, -0.02, 0.0, 0.0])
    np.testing.assert_allclose(
        problem.obs_scale_m,
        np.r_[np.sqrt(obs.sigma_m**2 + flat**2 + excess**2), 0.02, 0.02],
        rtol=1e-15,
    )
    assert problem.obs_blind.dtype == bool  # a mask: residuals index with it
    assert problem.obs_blind.tolist() == [False, False, True, True]
    np.testing.assert_array_equal(problem.tau_s, TAU)
    assert problem.rest_pairs.tolist() == [2, 5] and problem.rest_sigma == 3e-4
    assert problem.start_anchor == ANCHOR and problem.r0_m == device.rolling_radius_m
    assert problem.sigma_jerk == config.jerk_scale_rad_s3
    assert problem.data_loss.value == config.data_loss.value
    assert problem.jerk_loss.value == config.jerk_loss.value
    assert (problem.data_delta, problem.jerk_delta) == (
        config.data_robust_delta,
        config.jerk_huber_delta,
    )
    assert problem.allow_backwards is config.allow_backwards
    for rests in (None, Rests(np.zeros(TAU.size - 1, bool))):
        plain = build_problem(TAU, obs, device, config, rests=rests)
        assert plain.obs_blind is None and plain.rest_pairs is None and plain.start_anchor is None
