"""The CasADi refinement recovers the true theta(t) of analytic captures, and its optimum is real.

Captures come from vilma_opt/testing/analytic.py (exact ray-plane geometry, independent of the
simulator), with 2 mm range noise. Targets (issue 5): on flat floors theta RMS <= 2 mrad and 95th
percentile <= 5 mrad, at least 10x better than the paper's heuristic on the same capture.

Those targets are loose for these captures; the bound that guards the accuracy is derived from
the noise model (:func:`_noise_sigma_rad`): where the floor is seen, the error is no larger than
what each profile's own floor points allow.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from vilma_opt.config import RefineConfig, VilmaConfig
from vilma_opt.errors import InputFileError
from vilma_opt.estimate import estimate_theta
from vilma_opt.model import Capture, ThetaSeries
from vilma_opt.numerics import Loss
from vilma_opt.refine import build_problem, refine_theta
from vilma_opt.refine.solvers import solve_gauss_newton, solve_reference
from vilma_opt.testing.analytic import Motion, analytic_capture, pushed_motion, small_device

CFG = VilmaConfig()
DEVICE = small_device(601)


def _refine(ac, config: RefineConfig = CFG.refine, **kw):
    est = estimate_theta(ac.capture, ac.device, CFG.estimate)
    res = refine_theta(ac.capture, est.theta, ac.device, config, start_upright=True, **kw)
    return est, res


def _errors(series: ThetaSeries, ac) -> np.ndarray:
    return series.theta_rad - ac.truth_at(series.t_s)


def _rms(e):
    return float(np.sqrt(np.mean(e**2)))


def _p95(e):
    return float(np.percentile(np.abs(e), 95))


def _noise_sigma_rad(ac, *, range_noise_m: float = 0.002) -> np.ndarray:
    """Per profile, the standard deviation of theta that its own floor points give, from the
    noise model alone (inf where no half sees the floor).

    A half's residual is its mean floor height h_m; a return's range noise sigma_r moves its
    height by sigma_r cos(a) cos(theta) (the beam's vertical component), so the mean of N points
    has var(h_m) = sum_j (sigma_r cos a_j cos theta_j)^2 / N^2, and d h_m / d theta =
    mean_j -(R0 - R1 + Z_j) sin(theta_j) (~ R0 tan theta). The two halves combine by inverse
    variance. Floor points: true height ~0, within the refine's 1.5 m floor range; halves with
    fewer than 8 (min_floor_points) carry nothing. The truth, not the code under test, picks
    them.
    """
    cap, dev = ac.capture, ac.device
    _, z = cap.points_sensor_xz()
    th, a = ac.beam_theta_rad, cap.angle_rad
    u = dev.sensor_offset_m + z
    floor = (
        cap.valid
        & (np.abs(dev.rolling_radius_m + u * np.cos(th)) < 0.01)
        & (cap.range_m <= CFG.refine.max_floor_range_m)
    )
    info = np.zeros(cap.n_profiles)
    for half in (a < 0, a >= 0):
        m = floor & half
        n = m.sum(axis=1)
        slope = np.where(m, -u * np.sin(th), 0.0).sum(axis=1) / np.maximum(n, 1)
        var = np.where(m, (range_noise_m * np.cos(a) * np.cos(th)) ** 2, 0.0).sum(axis=1)
        var = var / np.maximum(n, 1) ** 2
        seen = n >= CFG.refine.min_floor_points
        info += np.where(seen, slope**2 / np.where(seen, var, 1.0), 0.0)
    with np.errstate(divide="ignore"):
        return 1.0 / np.sqrt(info)


def _assert_within_noise_bound(e: np.ndarray, ac, keep: np.ndarray | None = None) -> None:
    """RMS of error / noise sigma <= 1 over the profiles >= 0.2 rad from a vertical that see the
    floor (at the verticals d h / d theta -> 0 and the prior carries theta: the sigma tests).

    Why 1: each profile's own floor points alone give an error of RMS 1 in these units; the
    refine adds the neighbours' data through the jerk prior, and the flat-floor model is exact on
    analytic captures, so it can only do better. Over ~450 profiles the RMS itself scatters by
    ~3 %. Today these captures reach 0.6-0.92, so a refinement twice as noisy fails."""
    sigma = _noise_sigma_rad(ac)
    phase = np.mod(ac.truth_at(ac.capture.profile_t_s), math.pi)
    well = (np.minimum(phase, math.pi - phase) > 0.2) & np.isfinite(sigma)
    if keep is not None:
        well &= keep
    assert well.sum() > 200
    normalised = _rms(e[well] / sigma[well])
    assert normalised <= 1.0, normalised


@pytest.fixture(scope="module")
def wobbly():
    """~1 turn/s with an off-centre mass modulating the speed every turn."""
    motion = Motion(knots=((0.0, 2 * math.pi), (6.0, 2 * math.pi * 0.8)), mass_wobble=0.2)
    return analytic_capture(motion, 6.0, device=DEVICE, noise_m=0.002, seed=3)


@pytest.fixture(scope="module")
def pushed():
    """At rest, a push, slowing, a second push, rolling to a stop, at rest."""
    return analytic_capture(pushed_motion(), 7.5, device=DEVICE, noise_m=0.002, seed=4)


@pytest.mark.parametrize("case", ["wobbly", "pushed"])
def test_flat_floor_targets_and_10x_over_the_paper(case, request):
    ac = request.getfixturevalue(case)
    est, res = _refine(ac)
    e, e0 = _errors(res.theta, ac), _errors(est.theta, ac)
    assert res.solution.ok
    assert _rms(e) <= 2e-3 and _p95(e) <= 5e-3, (_rms(e), _p95(e))
    assert _rms(e0) >= 10 * _rms(e) and _p95(e0) >= 10 * _p95(e)
    _assert_within_noise_bound(e, ac)


def test_monotone_and_still_while_stopped(pushed):
    _, res = _refine(pushed)
    theta = res.theta.theta_rad
    assert np.min(np.diff(theta)) >= -1e-9
    t = res.theta.t_s
    for a, b in ((0.05, 0.35), (6.9, 7.45)):  # pushed_motion is at rest here
        inside = (t > a) & (t < b)
        assert np.ptp(theta[inside]) < 2e-3
    # the pushes (0.4-0.7 s and 3.2-3.5 s) are reported where they begin, and nothing else is
    events = np.array(res.report()["push_times_s"])
    assert events.size == 2 and np.all(np.abs(events - [0.4, 3.2]) < 0.1), events


def test_uncertainty_is_largest_where_floor_distance_is_flat_in_theta(wobbly):
    """d(height)/d(theta) = R0 tan(theta): no information at the verticals, much at 45 deg."""
    _, res = _refine(wobbly)
    sigma = res.theta.sigma_rad
    assert sigma is not None and np.all(np.isfinite(sigma)) and np.all(sigma > 0)
    phase = np.mod(wobbly.truth_at(res.theta.t_s), math.pi)
    vertical = np.minimum(phase, math.pi - phase) < 0.05
    oblique = np.abs(phase - math.pi / 4) < 0.1
    assert np.median(sigma[vertical]) > 2 * np.median(sigma[oblique])
    report = res.report()
    assert report["profiles_without_floor"] > 0 and report["no_floor_intervals_s"]
    assert (
        report["pushes"] == 0 and report["brakes"] == 0
    )  # an off-centre mass's rhythm is not a push


@pytest.mark.parametrize("jerk_loss", [Loss.QUADRATIC, Loss.HUBER])
def test_fast_solver_reaches_the_ipopt_optimum(pushed, jerk_loss):
    """The shipped solver against IPOPT on the exact problem (Huber via slack variables)."""
    config = RefineConfig(**(CFG.refine.model_dump() | {"jerk_loss": jerk_loss.value}))
    _, res = _refine(pushed, config)
    tau = res.theta.t_s
    problem = build_problem(
        tau,
        res.observations,
        pushed.device,
        config,
        start_anchor=(float(pushed.capture.profile_t_s[0]), 0.0, config.start_anchor_sigma_rad),
    )
    start = res.theta.theta_rad + 0.01 * np.sin(np.arange(tau.size) / 7.0)
    start = np.maximum.accumulate(start)
    fast = solve_gauss_newton(problem, start)
    slow = solve_reference(problem, start)
    assert fast.ok and slow.ok
    # Gauss-Newton stops once its steps fall below 1e-7 rad; where theta is weakly observed (at
    # rest near a vertical) convergence is linear and the optimum can be ~10 steps further.
    assert abs(fast.cost - slow.cost) <= 1e-8 * slow.cost
    assert np.max(np.abs(fast.theta_rad - slow.theta_rad)) <= 1e-5


def _corrupt_floor(ac, share: float, seed: int) -> tuple[Capture, np.ndarray]:
    """A car bonnet or drain under ``share`` of the profiles: their floor returns come back short.
    Returns the capture and which profiles are corrupted."""
    cap = ac.capture
    rng = np.random.default_rng(seed)
    bad = rng.random(cap.n_profiles) < share
    x, z = cap.points_sensor_xz()
    theta = ac.beam_theta_rad
    height = ac.device.rolling_radius_m + (ac.device.sensor_offset_m + z) * np.cos(theta)
    floor = np.abs(height) < 0.01
    hit = bad[:, None] & floor & cap.valid
    ranges = np.array(cap.range_m)
    ranges[hit] *= 0.85  # an object 15 % closer than the floor along every beam
    return Capture(
        profile_t_s=cap.profile_t_s,
        angle_rad=cap.angle_rad,
        range_m=ranges,
        intensity=cap.intensity,
        valid=cap.valid,
        point_dt_s=cap.point_dt_s,
        source="corrupted",
    ), bad


def test_robust_loss_holds_with_5_percent_corrupted_profiles(wobbly):
    corrupted, bad = _corrupt_floor(wobbly, 0.05, seed=11)

    class Corrupted:
        capture, device = corrupted, wobbly.device
        truth_at = staticmethod(wobbly.truth_at)

    _, robust = _refine(Corrupted)
    quad_cfg = RefineConfig(**(CFG.refine.model_dump() | {"data_loss": "quadratic"}))
    _, plain = _refine(Corrupted, quad_cfg)
    e_robust, e_plain = _errors(robust.theta, wobbly), _errors(plain.theta, wobbly)
    assert _rms(e_robust) <= 2e-3 and _p95(e_robust) <= 5e-3
    _assert_within_noise_bound(e_robust, wobbly, keep=~bad)  # as if nothing were corrupted
    assert _rms(e_robust) < 0.5 * _rms(e_plain)
    assert robust.report()["downweighted_observations"] >= 0.5 * 0.05 * 2 * corrupted.n_profiles


def test_windows_join_seamlessly(wobbly):
    _, whole = _refine(wobbly)
    windowed_cfg = RefineConfig(
        **(CFG.refine.model_dump() | {"window_profiles": 150, "window_overlap_profiles": 120})
    )
    _, parts = _refine(wobbly, windowed_cfg)
    assert parts.windows > 1
    assert np.max(np.abs(parts.theta.theta_rad - whole.theta.theta_rad)) < 1e-6


class _Backwards:
    """theta = 3t + 3 sin(1.5t): rolls back for about 1.1 s (from 2 pi + 0.55 to 2 pi - 0.55).

    Its turning points are not at a vertical: a reversal exactly at a vertical is invisible to
    the floor (the mirror image of the path, rolling on, fits the same distances)."""

    def theta(self, t):
        t = np.asarray(t, float)
        return 3 * t + 3 * np.sin(1.5 * t)

    def truth(self, t0, t1, rate_hz=20_000.0):
        t = np.arange(t0, t1, 1 / rate_hz)
        return ThetaSeries(t, self.theta(t))


def test_a_wheel_rolling_backwards_is_a_clear_error():
    """The message names the stretch, why it is refused and the config key that lifts it."""
    ac = analytic_capture(_Backwards(), 4.0, device=DEVICE, noise_m=0.002, seed=5)
    with pytest.raises(InputFileError, match="rolls backwards between") as info:
        _refine(ac)
    expected = (
        r"analytic corridor: the wheel rolls backwards between (\d+\.\d\d) s and (\d+\.\d\d) s "
        r"\(the floor data disagree with a stopped wheel there, and no forward motion explains "
        r"them\); set refine\.allow_backwards = true to solve it"
    )
    found = re.fullmatch(expected, str(info.value))
    assert found, str(info.value)
    a, b = float(found[1]), float(found[2])
    assert 0 < a < b < 4.0


def test_too_short_and_floorless_captures_fail(wobbly):
    short = wobbly.capture.select_profiles(slice(0, 5))
    with pytest.raises(InputFileError, match="refine needs at least 8"):
        refine_theta(short, ThetaSeries(short.zenith_t_s(), np.linspace(0, 0.2, 5)), DEVICE)
    cap = wobbly.capture
    x, z = cap.points_sensor_xz()
    height = DEVICE.rolling_radius_m + (DEVICE.sensor_offset_m + z) * np.cos(wobbly.beam_theta_rad)
    no_floor = Capture(
        profile_t_s=cap.profile_t_s,
        angle_rad=cap.angle_rad,
        range_m=cap.range_m,
        intensity=cap.intensity,
        valid=cap.valid & (height > 0.02),
        point_dt_s=cap.point_dt_s,
        source="floorless.npz",
    )
    guess = ThetaSeries(cap.zenith_t_s(), wobbly.truth_at(cap.zenith_t_s()))
    with pytest.raises(InputFileError, match="floorless.npz: only .* show a floor"):
        refine_theta(no_floor, guess, DEVICE)


def test_pipeline_handles_a_start_in_any_orientation():
    """The paper assumes theta(0) = 0; run_refine checks it and detects the phase otherwise."""
    from vilma_opt.config import load_config
    from vilma_opt.run import run_refine

    cfg = load_config(
        None,
        [
            f"device.upright_down_channel_distance_m={DEVICE.upright_down_channel_distance_m}",
            "filter.enabled=false",
        ],
    )
    for theta0 in (0.0, 2.0):
        motion = Motion(
            knots=((0.0, 2 * math.pi), (4.0, 2 * math.pi * 0.8)), mass_wobble=0.1, theta0_rad=theta0
        )
        ac = analytic_capture(motion, 4.0, device=DEVICE, noise_m=0.002, seed=9)
        run = run_refine(ac.capture, cfg)
        e = _errors(run.theta, ac)
        assert run.start_upright is (theta0 == 0.0)
        assert _rms(e) <= 2e-3 and _p95(e) <= 5e-3, (theta0, _rms(e), _p95(e))
        _assert_within_noise_bound(e, ac)


def test_a_stop_with_no_floor_in_view_is_bridged_and_reported_weak():
    """The wheel rests for 2 s with the scan plane horizontal (theta = 2.5 pi): no floor in view.
    The model bridges the stretch, the report lists it as without floor and weak, and the
    stated uncertainty is calibrated: over the bridged rest it covers the real error (3 sigma,
    no slack: the error there is tens of mrad, a slack of 1 mrad would decide nothing), and
    where the floor is in view 90..99 % of the errors lie within 2 sigma (a Gaussian gives
    95.4 %) with sigma at most 3x the RMS error (the bounds of issue 20: sigma x0.3 or x4 fails
    them)."""
    w = 2 * math.pi
    base = Motion(knots=((0.0, w), (1.5, w), (2.0, 0.0), (4.0, 0.0), (4.4, w), (6.0, w)))
    stop = float(base.theta(np.array([3.0]))[0])
    motion = Motion(knots=base.knots, theta0_rad=2.5 * math.pi - stop)  # rest at 2.5 pi
    ac = analytic_capture(motion, 6.0, device=DEVICE, noise_m=0.002, seed=11)
    cap = ac.capture
    guess = ThetaSeries(cap.zenith_t_s(), ac.truth_at(cap.zenith_t_s()) + 0.02)
    result = refine_theta(cap, guess, DEVICE)
    report = result.report(0.005)
    t = result.theta.t_s
    rest = (t > 2.0) & (t < 4.0)
    away = (t < 1.6) | (t > 4.3)  # the floor in view, away from the approach and the restart
    assert any(a <= 2.0 and b >= 3.9 for a, b in report["no_floor_intervals_s"]), report[
        "no_floor_intervals_s"
    ]
    assert any(a <= 2.0 and b >= 3.9 for a, b in report["weak_intervals_s"]), report[
        "weak_intervals_s"
    ]
    sigma = result.theta.sigma_rad
    assert np.median(sigma[rest]) > 100 * np.median(sigma[away])
    err = _errors(result.theta, ac)
    assert np.all(np.abs(err[rest]) <= 3 * sigma[rest])
    within = float(np.mean(np.abs(err[away]) <= 2 * sigma[away]))
    assert 0.90 <= within <= 0.99, f"{100 * within:.1f} % of the errors within 2 sigma"
    ratio = float(np.sqrt(np.mean(sigma[away] ** 2) / np.mean(err[away] ** 2)))
    assert ratio <= 3.0, f"sigma {ratio:.2f}x the RMS error where the floor is in view"
    assert _rms(err[away]) <= 1.5e-3 and np.abs(err[rest]).max() < 0.05


def test_start_anchor_counts_in_the_uncertainty():
    """theta(0) = 0 held by the anchor: the first profile's sigma reflects it (it did not once)."""
    ac = analytic_capture(pushed_motion(), 4.0, device=DEVICE, noise_m=0.002, seed=12)
    cap = ac.capture
    guess = ThetaSeries(cap.zenith_t_s(), ac.truth_at(cap.zenith_t_s()))
    free = refine_theta(cap, guess, DEVICE).theta.sigma_rad
    held = refine_theta(cap, guess, DEVICE, start_upright=True).theta.sigma_rad
    assert held[0] < free[0] / 4
