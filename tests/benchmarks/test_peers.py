"""The benchmark peers (benchmarks/peers.py) recover known smooth truths and stay monotone.

Truth: a wheel turning at 0.8 turn/s with an off-centre mass (theta = phi + 0.3 sin phi), 95
samples per second for 8 s, 5 mrad white noise and gaps where a VILMA capture sees no floor
(the scan plane parallel to it: every quarter turn, a tenth of a turn is missing). Bound: the
RMS error at every instant (the gaps included) is under half the input noise (2.5 mrad); for the
l1 trend filter, whose model is piecewise linear (constant speed between kinks), under 0.8 of it
(4 mrad).
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from numpy.testing import assert_allclose

from benchmarks import peers
from vilma_opt.errors import DataError

from ..optional import missing

NOISE_RAD = 0.005
RATE_HZ = 95.0

PEER_FUNCTIONS = [
    peers.isotonic_spline,
    peers.whittaker_monotone,
    peers.rts_constant_acceleration,
    peers.l1_trend_filter,
]


@pytest.fixture(params=PEER_FUNCTIONS, ids=lambda f: f.__name__)
def peer(request):
    """Each peer. The l1 trend filter's package is in ``.[dev]``: absent, its tests skip, or fail
    where VILMA_REQUIRE_CLIENTS=1 (CI)."""
    if request.param is peers.l1_trend_filter and importlib.util.find_spec("trendfilter") is None:
        missing("Python module trendfilter", "pip install -e '.[dev]'")
    return request.param


def _truth(t: np.ndarray) -> np.ndarray:
    phi = 2 * np.pi * 0.8 * t
    return phi + 0.3 * np.sin(phi)


def _noisy(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 8.0, 1.0 / RATE_HZ)
    y = _truth(t) + rng.normal(0.0, NOISE_RAD, t.size)
    quarter = np.mod(_truth(t), np.pi / 2)
    y[np.abs(quarter - np.pi / 4) < np.pi / 20] = np.nan  # the scanner parallel to the floor
    return t, y


def test_peer_recovers_smooth_monotone_truth(peer):
    t, y = _noisy()
    out = peer(t, y)
    assert_allclose(out.t_s, t)
    err = out.theta_rad - _truth(t)
    bound = 0.8 if peer is peers.l1_trend_filter else 0.5
    assert np.sqrt(np.mean(err**2)) < bound * NOISE_RAD


def test_peer_output_never_decreases(peer):
    # A wheel at rest between two rolls, sampled with noise far above its motion: the raw
    # samples go backwards all the time, a peer's output never does.
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 4.0, 1.0 / RATE_HZ)
    truth = np.where(t < 1.0, 3 * t, np.where(t < 3.0, 3.0, 3.0 + 3 * (t - 3.0)))
    out = peer(t, truth + rng.normal(0.0, 0.02, t.size))
    assert np.all(np.diff(out.theta_rad) >= 0.0)


def test_rts_is_exact_on_a_noise_free_constant_acceleration_signal():
    t = np.arange(0.0, 5.0, 1.0 / RATE_HZ)
    theta = 0.3 + 2.0 * t + 0.5 * 1.5 * t**2
    out = peers.rts_constant_acceleration(t, theta, noise_rad=1e-6)
    assert_allclose(out.theta_rad, theta, atol=1e-8)


def test_rts_bridges_a_gap_with_the_model():
    t = np.arange(0.0, 5.0, 1.0 / RATE_HZ)
    theta = 2.0 * t + 0.75 * t**2
    gappy = np.where((t > 2.0) & (t < 3.0), np.nan, theta)
    out = peers.rts_constant_acceleration(t, gappy, noise_rad=1e-6)
    assert_allclose(out.theta_rad, theta, atol=1e-6)


def test_whittaker_is_exact_on_a_zero_jerk_signal():
    t = np.arange(0.0, 5.0, 1.0 / RATE_HZ)
    theta = 1.0 + 2.0 * t + 0.75 * t**2  # its jerk is zero, so the penalty does not pull
    out = peers.whittaker_monotone(t, theta, noise_rad=1e-3)
    assert_allclose(out.theta_rad, theta, atol=1e-9)


def test_robust_noise_measures_white_noise_on_a_smooth_motion():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 30.0, 1.0 / RATE_HZ)
    y = _truth(t) + rng.normal(0.0, NOISE_RAD, t.size)
    assert peers.robust_noise_rad(y) == pytest.approx(NOISE_RAD, rel=0.1)


def test_monotone_clamp_is_the_running_maximum():
    assert_allclose(peers.monotone_clamp(np.array([0.0, 2.0, 1.0, 3.0])), [0.0, 2.0, 2.0, 3.0])


def test_peer_rejects_mismatched_input():
    with pytest.raises(DataError, match=r"\(P,\) times and \(P,\) theta"):
        peers.whittaker_monotone(np.arange(10.0), np.arange(9.0))


def test_peer_rejects_unordered_times():
    with pytest.raises(DataError, match="strictly increasing"):
        peers.rts_constant_acceleration(np.array([0.0, 2.0, 1.0, 3.0]), np.arange(4.0))


def test_peer_needs_enough_observed_samples():
    y = np.full(20, np.nan)
    y[:2] = [0.0, 0.1]
    with pytest.raises(DataError, match="2 observed theta samples"):
        peers.isotonic_spline(np.arange(20.0), y)
