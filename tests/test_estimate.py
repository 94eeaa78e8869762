"""The paper's theta estimate (Sec. 3.2) against analytic ground truth.

The analytic captures (vilma_opt/testing/analytic.py) trace every beam exactly, so each error
below is the method's own: Eq. 6 is exact on the up channel's zenith beam, the down channel's Eq. 6 is an
approximation whose size we compute, and range noise enters through arccos's steepness at the
vertical. Accuracy bounds are derived from the noise model and the geometry
(:func:`_raw_error_bound`, :func:`_treated_error_bounds`); the measured errors, and the guard
against their growing, are in benchmarks/estimate_baseline.py.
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
    estimate_from_channels,
    enforce_monotonic,
    estimate_theta,
    patch_unstable,
    theta_accel,
    tilt_from_distance,
)
from vilma_opt.model import Capture
from vilma_opt.testing.analytic import (
    SLOPED_CAR_PARK,
    Corridor,
    Motion,
    analytic_capture,
    constant_speed,
    pushed_motion,
    small_device,
)
from vilma_opt.testing.simulated import simulate_scene, with_geometric_r2
from vilma_opt.testing.theta import up_to_whole_turns

HALLWAY = Corridor()
CAR_PARK = SLOPED_CAR_PARK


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


def _eq6_bias_rad(device: DeviceConfig, geometric_r2_m: float) -> float:
    """The down channel's Eq. 6 bias with the device's R2 when the geometry's upright minimum is
    ``geometric_r2_m`` (the largest |Eq. 6 - psi| over tilts up to 80 deg; see above)."""
    r0, r1 = device.rolling_radius_m, device.ptf_floor_distance_m
    c = (2 * r0 - r1) / geometric_r2_m
    psi = np.linspace(0, math.radians(80), 4000)
    d_m = (r0 / np.cos(psi) + r0 - r1) / c
    tilt = tilt_from_distance(d_m, r0, device.upright_down_channel_distance_m)
    return float(np.max(np.abs(tilt - psi)))


def _raw_error_bound(ac, est, noise_m: float, geometric_r2_m: float) -> np.ndarray:
    """(P,) bound on |Eq. 7 - truth| per profile, from the geometry and the noise model alone.

    * range noise: every return within 6 sigma of its true range (Gaussian: 2e-9 per return,
      ~1e-4 over a capture's channel beams), so d_m, a minimum over the channel, is within
      e = 6 sigma (+ 10 um for the beam spacing) of the true nearest range, and Eq. 6's error is
      at most ``|arccos(R0 / (d +- e + R0 - R_i)) - arccos(R0 / (d + R0 - R_i))|`` at the
      measured d_m (arccos is monotonic);
    * the down channel's Eq. 6 bias (:func:`_eq6_bias_rad`, 0 in the up channel: the zenith beam
      is exact);
    * timing: theta is the zenith beam's instant, the channel's nearest return is up to half the
      sweep away (150/360 of a profile period for the down channel's outer beam, 11.25/360 for
      the up channel), so omega times that offset;
    * the branch: where the true d_m is within 2 e of its minimum the measured minimum (the split)
      can fall on either side, and a profile on the wrong side reads ``v -+ tilt`` instead of
      ``v +- tilt``: 2 tilt more.
    """
    dev = ac.device
    r0 = dev.rolling_radius_m
    truth = ac.truth_at(est.theta.t_s)
    omega = np.abs(np.gradient(truth, est.theta.t_s))
    omega = np.maximum.reduce([np.roll(omega, k) for k in (-1, 0, 1)])
    upright = est.phase == Phase.UPRIGHT
    sweep_s = np.where(upright, dev.field_of_view_deg / 2, dev.up_channel_width_deg / 2) / (
        360 * dev.profile_rate_hz
    )
    e = 6 * noise_m + 1e-5
    d = np.where(upright, est.d_down_m, est.d_up_m)
    r_i = np.where(upright, dev.upright_down_channel_distance_m, dev.ptf_floor_distance_m)
    tilt = tilt_from_distance(d, r0, r_i)
    noise = np.maximum(
        np.abs(tilt_from_distance(d + e, r0, r_i) - tilt),
        np.abs(tilt_from_distance(d - e, r0, r_i) - tilt),
    )
    bound = np.where(upright, _eq6_bias_rad(dev, geometric_r2_m), 0.0) + noise + omega * sweep_s
    true_tilt = np.abs(np.angle(np.exp(1j * (truth - np.where(upright, 0.0, math.pi)))))
    branch_zone = math.acos(r0 / (r0 + 2 * e)) + bound
    return bound + np.where(true_tilt <= branch_zone, 2 * true_tilt, 0.0)


def _treated_error_bounds(est, truth: np.ndarray, raw_bound: np.ndarray):
    """(lower, upper) bounds on final - truth per profile, propagated from ``raw_bound`` through
    the noise treatment's structure: the running maximum (``mono_i = max_{k<=i} raw_k``, so
    ``-b_i <= mono_i - truth_i <= max_{k<=i}(truth_k + b_k) - truth_i``), linear patches between
    unpatched profiles (their ends' bounds interpolated, plus the truth's distance from its
    chord) and the ZERO anchor theta(0) = 0. NaN where the tail is extrapolated."""
    from vilma_opt.numerics import true_runs

    n, t = truth.size, est.theta.t_s
    seen = ~est.no_floor
    upper_mono = np.maximum.accumulate(np.where(seen, truth + raw_bound, -np.inf)) - truth
    lower, upper = np.full(n, np.nan), np.full(n, np.nan)
    kept = ~est.patched & seen
    lower[kept], upper[kept] = -raw_bound[kept], upper_mono[kept]
    for a, z in true_runs(est.patched):
        if z == n:
            continue  # the tail: extrapolated with a slope, no bound from the noise alone
        left = a - 1 if a > 0 else 0
        lo_l, up_l = (lower[left], upper[left]) if a > 0 else (-truth[0], -truth[0])
        inner = np.arange(max(a, 1), z)
        w = (t[inner] - t[left]) / (t[z] - t[left])
        chord = (1 - w) * truth[left] + w * truth[z] - truth[inner]
        lower[inner] = (1 - w) * lo_l + w * lower[z] + chord
        upper[inner] = (1 - w) * up_l + w * upper[z] + chord
        if a == 0:
            lower[0] = upper[0] = -truth[0]
    return lower, upper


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
    """Both channels beyond 1.0 m exactly where the geometry says: the up channel's zenith beam
    reaches the floor at R0 / cos(phi) - (R0 - R1), over 1 m beyond phi = 77.1 deg from the nadir;
    the down channel's nearest (outermost) beam at (R0 + (R0 - R1) cos theta) / (c cos theta),
    c = |cos| of its angle, over 1 m beyond theta = 70.4 deg (the walls are farther). So no floor
    for theta in (70.4, 102.9) deg and its mirror (257.1, 289.6) deg: 18 % of a steady roll, give
    or take the channels' timing (omega times half a sweep) at each end."""
    dev = small_device(beams=601)
    ac = analytic_capture(constant_speed(1.0), 3.0, device=dev)
    est = estimate_theta(ac.capture, dev)
    truth = np.mod(ac.truth_at(est.theta.t_s), 2 * math.pi)
    r0, off, limit = dev.rolling_radius_m, dev.sensor_offset_m, 1.0
    edge = math.radians(dev.field_of_view_deg / 2 * (1 - 1 / dev.beams_per_profile))
    c = abs(math.cos(edge))
    up_from_nadir = math.acos(r0 / (limit + off))
    down_from_up = math.acos(r0 / (c * limit - off))
    gap = (down_from_up, math.pi - up_from_nadir)
    assert math.degrees(gap[0]) == pytest.approx(70.4, abs=0.1)
    assert math.degrees(gap[1]) == pytest.approx(102.9, abs=0.1)
    slack = 2 * math.pi * (dev.field_of_view_deg / 2 / 360) / dev.profile_rate_hz + 1e-6
    mirror = np.minimum(truth, 2 * math.pi - truth)  # (257.1, 289.6) deg onto (70.4, 102.9)
    inside = (mirror > gap[0] + slack) & (mirror < gap[1] - slack)
    near = (mirror > gap[0] - slack) & (mirror < gap[1] + slack)
    assert np.all(est.no_floor[inside]) and not np.any(est.no_floor[~near])
    assert len(est.diagnostics()["no_floor_intervals_s"]) == 6  # two per turn, three turns
    # each gap's ends fall between profiles, and the slack is under a profile: +- 2 per gap
    share = (gap[1] - gap[0]) / math.pi
    assert est.no_floor.mean() == pytest.approx(share, abs=6 * 2 / est.n_profiles)
    assert np.all(est.patched[est.no_floor])


@pytest.mark.parametrize(
    ("corridor", "name"), [(HALLWAY, "hallway"), (CAR_PARK, "sloped car park")]
)
@pytest.mark.parametrize("seed", [0, 1])
def test_baseline_error_with_pushes_stop_and_noise(corridor, name, seed):
    """Pushes, an off-centre mass, a stop, 1 mm noise, 2001 beams: every profile's Eq. 7 reading
    is within the bound derived from the noise model and the geometry (:func:`_raw_error_bound`),
    and the treated series within that bound carried through the running maximum and the patches
    (:func:`_treated_error_bounds`). Measured on these captures: the raw error reaches 60 % of
    its bound; RMS and maxima are tracked in benchmarks/estimate_baseline.py. No half turn is
    lost or gained (that is an error of pi; every bound here stays under pi/2)."""
    dev = small_device(beams=2001)
    ac = analytic_capture(
        pushed_motion(), 7.5, device=dev, corridor=corridor, noise_m=0.001, seed=seed
    )
    est = estimate_theta(ac.capture, dev)
    truth = ac.truth_at(est.theta.t_s)
    bound = _raw_error_bound(ac, est, 0.001, dev.upright_down_channel_distance_m)
    seen = ~est.no_floor
    raw_err = np.abs(est.raw_theta_rad - truth)
    assert np.all(raw_err[seen] <= bound[seen]), name
    lower, upper = _treated_error_bounds(est, truth, bound)
    err = _errors(ac, est)
    known = np.isfinite(lower)
    assert known.mean() > 0.95, name
    assert np.all(err[known] >= lower[known] - 1e-12), name
    assert np.all(err[known] <= upper[known] + 1e-12), name
    assert np.abs(err).max() < math.pi / 2, name
    assert np.all(np.diff(est.theta.theta_rad) >= 0)


def test_papers_rounded_r2_costs_accuracy():
    """R2 = 0.42 m against this geometry's 0.4277 m: Eq. 6 then never reads upright below
    arccos(R0 / (R0 + 0.0077 m)) = 14 deg, and the down channel's bias grows from 0.041 to
    0.25 rad (computed, :func:`_eq6_bias_rad`). Every profile stays within the bound derived with
    that bias, and the cost is really there: the worst upright error exceeds half of it."""
    dev_paper = DeviceConfig(beams_per_profile=1201)
    geometric_r2 = small_device(beams=1201).upright_down_channel_distance_m
    r0 = dev_paper.rolling_radius_m
    floor_tilt = math.acos(r0 / (r0 + geometric_r2 - dev_paper.upright_down_channel_distance_m))
    assert math.radians(13) < floor_tilt < math.radians(15)
    bias = _eq6_bias_rad(dev_paper, geometric_r2)
    assert 0.2 < bias < 0.3
    ac = analytic_capture(constant_speed(1.0), 3.0, device=dev_paper)
    est = estimate_theta(ac.capture, dev_paper)
    seen = (est.phase == Phase.UPRIGHT) & ~est.no_floor
    assert est.tilt_rad[seen].min() >= floor_tilt - 1e-4  # small_device rounds R2 to 1 um
    truth = ac.truth_at(est.theta.t_s)
    bound = _raw_error_bound(ac, est, 0.0, geometric_r2)
    raw_err = np.abs(est.raw_theta_rad - truth)
    assert np.all(raw_err[~est.no_floor] <= bound[~est.no_floor])
    assert raw_err[seen].max() > 0.5 * bias


@pytest.mark.parametrize("theta0", [1.0, 2.5, 4.0, 5.5, -0.4])
def test_detected_start_works_in_any_orientation(theta0):
    """DETECT starts in [-pi, pi) from the first run, and from any start every profile's Eq. 7
    reading is within the derived bound (:func:`_raw_error_bound`) of the truth, up to whole
    turns (DETECT does not know how many turns came before the capture)."""
    dev = small_device(beams=1201)
    motion = Motion(knots=((0.0, 5.0), (4.0, 4.0)), mass_wobble=0.2, theta0_rad=theta0)
    ac = analytic_capture(motion, 4.0, device=dev, noise_m=0.001)
    est = estimate_theta(ac.capture, dev, EstimateConfig(initial_phase=InitialPhase.DETECT))
    assert -math.pi <= est.theta.theta_rad[0] < math.pi
    truth = ac.truth_at(est.theta.t_s)
    seen = ~est.no_floor
    raw_err = est.raw_theta_rad - truth
    raw_err = up_to_whole_turns(raw_err, median_of=raw_err[seen])
    bound = _raw_error_bound(ac, est, 0.001, dev.upright_down_channel_distance_m)
    assert np.all(np.abs(raw_err[seen]) <= bound[seen])
    err = up_to_whole_turns(_errors(ac, est))
    assert np.abs(err).max() < math.pi / 2  # no half turn lost or gained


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


def _simulated_errors(scene: str, seconds: float, beams: int) -> dict[str, np.ndarray]:
    """theta error against the simulator's floor-relative truth, R2 matched and the paper's."""
    sim, device = simulate_scene(scene, seconds, beams)
    out = {}
    for label, dev in (("matched", with_geometric_r2(device)), ("paper", device)):
        est = estimate_theta(sim.capture, dev)
        out[label] = est.theta.theta_rad - sim.theta_floor_truth.interpolate(est.theta.t_s)
    return out


def _assert_simulated_baseline(errors: dict[str, np.ndarray], label: str) -> None:
    """The simulator's returns (2 mm noise, dropouts, mixed pixels) are outside the analytic noise
    model, so no per-profile bound is derived here; what has a reason: no half turn is lost or
    gained (that would be an error of pi: every profile stays under pi/2), and R2 matched to the
    geometry beats the paper's rounded R2, whose down-channel bias is 0.25 rad instead of 0.041
    (:func:`_eq6_bias_rad`). The measured RMS, p95 and max (and the guard against them growing)
    are in benchmarks/estimate_baseline.py."""
    for name, err in errors.items():
        assert np.abs(err).max() < math.pi / 2, (label, name)
    rms = {name: _stats(err)[0] for name, err in errors.items()}
    assert rms["matched"] < rms["paper"], (label, rms)


def test_simulated_hallway_short():
    """The simulator's hallway, 5 s at 601 beams (see :func:`_assert_simulated_baseline`)."""
    _assert_simulated_baseline(_simulated_errors("hallway", 5.0, 601), "hallway")


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["hallway", "carpark"])
def test_simulated_scenes_baseline_error(scene):
    """12 s at 2001 beams in both scenes (see :func:`_assert_simulated_baseline`)."""
    _assert_simulated_baseline(_simulated_errors(scene, 12.0, 2001), scene)


def test_short_returns_break_the_channel_minima_and_percentiles_hold():
    """0.2 % of returns short (30-100 % of their range, the independent simulator's rate;
    nothing else added) against the same capture without them: the paper's minimum takes one
    for the floor whenever a channel holds one (with 1201 beams, most profiles' channels hold
    none, but each one that does reads a tilt of up to 90 deg: issue 14, 439 mrad RMS), so its
    error grows several-fold; the 5th percentile of each channel (the default of
    channel_statistic = percentile) outvotes them, about 2 short returns in a channel's 180
    beams move it by about 2 order statistics (a fraction of a millimetre on a floor), and its
    error stays within 10 % of its clean value. Measured: benchmarks/estimate_baseline.py."""
    from vilma_opt.config import ChannelStatistic, EstimateConfig

    short = ("simulate.sensor.short_return_probability=0.002",)
    errors = {}
    for label, sets in (("clean", ()), ("short", short)):
        sim, device = simulate_scene("hallway", 6.0, 1201, sets=sets)
        device = with_geometric_r2(device)
        for stat in ChannelStatistic:
            est = estimate_theta(sim.capture, device, EstimateConfig(channel_statistic=stat))
            err = est.theta.theta_rad - sim.theta_floor_truth.interpolate(est.theta.t_s)
            errors[label, stat] = _stats(err)[0]
    minimum, pct = ChannelStatistic.MINIMUM, ChannelStatistic.PERCENTILE
    assert errors["short", minimum] > 3 * errors["clean", minimum], errors
    assert errors["short", pct] < 1.1 * errors["clean", pct], errors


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


# --- The paper's constants and each safeguard, on channel distances built by hand -------------
#
# estimate_from_channels takes the per-profile d_m of each channel, so these cases set every
# value: Eq. 6 is inverted exactly (d_m = R0 / cos(tilt) - (R0 - R_i)), and each case adds the one
# thing its safeguard is for. Exact outcomes, no tolerance beyond float rounding.

RATE_HZ = 95.0
FAR_M = 5.0  # the ceiling or a far wall: what a channel sees when the floor is out of its reach


def _channels(theta_rad: np.ndarray, device: DeviceConfig, *, wall_m: float | None = None):
    """(d_up, d_down) of a flat floor at each theta, Eq. 6 inverted with the device's R1, R2.

    The up channel sees the floor at a tilt phi from zenith-down, the down channel at a tilt from
    zenith-up; beyond 80 deg a channel sees only FAR_M. ``wall_m``: a side wall that the down
    channel sees at that range whenever the floor is farther (the scan plane holds the axle, so
    with the scanner flat the down channel's beams point sideways, at the walls).
    """
    r0 = device.rolling_radius_m
    out = []
    channels = ((device.ptf_floor_distance_m, math.pi), (device.upright_down_channel_distance_m, 0))
    for r_i, centre in channels:
        phi = np.abs(np.angle(np.exp(1j * (np.asarray(theta_rad) - centre))))
        d = np.full(phi.shape, FAR_M)
        near = phi < math.radians(80)
        d[near] = np.minimum(r0 / np.cos(phi[near]) - (r0 - r_i), FAR_M)
        out.append(d)
    d_up, d_down = out
    if wall_m is not None:
        d_down = np.minimum(d_down, wall_m)
    return d_up, d_down


def _rolling(turns_per_s: float, duration_s: float, theta0_rad: float = 0.0):
    t = np.arange(round(duration_s * RATE_HZ)) / RATE_HZ
    return t, theta0_rad + 2 * math.pi * turns_per_s * t


def test_paper_constants_are_the_defaults():
    """Sec. 3.2's numbers are the defaults: the 22.5 deg up channel, 12.25 deg down channels, 1.0 m
    no-floor distance, the pi/16 threshold and stable sets of over 10 points; R1 = 0.13 m and
    R2 = 0.42 m as published (a device's own R2 is set in its config)."""
    cfg, dev = EstimateConfig(), DeviceConfig()
    assert cfg.max_theta_accel_rad == math.pi / 16
    assert cfg.stable_set_over_points == 10
    assert cfg.no_floor_distance_m == 1.0
    assert cfg.initial_phase is InitialPhase.ZERO
    assert (dev.up_channel_width_deg, dev.down_channel_width_deg) == (22.5, 12.25)
    assert dev.field_of_view_deg == 300.0
    assert (dev.ptf_floor_distance_m, dev.upright_down_channel_distance_m) == (0.13, 0.42)


def test_channels_end_exactly_at_the_papers_boundaries():
    """A near return counts in a channel only inside it: the up channel is |a| <= 22.5/2 deg, the
    down channel |a| >= 150 - 12.25 deg (the 12.25 deg beside each side of the dead angle).

    Profile k holds one short return (0.5 m, the rest at 5 m) at the k-th probe angle: exactly on
    each boundary (inside: the channels are closed), and a microradian outside it.
    """
    dev = DeviceConfig()
    up_edge = math.radians(dev.up_channel_width_deg) / 2
    down_edge = math.radians(dev.field_of_view_deg / 2 - dev.down_channel_width_deg)
    eps = 1e-6
    probes = [  # (angle, in the up channel, in the down channel)
        (0.0, True, False),
        (up_edge, True, False),
        (-up_edge, True, False),
        (up_edge + eps, False, False),
        (-up_edge - eps, False, False),
        (math.radians(20.0), False, False),  # inside a 22.5 deg half-width: the mutated channel
        (down_edge, False, True),
        (-down_edge, False, True),
        (down_edge - eps, False, False),
        (-down_edge + eps, False, False),
        (math.radians(140.0), False, True),  # outside a down channel starting 6.1 deg in
        (math.radians(150.0), False, True),
    ]
    base = np.linspace(-math.radians(150), math.radians(150), 61)
    base = base[(np.abs(base) > up_edge + 0.01) & (np.abs(base) < down_edge - 0.01)]
    angles = np.concatenate([[p[0] for p in probes], base])
    n, b = len(probes), angles.size
    r = np.full((n, b), 5.0)
    r[np.arange(n), np.arange(n)] = 0.5
    cap = Capture(
        profile_t_s=np.arange(n) / RATE_HZ,
        angle_rad=np.broadcast_to(angles, (n, b)),
        range_m=r,
        intensity=np.zeros((n, b), np.float32),
        valid=np.ones((n, b), bool),
        point_dt_s=np.zeros((n, b), np.float32),
    )
    d_up, d_down = channel_distances(cap, dev)
    want_up = np.where([p[1] for p in probes], 0.5, 5.0)
    want_down = np.where([p[2] for p in probes], 0.5, 5.0)
    np.testing.assert_array_equal(d_up, want_up)
    np.testing.assert_array_equal(d_down, want_down)


def test_no_floor_is_both_channels_beyond_one_metre():
    """The paper's phase change: both channels' d_m above 1.0 m. A floor range of 0.999 m in either
    channel is a floor observation, and so is exactly 1.0 m; 1.001 m in both is not."""
    dev = DeviceConfig()
    t, theta = _rolling(1.0, 2.0)
    d_up, d_down = _channels(theta, dev)
    gap = np.flatnonzero(np.minimum(d_up, d_down) > 1.0)
    k_up, k_down, k_none, k_edge = gap[2], gap[5], gap[8], gap[11]
    d_up[k_edge], d_down[k_edge] = 1.001, 1.0
    d_up[k_up], d_down[k_up] = 0.999, 1.001
    d_up[k_down], d_down[k_down] = 1.001, 0.999
    d_up[k_none], d_down[k_none] = 1.001, 1.001
    est = estimate_from_channels(d_up, d_down, t, dev)
    assert not est.no_floor[k_up] and not est.no_floor[k_down] and est.no_floor[k_none]
    assert not est.no_floor[k_edge]
    np.testing.assert_array_equal(est.no_floor, np.minimum(d_up, d_down) > 1.0)


def test_glitch_above_pi_over_16_is_patched():
    """The paper's threshold, pi/16 rad per profile^2: a one-profile jump of 0.3 rad (|theta''|
    about 0.3, under pi/4) is a discrepancy and is interpolated over; nothing else changes."""
    dev = DeviceConfig()
    t, theta = _rolling(0.5, 3.0)
    d_up, d_down = _channels(theta, dev)
    k = int(np.argmin(np.abs(theta - math.pi / 4)))  # upright, rising, well inside the run
    tilt = theta[k] + 0.3
    d_down[k] = dev.rolling_radius_m / math.cos(tilt) - (
        dev.rolling_radius_m - dev.upright_down_channel_distance_m
    )
    est = estimate_from_channels(d_up, d_down, t, dev)
    assert est.raw_theta_rad[k] == pytest.approx(theta[k] + 0.3)
    assert est.patched[k] and est.patched[k - 1]
    assert abs(est.accel_rad[k]) > math.pi / 16
    # interpolated from the last stable profile (k - 2) to the first of the next stable set, the
    # running maximum's plateau that starts at the glitch (k + 1): no longer the glitch itself
    ends = [k - 2, k + 1]
    line = np.interp(t[k - 1 : k + 1], t[ends], est.monotonic_theta_rad[ends])
    np.testing.assert_allclose(est.theta.theta_rad[k - 1 : k + 1], line, atol=1e-12)
    assert est.theta.theta_rad[k] < theta[k] + 0.2
    clean = estimate_from_channels(*_channels(theta, dev), t, dev)
    elsewhere = np.ones(t.size, bool)
    elsewhere[k - 2 : k + 3] = False
    np.testing.assert_array_equal(est.patched[elsewhere], clean.patched[elsewhere])
    assert not clean.patched[k - 2 : k + 3].any()


def test_zero_start_upside_down_uses_the_runs_vertical():
    """theta(0) = 0 broken (the wheel starts upside down, before the PTF vertical): the first run
    still changes branch at its d_m minimum, so Eq. 7 reads the truth on both sides of pi."""
    dev = DeviceConfig()
    t, theta = _rolling(0.5, 1.0, theta0_rad=2.6)
    d_up, d_down = _channels(theta, dev)
    est = estimate_from_channels(d_up, d_down, t, dev)
    first = est.segments[0]
    assert first.phase is Phase.UPSIDE_DOWN and not est.start_upright
    assert first.start < first.split < first.stop
    seen = np.arange(first.start, first.stop)
    seen = seen[~est.no_floor[seen]]
    assert theta[seen].min() < math.pi - 0.3 and theta[seen].max() > math.pi + 0.3
    np.testing.assert_allclose(est.raw_theta_rad[seen], theta[seen], atol=1e-9)


def test_zero_start_upright_puts_the_first_run_past_the_vertical():
    """The paper's theta in [0, inf): with ZERO the whole first upright run is on the rising side,
    even where its d_m falls first (here the wheel starts 0.3 rad short of upright)."""
    dev = DeviceConfig()
    t, theta = _rolling(0.5, 1.0, theta0_rad=-0.3)
    d_up, d_down = _channels(theta, dev)
    est = estimate_from_channels(d_up, d_down, t, dev)
    first = est.segments[0]
    assert first.phase is Phase.UPRIGHT and first.split == first.start == 0
    seen = np.arange(first.start, first.stop)
    seen = seen[~est.no_floor[seen]]
    np.testing.assert_allclose(est.raw_theta_rad[seen], np.abs(theta[seen]), atol=1e-9)
    detect = estimate_from_channels(
        d_up, d_down, t, dev, EstimateConfig(initial_phase=InitialPhase.DETECT)
    )
    np.testing.assert_allclose(detect.raw_theta_rad[seen], theta[seen], atol=1e-9)


def test_a_flicker_of_the_closer_channel_is_no_phase_change():
    """Across a gap bridged by a side wall (0.75 m, within 1 m of the down channel) the phase
    changes only where the closer channel changes; a change lasting 2 profiles (noise where both
    channels read alike) is flicker, shorter than the 3 profiles a phase change needs, and keeps
    the phase. One flicker per turn: the turn count stays exact."""
    dev = DeviceConfig()
    t, theta = _rolling(1.0, 2.5)
    d_up, d_down = _channels(theta, dev, wall_m=0.75)
    assert np.all(np.minimum(d_up, d_down) <= 1.0)  # the wall bridges every gap: one floor run
    up = d_up < d_down
    changes = np.flatnonzero(np.diff(up.astype(int))) + 1
    for c in changes[::2]:  # before each change into upside down, two profiles flip early
        d_up[c - 6 : c - 4] = d_down[c - 6 : c - 4] - 0.001
    clean = estimate_from_channels(*_channels(theta, dev, wall_m=0.75), t, dev)
    est = estimate_from_channels(d_up, d_down, t, dev)
    phases = est.diagnostics()["run_phases"]
    assert phases == clean.diagnostics()["run_phases"] == "UDUDUD", phases
    np.testing.assert_allclose(np.diff([s.vertical_rad for s in est.segments]), math.pi)
    assert est.theta.theta_rad[-1] == pytest.approx(theta[-1], abs=0.05)


def test_a_short_first_piece_joins_the_next():
    """A capture that starts on a 2-profile flicker of the closer channel: the flicker is not a run
    of its own (it would add pi), it belongs to the run that follows."""
    dev = DeviceConfig()
    t, theta = _rolling(1.0, 1.5)
    d_up, d_down = _channels(theta, dev, wall_m=0.75)
    d_up[:2] = d_down[:2] - 0.001
    est = estimate_from_channels(d_up, d_down, t, dev)
    assert est.segments[0].start == 0 and est.segments[0].phase is Phase.UPRIGHT
    assert est.diagnostics()["run_phases"] == "UDUD"
    assert est.theta.theta_rad[-1] == pytest.approx(theta[-1], abs=0.05)


def test_a_phase_change_of_three_profiles_counts():
    """A capture that ends 3 profiles after the closer channel changed (the gap bridged by the
    wall): 3 profiles are a phase change, not flicker, so Eq. 7 reads them upside down (exact);
    2 profiles would be flicker and keep the upright run."""
    dev = DeviceConfig()
    t, theta = _rolling(1.0, 1.0)
    d_up, d_down = _channels(theta, dev, wall_m=0.75)
    change = int(np.flatnonzero(d_up < d_down)[0])
    for n, phases in ((3, "UD"), (2, "U")):
        cut = slice(0, change + n)
        est = estimate_from_channels(d_up[cut], d_down[cut], t[cut], dev)
        assert est.diagnostics()["run_phases"] == phases, n
    last = estimate_from_channels(
        d_up[: change + 3], d_down[: change + 3], t[: change + 3], dev
    ).raw_theta_rad[-3:]
    np.testing.assert_allclose(last, theta[change : change + 3], atol=1e-9)


def test_ends_are_extrapolated_with_their_own_sets_slope():
    """Before the first stable set (no anchor: DETECT) theta runs back with that set's slope over
    its first 11 points (over_points + 1, a stable set's shortest length), after the last one
    forward with the slope over its last 11 points. The series accelerates, so the two slopes
    differ (1.5 and 3.4 rad/s) and each end must take its own."""
    t = np.arange(70) / RATE_HZ
    theta = 1.0 * t + 3.0 * t**2  # 6 rad/s^2: 6.6e-4 rad per profile^2, far under pi/16
    accel = np.zeros(t.size)
    accel[:8] = accel[60:] = 1.0  # unstable ends: [8, 60) is the only stable set
    out, patched = patch_unstable(
        t, theta, accel, threshold=math.pi / 16, over_points=10, start_anchor_rad=None
    )
    head = (theta[18] - theta[8]) / (t[18] - t[8])
    tail = (theta[59] - theta[49]) / (t[59] - t[49])
    assert tail - head > 1.5
    np.testing.assert_allclose(out[:8], theta[8] + head * (t[:8] - t[8]), atol=1e-12)
    np.testing.assert_allclose(out[60:], theta[59] + tail * (t[60:] - t[59]), atol=1e-12)
    np.testing.assert_array_equal(out[8:60], theta[8:60])
    np.testing.assert_array_equal(patched, (t < t[8]) | (t > t[59]))
    # a tail of one profile (no floor there) is extrapolated too
    theta[-1], accel[60:-1] = np.nan, 0.0
    out, _ = patch_unstable(
        t, theta, accel, threshold=math.pi / 16, over_points=10, start_anchor_rad=None
    )
    tail = (theta[68] - theta[58]) / (t[68] - t[58])
    assert out[-1] == pytest.approx(theta[68] + tail * (t[69] - t[68]), abs=1e-12)


def test_zero_anchor_ramps_from_zero_and_slopes_are_never_negative():
    """With the ZERO anchor the head is a ramp from theta(0) = 0 to the first stable set; a stable
    set that decreases (possible only in input that skipped step one) extrapolates flat."""
    t = np.arange(40) / RATE_HZ
    theta = np.concatenate([np.full(5, 9.0), 1.0 - 0.5 * t[5:]])
    accel = np.zeros(t.size)
    accel[:5] = accel[30:] = 1.0
    out, _ = patch_unstable(t, theta, accel, threshold=0.1, over_points=10, start_anchor_rad=0.0)
    np.testing.assert_allclose(out[:6], np.interp(t[:6], t[[0, 5]], [0.0, theta[5]]), atol=1e-12)
    np.testing.assert_array_equal(out[30:], theta[29])


def test_a_rest_at_the_vertical_is_before_it_until_the_wheel_moves_on():
    """A wheel that stops upside down exactly at the PTF vertical reads the same d_m (its minimum)
    for the whole rest: the ties' last profile is where it leaves, so the rest stays on the
    falling side and the rising side starts with the rest's last profile (the paper's minimum
    closest to the rising neighbour)."""
    dev = DeviceConfig()
    t = np.arange(160) / RATE_HZ
    rest = (t >= 0.9) & (t < 1.1)
    speed = np.where(rest, 0.0, math.pi)  # half a turn per second, a 0.2 s stop at theta = pi
    theta = np.concatenate([[0.0], np.cumsum(speed[:-1] * np.diff(t))])
    theta = theta - theta[rest][0] + math.pi
    d_up, d_down = _channels(theta, dev)
    est = estimate_from_channels(
        d_up, d_down, t, dev, EstimateConfig(initial_phase=InitialPhase.DETECT)
    )
    seg = [s for s in est.segments if s.phase is Phase.UPSIDE_DOWN][0]
    ties = np.flatnonzero(d_up == d_up[seg.start : seg.stop].min())
    assert ties.size > 10 and np.all(rest[ties[:-1]])
    assert seg.split == ties[-1]


def test_streamed_estimate_equals_the_in_memory_one():
    """estimate_source reads chunk by chunk (here 37 profiles, through the device's mount offset
    and range limits, with a non-default config) and keeps only per-profile values: the result is
    identical to estimate_theta's, and progress reaches every profile."""
    from vilma_opt.config import ChannelStatistic
    from vilma_opt.estimate import estimate_source

    dev = small_device(beams=301, zenith_offset_deg=3.0, min_range_m=0.135)
    ac = analytic_capture(constant_speed(1.0), 1.5, device=dev, noise_m=0.001)
    cfg = EstimateConfig(
        channel_statistic=ChannelStatistic.PERCENTILE, initial_phase=InitialPhase.DETECT
    )
    whole = estimate_theta(ac.capture, dev, cfg)
    calls: list[tuple[int, int]] = []
    streamed = estimate_source(
        ac.capture, dev, cfg, chunk_profiles=37, progress=lambda *a: calls.append(a)
    )
    for name in ("d_up_m", "d_down_m", "raw_theta_rad", "patched"):
        np.testing.assert_array_equal(getattr(streamed, name), getattr(whole, name), name)
    np.testing.assert_array_equal(streamed.theta.t_s, whole.theta.t_s)
    np.testing.assert_array_equal(streamed.theta.theta_rad, whole.theta.theta_rad)
    assert streamed.initial_phase is InitialPhase.DETECT
    n = ac.capture.n_profiles
    assert calls[-1] == (n, n) and [c[0] for c in calls] == sorted({c[0] for c in calls})
    # the mount offset and range limits matter here: without them the channels differ
    raw, _ = channel_distances(ac.capture, dev, percentile=cfg.channel_percentile)
    assert not np.array_equal(raw, whole.d_up_m)


@pytest.mark.parametrize("read", ["estimate_theta", "estimate_source"])
def test_input_errors_name_the_file_and_the_problem(read):
    """Fewer than 3 profiles, a floor never seen, theta never stable: each error names the capture
    and what is missing; exactly 3 profiles pass the length check (and fail on stability)."""
    from vilma_opt import estimate

    def capture(n, r_m):
        b = 101
        return Capture(
            profile_t_s=np.arange(n) / RATE_HZ,
            angle_rad=np.broadcast_to(np.linspace(-2.6, 2.6, b), (n, b)),
            range_m=np.full((n, b), r_m),
            intensity=np.zeros((n, b), np.float32),
            valid=np.ones((n, b), bool),
            point_dt_s=np.zeros((n, b), np.float32),
            source="lifted.npz",
        )

    run = getattr(estimate, read)
    dev = DeviceConfig()
    with pytest.raises(InputFileError, match=r"^lifted\.npz: 2 profiles; theta needs at least 3$"):
        run(capture(2, 0.5), dev)
    never_stable = r"^lifted\.npz: theta is never stable: no run of over 10 profiles"
    with pytest.raises(InputFileError, match=never_stable):
        run(capture(3, 0.5), dev)
    with pytest.raises(InputFileError, match=r"^lifted\.npz: the floor is never seen: .* 1\.0 m "):
        run(capture(30, 5.0), dev)


@pytest.mark.parametrize("wall_m", [None, 0.75])
def test_a_capture_starting_on_a_flicker_or_a_short_phase(wall_m):
    """A capture whose first n profiles read the up channel closer: n = 2 is flicker and joins
    the run that follows (no run of its own, which would add pi), n = 3 is a phase of its own.
    Without the wall the first floor run holds only those two pieces; with it, the whole
    capture is one floor run."""
    dev = DeviceConfig()
    t, theta = _rolling(1.0, 1.5)
    for n, first in ((2, Phase.UPRIGHT), (3, Phase.UPSIDE_DOWN)):
        d_up, d_down = _channels(theta, dev, wall_m=wall_m)
        d_up[:n] = d_down[:n] - 0.001
        est = estimate_from_channels(d_up, d_down, t, dev)
        seg = est.segments
        assert seg[0].start == 0 and seg[0].phase is first, n
        assert seg[1].phase is not first
        if n == 3:
            assert seg[0].stop == seg[1].start == 3
        phases = est.diagnostics()["run_phases"]
        assert phases == ("UDUD" if n == 2 else "DUDUD"), (n, phases)


def test_vertical_split_rules():
    """The first profile past the vertical of a run's d_m series (the module docstring's step 3):
    just after the minimum when the next profile is nearer the minimum than the previous one;
    the run's end when d_m is still falling (minimum at or next to the end, nothing after it
    out of the noise: a rest short of the vertical); a 1.0 m reading is a floor reading like any
    other. The noise level is 1.4826 median|second difference| / sqrt(6), and out of the noise
    is more than 6 of it above the minimum."""
    from vilma_opt.estimate import _noise_sigma, _vertical_split

    assert _vertical_split(np.array([0.6, 0.5, 0.4, 0.45]), 0, 4, 1.0) == 3  # passed at 2
    assert _vertical_split(np.array([0.6, 0.5, 0.4, 0.35]), 0, 4, 1.0) == 4  # still falling
    assert _vertical_split(np.array([0.6, 0.5, 1.0]), 0, 3, 1.0) == 1  # rising again at 1.0 m
    assert _vertical_split(np.array([0.5, 0.4, 0.45]), 0, 3, 1.0) == 2  # the nearer neighbour
    assert _vertical_split(np.array([0.5, 0.4, 0.5]), 0, 3, 1.0) == 2  # even: not seen past
    assert _vertical_split(np.array([0.4, 0.4, 0.5]), 0, 3, 1.0) == 0  # at rest at it, then up
    a = 1e-4
    k = np.arange(40)
    d = np.concatenate([np.linspace(0.5, 0.3, 20), np.full(20, 0.3)]) + a * (-1.0) ** k
    sigma = _noise_sigma(d)
    assert sigma == pytest.approx(1.4826 * 4 * a / math.sqrt(6))
    for rise, split in ((6.5, 39), (5.5, 41)):  # 6.5 sigma out of the noise: passed at 39
        series = np.append(d, d.min() + rise * sigma)
        assert _noise_sigma(series) == pytest.approx(sigma)
        assert _vertical_split(series, 0, series.size, 1.0) == split, rise
    # a run that starts at rest at its minimum (noise only before the minimum), then rises fast:
    # all of it is past the vertical
    rest_then_up = np.concatenate([np.full(20, 0.3), np.linspace(0.31, 0.5, 20)]) + a * (-1.0) ** k
    assert _vertical_split(rest_then_up, 0, rest_then_up.size, 1.0) == 0


def test_patch_rules_at_their_edges():
    """Step two's edges, each on a series built by hand: a set is stable only *under* the
    threshold (an acceleration equal to it is a discrepancy); a one-profile discrepancy between
    two stable sets is interpolated too; at rest two stable sets tie on their mean and the
    nearer one is taken, so a rest is not patched away; the error without any stable set names
    the capture (``<memory>`` by default)."""
    t = np.arange(60) / RATE_HZ
    theta = np.full(60, 1.0)
    theta[[20, 40]] = 1.5
    accel = np.zeros(60)
    accel[20] = 0.2  # exactly the threshold
    accel[40] = 0.3
    out, patched = patch_unstable(
        t, theta, accel, threshold=0.2, over_points=10, start_anchor_rad=None
    )
    np.testing.assert_array_equal(np.flatnonzero(patched), [20, 40])
    np.testing.assert_array_equal(out, np.full(60, 1.0))  # both glitches interpolated over
    with pytest.raises(InputFileError, match=r"^<memory>: theta is never stable"):
        patch_unstable(t, theta, np.ones(60), threshold=0.2, over_points=10, start_anchor_rad=0.0)


def test_patch_takes_any_float_input_as_float64():
    """float32 times and angles (a reader's dtype) give the float64 inputs' result, in float64."""
    t = np.arange(60) / RATE_HZ
    theta = 2.0 * t + 0.1 * t**2
    theta[30] += 0.25
    accel = np.zeros(60)
    accel[29:31] = 1.0
    accel[45:] = 1.0
    args = dict(threshold=0.2, over_points=10, start_anchor_rad=None)
    t32, theta32 = t.astype(np.float32), theta.astype(np.float32)
    want, _ = patch_unstable(t32.astype(float), theta32.astype(float), accel, **args)
    got, _ = patch_unstable(t32, theta32, accel, **args)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, want)
    mono = enforce_monotonic(theta32)
    assert mono.dtype == np.float64
    np.testing.assert_array_equal(mono, enforce_monotonic(theta32.astype(float)))
    d32 = np.linspace(0.13, 0.9, 50, dtype=np.float32)
    tilt = tilt_from_distance(d32, 0.2502, 0.13)
    assert tilt.dtype == np.float64
    np.testing.assert_array_equal(tilt, tilt_from_distance(d32.astype(float), 0.2502, 0.13))


def test_the_anchor_fills_only_an_unstable_head():
    """With the ZERO anchor, a head of one unstable profile (no floor there: NaN) becomes
    theta(0) = 0; a series stable from its first profile keeps its own value there (the anchor
    is the paper's assumption for what the data does not give, not a correction of data)."""
    t = np.arange(30) / RATE_HZ
    theta = 0.3 + 2.0 * t
    accel = np.zeros(30)
    out, patched = patch_unstable(
        t, theta, accel, threshold=0.2, over_points=10, start_anchor_rad=0.0
    )
    np.testing.assert_array_equal(out, theta)
    assert not patched.any()
    theta[0], accel[0] = np.nan, np.nan
    out, patched = patch_unstable(
        t, theta, accel, threshold=0.2, over_points=10, start_anchor_rad=0.0
    )
    assert out[0] == 0.0 and patched[0]
    np.testing.assert_array_equal(out[1:], theta[1:])


def test_eq6_at_and_below_its_domain_reads_upright_quietly():
    """d <= R0 (noise, or R2 > R0 in the down channel: d = d_m + R0 - R2 reaches 0) reads as a
    tilt of 0, with no floating-point warning; d_m = inf (no valid beam) reads 90 deg."""
    import warnings

    r0, r2 = DeviceConfig().rolling_radius_m, 0.42
    d_m = np.array([r2 - r0, r2 - r0 - 0.01, r2, np.inf])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tilt = tilt_from_distance(d_m, r0, r2)
    np.testing.assert_array_equal(tilt, [0.0, 0.0, 0.0, math.pi / 2])


def test_diagnostics_summarise_the_estimate():
    """The JSON summary (report.json's "estimate") under its documented keys, each value the
    estimate's own: profiles patched and without floor, the no-floor intervals' first and last
    instants, the profiles the running maximum raised, the runs and their phases, the start and
    end theta and the turns between them."""
    from vilma_opt.numerics import true_runs

    dev = DeviceConfig()
    t, theta = _rolling(1.0, 2.0, theta0_rad=0.5)
    d_up, d_down = _channels(theta, dev)
    k = int(np.argmin(np.abs(theta - (2 * math.pi + 0.8))))  # a 0.3 rad glitch upright, rising
    d_down[k] = dev.rolling_radius_m / math.cos(0.8 + 0.3) - (
        dev.rolling_radius_m - dev.upright_down_channel_distance_m
    )
    est = estimate_from_channels(
        d_up, d_down, t, dev, EstimateConfig(initial_phase=InitialPhase.DETECT)
    )
    final = est.theta.theta_rad
    gaps = true_runs(np.minimum(d_up, d_down) > 1.0)
    clamped = int(np.count_nonzero(est.monotonic_theta_rad > est.raw_theta_rad))
    assert clamped >= 4  # the glitch's plateau: 0.3 rad at 0.066 rad per profile
    assert est.diagnostics() == {
        "profiles": t.size,
        "patched_profiles": int(est.patched.sum()),
        "patched_fraction": float(est.patched.sum() / t.size),
        "no_floor_profiles": sum(b - a for a, b in gaps),
        "no_floor_intervals_s": [[float(t[a]), float(t[b - 1])] for a, b in gaps],
        "monotonic_clamped_profiles": clamped,
        "runs": 5,
        "run_phases": "UDUDU",
        "initial_phase": "detect",
        "start_upright": True,
        "theta_start_rad": float(final[0]),
        "theta_end_rad": float(final[-1]),
        "turns": float((final[-1] - final[0]) / (2 * math.pi)),
    }
    assert final[0] != final[1] and final[-1] != final[-2]
    truth_turns = (theta[-1] - theta[0]) / (2 * math.pi)
    assert est.diagnostics()["turns"] == pytest.approx(truth_turns, abs=0.01)


# ----------------------------------------------- the plumbing around Eq. 6/7 (mutation survivors)


def _turning_channels(n: int = 40, theta0: float = 0.0):
    """(device, instants, d_up, d_down) of n profiles of a wheel turning at 1 turn/s from
    ``theta0`` (:func:`_rolling`, :func:`_channels`)."""
    dev = DeviceConfig()
    t, theta = _rolling(1.0, n / RATE_HZ, theta0)
    return (dev, t, *_channels(theta, dev))


def test_progress_reports_every_step_in_order():
    """estimate_theta reports (1, 4) after the channels, (2, 4) after Eq. 7 and (4, 4) at the end."""
    ac = analytic_capture(constant_speed(1.0), 1.5, device=small_device(beams=601), seed=0)
    ticks = []
    estimate_theta(ac.capture, small_device(beams=601), progress=lambda d, n: ticks.append((d, n)))
    assert ticks == [(1, 4), (2, 4), (4, 4)]


def test_estimate_from_channels_refuses_two_profiles_naming_the_source():
    dev, t, d_up, d_down = _turning_channels()
    with pytest.raises(InputFileError, match="2 profiles; theta needs at least 3") as exc:
        estimate_from_channels(d_up[:2], d_down[:2], t[:2], dev, source="cap.npz")
    assert "cap.npz" in str(exc.value)
    with pytest.raises(InputFileError) as exc:
        estimate_from_channels(d_up[:2], d_down[:2], t[:2], dev)
    assert str(exc.value).startswith("<memory>: ")  # the default names the in-memory source


def test_estimate_from_channels_types_and_start():
    """float64 instants whatever comes in, int8 phases, NaN tilt where no channel sees the floor;
    the start is upright only when profile 0 sees the floor and its down channel is strictly the
    nearer."""
    dev, t, d_up, d_down = _turning_channels()
    est = estimate_from_channels(d_up, d_down, t.astype(np.float32), dev)
    assert est.theta.t_s.dtype == np.float64 and est.phase.dtype == np.int8
    assert est.tilt_rad.dtype == np.float64
    assert np.all(np.isnan(est.tilt_rad[est.no_floor])) and est.no_floor.any()
    assert est.start_upright
    tie = d_down.copy()
    tie[0] = d_up[0] = 0.5  # an exact tie at profile 0 is not upright
    assert not estimate_from_channels(d_up, tie, t, dev).start_upright
    far_up, far_down = d_up.copy(), d_down.copy()
    far_up[0], far_down[0] = np.inf, 5.0  # profile 0 sees no floor (5 m > 1 m)
    assert not estimate_from_channels(far_up, far_down, t, dev).start_upright
    swapped_up, swapped_down = d_up.copy(), d_down.copy()
    swapped_up[1], swapped_down[1] = 0.2, 0.6  # profile 1 alone would read upside down
    assert estimate_from_channels(swapped_up, swapped_down, t, dev).start_upright


def test_theta_accel_of_three_and_more_samples():
    """The second difference per profile^2; with three samples the middle one, copied to both
    ends; an integer input gives the same float result."""
    assert np.array_equal(theta_accel(np.arange(3), np.array([0.0, 1.0, 3.0])), [1.0, 1.0, 1.0])
    assert np.all(np.isnan(theta_accel(np.arange(2), np.array([0.0, 1.0]))))
    th = np.array([0.0, 1.0, 3.0, 7.0, 8.0, 8.5])  # second differences 1, 2, -3, -0.5
    acc = theta_accel(np.arange(6), th)
    assert np.array_equal(acc, [1.0, 1.0, 2.0, -3.0, -0.5, -0.5])
    assert np.array_equal(theta_accel(np.arange(6), np.array([0, 1, 3, 7, 8, 9])), [1, 1, 2, -3, 0, 0])
    assert theta_accel(np.arange(6), np.array([0, 1, 3, 7, 8, 9])).dtype == np.float64


def test_channel_percentile_indexing():
    """The percentile of each row's values inside the channel, lower interpolation: 100 is the
    largest, 0 the smallest, a single value is itself, a row with none is inf, and a channel no
    row has a value in gives inf for every row."""
    from vilma_opt.estimate import _channel_statistic

    r = np.array([[5.0, 1.0, 4.0, 2.0, 3.0, 9.0], [7.0, 6.0, 8.0, 8.0, 8.0, 8.0], [1.0] * 6])
    inside = np.array([[1, 1, 1, 1, 1, 0], [1, 0, 0, 0, 0, 0], [0] * 6], bool)
    assert np.array_equal(_channel_statistic(r, inside, 100.0), [5.0, 7.0, np.inf])
    assert np.array_equal(_channel_statistic(r, inside, 0.0), [1.0, 7.0, np.inf])
    assert np.array_equal(_channel_statistic(r, inside, 50.0), [3.0, 7.0, np.inf])
    assert np.array_equal(_channel_statistic(r, inside, None), [1.0, 7.0, np.inf])
    none = np.zeros_like(inside)
    empty = _channel_statistic(r, none, 50.0)
    assert empty.dtype == np.float64 and np.array_equal(empty, [np.inf] * 3)


def test_paper_candidates_are_the_estimates_they_name():
    """Four candidates for the paper's minimum (the paper's and the robust channels', each with
    the zero and the detected start); the paper's own estimate is reused as is; a variant that
    cannot be estimated (its channels never see the floor) is left out; with the percentile
    statistic there is no separate robust variant."""
    from vilma_opt.config import ChannelStatistic
    from vilma_opt.estimate import paper_candidates

    dev, t, d_up, d_down = _turning_channels(120, theta0=1.5)  # ZERO and DETECT starts differ
    cfg = EstimateConfig()
    paper = estimate_from_channels(d_up, d_down, t, dev, cfg)
    robust = np.stack([d_up + 0.001, d_down + 0.001], axis=1)
    out = paper_candidates(d_up, d_down, robust, t, dev, cfg, paper)
    assert sorted(out) == sorted(
        f"{v}, start {p}" for v in ("paper", "paper, robust channels") for p in ("zero", "detect")
    )
    assert out["paper, start zero"] is paper.theta
    robust_cfg = cfg.model_copy(
        update={"channel_statistic": ChannelStatistic.PERCENTILE, "initial_phase": InitialPhase.DETECT}
    )
    expect = estimate_from_channels(robust[:, 0], robust[:, 1], t, dev, robust_cfg)
    np.testing.assert_array_equal(out["paper, robust channels, start detect"].theta_rad, expect.theta.theta_rad)
    detect = estimate_from_channels(
        d_up, d_down, t, dev, cfg.model_copy(update={"initial_phase": InitialPhase.DETECT})
    )
    np.testing.assert_array_equal(out["paper, start detect"].theta_rad, detect.theta.theta_rad)
    assert not np.array_equal(detect.theta.theta_rad, paper.theta.theta_rad)
    robust_zero = estimate_from_channels(
        robust[:, 0], robust[:, 1], t, dev, robust_cfg.model_copy(update={"initial_phase": InitialPhase.ZERO})
    )
    np.testing.assert_array_equal(
        out["paper, robust channels, start zero"].theta_rad, robust_zero.theta.theta_rad
    )
    again = paper_candidates(d_up, d_down, robust, t, dev, cfg, None)  # the paper's made here
    np.testing.assert_array_equal(again["paper, start zero"].theta_rad, paper.theta.theta_rad)
    blind = paper_candidates(d_up, d_down, np.full_like(robust, np.inf), t, dev, cfg, paper)
    assert sorted(blind) == ["paper, start detect", "paper, start zero"]
    pct = cfg.model_copy(update={"channel_statistic": ChannelStatistic.PERCENTILE})
    assert sorted(paper_candidates(d_up, d_down, robust, t, dev, pct, None)) == [
        "paper, start detect",
        "paper, start zero",
    ]


def test_noise_sigma_needs_five_samples():
    """The robust noise level from second differences: 1.4826 x median |d''| / sqrt(6) from five
    samples on; fewer give 0 (no tolerance)."""
    from vilma_opt.estimate import _noise_sigma

    assert _noise_sigma(np.array([0.0, 1.0, 0.0, 1.0])) == 0.0
    assert _noise_sigma(np.array([0.0, 1.0, 0.0, 1.0, 0.0])) == pytest.approx(1.4826 * 2 / math.sqrt(6))


def test_channel_distances_are_chunk_invariant():
    """Read in chunks of 7 profiles, a 1.5 s capture (143 profiles) gives every profile's
    channel distances exactly as in one chunk."""
    dev = small_device(beams=601)
    ac = analytic_capture(constant_speed(1.0), 1.5, device=dev, seed=0)
    whole = channel_distances(ac.capture, dev)
    for pct in (None, 20.0):
        whole = channel_distances(ac.capture, dev, percentile=pct)
        chunked = channel_distances(ac.capture, dev, chunk_profiles=7, percentile=pct)
        for a, b in zip(whole, chunked):
            np.testing.assert_array_equal(a, b)
