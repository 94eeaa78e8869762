"""The paper's theta estimate (Sec. 3.2) against analytic ground truth.

The analytic captures (vilma_opt/testing/analytic.py) trace every beam exactly, so each error
below is the method's own: Eq. 6 is exact on the up channel's zenith beam, the down channel's Eq. 6 is an
approximation whose size we compute, and range noise enters through arccos's steepness at the
vertical. Bounds were measured (seeds 0-2) and are stated with their margin where asserted.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from vilma_opt.config import DeviceConfig, EstimateConfig, InitialPhase
from vilma_opt.errors import InputFileError
from vilma_opt.estimate import (
    Phase,
    channel_distances,
    enforce_monotonic,
    estimate_theta,
    patch_unstable,
    theta_accel,
    tilt_from_distance,
)
from vilma_opt.model import Capture
from vilma_opt.testing.analytic import (
    Corridor,
    Motion,
    analytic_capture,
    constant_speed,
    pushed_motion,
    small_device,
)
from vilma_opt.testing.simulated import simulate_scene, with_geometric_r2

HALLWAY = Corridor()
CAR_PARK = Corridor(
    half_width_m=3.0,
    ceiling_m=2.7,
    start_wall_y_m=-6.0,
    end_wall_y_m=20.0,
    slope_rad=0.03,
    sensor_x_m=-0.8,
)


def _errors(ac, est) -> np.ndarray:
    return est.theta.theta_rad - ac.truth_at(est.theta.t_s)


def _stats(err: np.ndarray) -> tuple[float, float, float]:
    a = np.abs(err)
    return float(np.sqrt(np.mean(a**2))), float(np.percentile(a, 95)), float(a.max())


def _down_channel_bias_rad(device: DeviceConfig) -> float:
    """The largest error of Eq. 6 in the down channel, from the geometry alone.

    Upright at tilt psi the nearest floor beam of the down channel is its outermost one, at
    ``c = |cos a_edge|`` from the scanner's axis: ``d_m = (R0 / cos psi + R0 - R1) / c``. With R2
    its value at psi = 0, Eq. 6 reads ``arccos(1 / (1 + (1/cos psi - 1) / c))`` instead of psi.
    """
    c = (
        2 * device.rolling_radius_m - device.ptf_floor_distance_m
    ) / device.upright_down_channel_distance_m
    psi = np.linspace(0, math.radians(75), 2000)
    return float(np.max(np.arccos(1 / (1 + (1 / np.cos(psi) - 1) / c)) - psi))


def test_eq6_exact_on_the_zenith_beam():
    """The scan plane holds the wheel axis, so the zenith beam lies on the axis-floor line of Eq. 6."""
    dev = small_device(beams=601)  # odd: one beam exactly at the zenith
    ac = analytic_capture(constant_speed(0.8), 2.6, device=dev)
    cap = ac.capture
    col = int(np.argmin(np.abs(cap.angle_rad[0])))
    assert cap.angle_rad[0, col] == pytest.approx(0.0, abs=1e-12)
    r = cap.range_m[:, col]
    truth = ac.beam_theta_rad[:, col]
    phi = np.abs(np.angle(np.exp(1j * (truth - math.pi))))  # tilt from pointing straight down
    floor = (np.cos(truth) < 0) & (r < 1.0)  # zenith down, the floor within the channel's reach
    assert floor.sum() > 40
    tilt = tilt_from_distance(r[floor], dev.rolling_radius_m, dev.ptf_floor_distance_m)
    np.testing.assert_allclose(tilt, phi[floor], atol=1e-9)  # float64 rounding only


def test_eq6_eq7_exact_upside_down_with_instant_profiles():
    """All beams of a profile at once: the up channel's d_m is the zenith beam, theta is exact."""
    dev = small_device(beams=601)
    ac = analytic_capture(constant_speed(1.1), 3.0, device=dev, instantaneous=True)
    est = estimate_theta(ac.capture, dev)
    up = est.phase == Phase.UPSIDE_DOWN
    seen = up & ~est.no_floor
    assert seen.sum() > 100
    d_up, _ = channel_distances(ac.capture, dev)
    col = int(np.argmin(np.abs(ac.capture.angle_rad[0])))
    np.testing.assert_array_equal(d_up[seen], ac.capture.range_m[seen, col])
    truth = ac.truth_at(est.theta.t_s)
    # Eq. 7 with the phase tracked across PTF and 2 pi per turn: exact, over three turns.
    np.testing.assert_allclose(est.raw_theta_rad[seen], truth[seen], atol=1e-9)
    assert est.raw_theta_rad[seen].max() > 4 * math.pi


def test_down_channel_is_the_papers_approximation():
    """Noise-free, upright errors stay within the geometric bias of Eq. 6 (computed, about 2.4 deg)."""
    dev = small_device(beams=601)
    bias = _down_channel_bias_rad(dev)
    assert 0.03 < bias < 0.05
    ac = analytic_capture(constant_speed(1.0), 3.0, device=dev, instantaneous=True)
    est = estimate_theta(ac.capture, dev)
    seen = (est.phase == Phase.UPRIGHT) & ~est.no_floor
    err = np.abs(est.raw_theta_rad[seen] - ac.truth_at(est.theta.t_s)[seen])
    assert err.max() <= bias + 1e-6
    assert err.max() > 0.5 * bias  # the approximation is really there, not hidden


def test_runs_alternate_and_cumulate_turns():
    dev = small_device(beams=601)
    ac = analytic_capture(constant_speed(1.0), 4.0, device=dev)
    est = estimate_theta(ac.capture, dev)
    phases = [s.phase for s in est.segments]
    assert phases[0] is Phase.UPRIGHT
    assert all(a is not b for a, b in itertools.pairwise(phases))
    verticals = np.array([s.vertical_rad for s in est.segments])
    np.testing.assert_allclose(np.diff(verticals), math.pi)
    assert est.theta.theta_rad[-1] == pytest.approx(ac.truth_at(est.theta.t_s[-1:])[0], abs=0.05)
    diag = est.diagnostics()
    assert diag["turns"] == pytest.approx(4.0, abs=0.02)
    assert diag["run_phases"].startswith("UDUD")


def test_no_floor_profiles_are_where_the_scanner_lies_flat():
    """Both channels beyond 1.0 m happens only around theta = pi/2 and 3 pi/2 (+- about 20 deg)."""
    dev = small_device(beams=601)
    ac = analytic_capture(constant_speed(1.0), 3.0, device=dev)
    est = estimate_theta(ac.capture, dev)
    truth = ac.truth_at(est.theta.t_s)
    assert est.no_floor.mean() == pytest.approx(0.18, abs=0.04)
    from_flat = np.abs(np.angle(np.exp(1j * 2 * (truth[est.no_floor] - math.pi / 2)))) / 2
    assert from_flat.max() < math.radians(21)
    assert np.all(est.patched[est.no_floor])
    intervals = est.diagnostics()["no_floor_intervals_s"]
    assert len(intervals) == pytest.approx(2 * 3, abs=1)


@pytest.mark.parametrize(
    ("corridor", "name"), [(HALLWAY, "hallway"), (CAR_PARK, "sloped car park")]
)
@pytest.mark.parametrize("seed", [0, 1])
def test_baseline_error_with_pushes_stop_and_noise(corridor, name, seed):
    """Pushes, an off-centre mass, a stop, 1 mm noise, 2001 beams: the baseline's measured error.

    Measured (seeds 0-2, both scenes alike: theta is floor-relative, the slope only tilts the
    world): RMS 0.029-0.031 rad, p95 0.053-0.059 rad, max 0.125-0.134 rad. Asserted with 30 %
    margin. The floor of the error: the down-channel bias (0.041 rad) and, near each vertical,
    arccos's slope turning ~0.3 mm of range into ~0.05 rad.
    """
    dev = small_device(beams=2001)
    ac = analytic_capture(
        pushed_motion(), 7.5, device=dev, corridor=corridor, noise_m=0.001, seed=seed
    )
    est = estimate_theta(ac.capture, dev)
    rms, p95, worst = _stats(_errors(ac, est))
    assert rms < 0.040, name
    assert p95 < 0.077, name
    assert worst < 0.175, name
    assert np.all(np.diff(est.theta.theta_rad) >= 0)


def test_papers_rounded_r2_costs_accuracy():
    """R2 = 0.42 m against this geometry's 0.4277 m: Eq. 6 then never reads upright below ~14 deg."""
    dev_paper = DeviceConfig(beams_per_profile=1201)
    ac = analytic_capture(constant_speed(1.0), 3.0, device=dev_paper)
    est = estimate_theta(ac.capture, dev_paper)
    seen = (est.phase == Phase.UPRIGHT) & ~est.no_floor
    assert est.tilt_rad[seen].min() > math.radians(13)
    rms, _, worst = _stats(_errors(ac, est))
    assert 0.03 < rms < 0.07 and worst > 0.15  # measured 0.045 and 0.225 rad


@pytest.mark.parametrize("theta0", [1.0, 2.5, 4.0, 5.5, -0.4])
def test_detected_start_works_in_any_orientation(theta0):
    """DETECT starts in [-pi, pi) from the first run; measured RMS 0.024-0.027 rad for every start."""
    dev = small_device(beams=1201)
    motion = Motion(knots=((0.0, 5.0), (4.0, 4.0)), mass_wobble=0.2, theta0_rad=theta0)
    ac = analytic_capture(motion, 4.0, device=dev, noise_m=0.001)
    est = estimate_theta(ac.capture, dev, EstimateConfig(initial_phase=InitialPhase.DETECT))
    assert -math.pi <= est.theta.theta_rad[0] < math.pi
    err = _errors(ac, est)
    turns = np.round(np.median(err) / (2 * math.pi))
    rms, p95, _ = _stats(err - 2 * math.pi * turns)
    assert rms < 0.035 and p95 < 0.08


def test_zero_start_is_the_papers_assumption():
    """The paper's mode pins theta(0) = 0: right for an upright start, wrong by the start otherwise."""
    dev = small_device(beams=1201)
    ac = analytic_capture(Motion(knots=((0.0, 5.0), (4.0, 4.0)), theta0_rad=4.0), 4.0, device=dev)
    est = estimate_theta(ac.capture, dev)
    assert est.theta.theta_rad[0] == 0.0
    assert np.abs(_errors(ac, est)).max() > 3.0


def test_rest_before_the_vertical_is_not_a_pass():
    """A wheel that stops short of a vertical and stays there keeps the falling branch."""
    dev = small_device(beams=1201)
    stop = Motion(
        knots=((0.0, 0.0), (0.3, 0.0), (0.6, 6.0), (2.3, 0.0), (4.0, 0.0))
    )  # ends at 6.0 rad
    ac = analytic_capture(stop, 4.0, device=dev, noise_m=0.001)
    truth_end = ac.truth_at(np.array([4.0]))[0]
    assert (
        0.1 < (math.ceil(truth_end / math.pi) * math.pi - truth_end) < 1.0
    )  # at rest, short of it
    est = estimate_theta(ac.capture, dev)
    rest = est.theta.t_s > 2.35
    assert np.abs(est.theta.theta_rad[rest] - truth_end).max() < 0.05


def test_monotonic_is_a_running_maximum_keeping_gaps():
    out = enforce_monotonic(np.array([0.0, 0.2, 0.1, np.nan, 0.15, 0.5]))
    np.testing.assert_array_equal(out, [0.0, 0.2, 0.2, np.nan, 0.2, 0.5])


def test_accel_is_per_profile_squared_and_tolerates_a_dropped_profile():
    t = np.arange(20) / 95.0
    theta = 0.5 * 3.0 * t**2  # 3 rad/s^2
    t_gap = np.delete(t, 7)
    acc = theta_accel(t_gap, np.delete(theta, 7))
    np.testing.assert_allclose(acc, 3.0 / 95.0**2, rtol=1e-9)


def test_patch_interpolates_a_glitch_to_the_next_stable_set():
    t = np.arange(60) / 95.0
    truth = 2.0 * t
    theta = truth.copy()
    theta[30] += 0.25  # a glitch: after the running maximum |theta''| > pi/16 at 29 and 30
    theta[45] = np.nan  # no floor seen
    mono = enforce_monotonic(theta)
    out, patched = patch_unstable(
        t, mono, theta_accel(t, mono), threshold=math.pi / 16, over_points=10, start_anchor_rad=0.0
    )
    assert set(np.flatnonzero(patched)) >= {29, 30, 44, 45, 46}
    # The glitch leaves a plateau (running maximum) that the patch ramps into: the paper's limit.
    assert np.all(np.isfinite(out)) and np.all(np.diff(out) >= 0)
    np.testing.assert_allclose(out[44:47], truth[44:47], atol=1e-12)
    np.testing.assert_allclose(out[:29], truth[:29])


def test_short_stable_runs_are_not_stable_sets():
    t = np.arange(40) / 95.0
    acc = np.zeros(40)
    acc[[11, 22]] = 1.0  # 11 quiet points, then exactly 10 (not "over 10"), then 17
    theta = t.copy()
    _, patched = patch_unstable(t, theta, acc, threshold=0.2, over_points=10, start_anchor_rad=None)
    assert np.all(patched[11:23]) and not patched[10] and not patched[23]


def test_floor_never_seen_is_an_input_error():
    n, b = 30, 101
    angles = np.linspace(-2.6, 2.6, b)
    cap = Capture(
        profile_t_s=np.arange(n) / 95.0,
        angle_rad=np.broadcast_to(angles, (n, b)),
        range_m=np.full((n, b), 5.0),
        intensity=np.zeros((n, b), np.float32),
        valid=np.ones((n, b), bool),
        point_dt_s=np.zeros((n, b), np.float32),
        source="lifted.npz",
    )
    with pytest.raises(InputFileError, match=r"lifted\.npz: the floor is never seen"):
        estimate_theta(cap, DeviceConfig())


def test_simulated_hallway_short():
    """The simulator's hallway (2 mm noise, dropouts, mixed pixels; no short or rim returns),
    5 s at 601 beams.

    Measured: RMS 0.046 rad, p95 0.101, max 0.183 with R2 matched to the geometry (0.111, 0.27,
    0.28 with the paper's R2 = 0.42 m); asserted with about 40 % margin.
    """
    sim, device = simulate_scene("hallway", 5.0, 601)
    est = estimate_theta(sim.capture, with_geometric_r2(device))
    err = est.theta.theta_rad - sim.theta_floor_truth.interpolate(est.theta.t_s)
    rms, p95, worst = _stats(err)
    assert rms < 0.065 and p95 < 0.14 and worst < 0.26


@pytest.mark.slow
@pytest.mark.parametrize(
    ("scene", "bounds_matched", "bounds_paper"),
    [
        # measured (12 s, 2001 beams, seed 0): matched R2 0.040/0.095/0.19, paper R2 0.079/0.22/0.24
        ("hallway", (0.055, 0.13, 0.27), (0.11, 0.30, 0.34)),
        # measured: matched 0.043/0.097/0.21, paper 0.082/0.25/0.30 (vs the floor-relative truth)
        ("carpark", (0.06, 0.135, 0.29), (0.115, 0.33, 0.40)),
    ],
)
def test_simulated_scenes_baseline_error(scene, bounds_matched, bounds_paper):
    """RMS, p95 and max theta error against the simulator's floor-relative truth, 30-40 % margin."""
    sim, device = simulate_scene(scene, 12.0, 2001)
    for dev, bounds in ((with_geometric_r2(device), bounds_matched), (device, bounds_paper)):
        est = estimate_theta(sim.capture, dev)
        err = est.theta.theta_rad - sim.theta_floor_truth.interpolate(est.theta.t_s)
        rms, p95, worst = _stats(err)
        assert rms < bounds[0] and p95 < bounds[1] and worst < bounds[2], (scene, rms, p95, worst)


def test_short_returns_break_the_channel_minima_and_percentiles_hold():
    """0.2 % of returns short (30-100 % of their range, the independent simulator's rate;
    nothing else added): the paper's minimum takes one for the floor whenever a channel holds
    one, and its estimate fails for whole stretches (issue 14: 439 mrad RMS); the 5th percentile
    of each channel (the default of channel_statistic = percentile) outvotes them and stays
    within the clean run's bounds (0.065 rad RMS above). Measured, 8 s hallway at 1201 beams:
    minimum 0.34 rad RMS, 5th percentile 0.055 rad (the 2nd percentile, the 2nd-smallest of the
    up channel's 90 beams, still 0.175 rad; clean data: 0.039 and 0.055)."""
    from vilma_opt.config import ChannelStatistic, EstimateConfig

    sim, device = simulate_scene(
        "hallway", 8.0, 1201, sets=("simulate.sensor.short_return_probability=0.002",)
    )
    device = with_geometric_r2(device)
    errors = {}
    for stat in ChannelStatistic:
        est = estimate_theta(sim.capture, device, EstimateConfig(channel_statistic=stat))
        err = est.theta.theta_rad - sim.theta_floor_truth.interpolate(est.theta.t_s)
        errors[stat] = _stats(err)[0]
    assert errors[ChannelStatistic.MINIMUM] > 0.3, errors
    assert errors[ChannelStatistic.PERCENTILE] < 0.065, errors


def test_channel_percentile_is_an_order_statistic():
    """d_m with channel_statistic = percentile is that percentile (lower) of the channel's valid
    ranges; the minimum is the literal minimum; a channel without valid beams is inf."""
    from vilma_opt.estimate import channel_distances

    n, b = 4, 400
    angles = np.linspace(-2.6, 2.6, b)
    rng = np.random.default_rng(0)
    r = rng.uniform(0.5, 3.0, (n, b))
    valid = np.ones((n, b), bool)
    valid[3] = False
    cap = Capture(
        profile_t_s=np.arange(n) / 95.0,
        angle_rad=np.broadcast_to(angles, (n, b)),
        range_m=r,
        intensity=np.zeros((n, b), np.float32),
        valid=valid,
        point_dt_s=np.zeros((n, b), np.float32),
    )
    device = DeviceConfig()
    up = np.abs(angles) <= np.radians(device.up_channel_width_deg) / 2
    d_min, _ = channel_distances(cap, device)
    d_pct, _ = channel_distances(cap, device, percentile=10.0)
    for k in range(3):
        vals = np.sort(r[k, up])
        assert d_min[k] == vals[0]
        assert d_pct[k] == vals[int(np.floor(0.10 * (vals.size - 1)))]
    assert np.isinf(d_min[3]) and np.isinf(d_pct[3])
