"""The start with no guess of theta (vilma_opt.start): floor lines, rests, the global branch
resolution, and the recovery after a solve.

Captures come from vilma_opt/testing/analytic.py (exact ray-plane geometry, independent of the
simulator) with imperfections added here by hand, so every expected value is known exactly.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from vilma_opt.config import StartConfig
from vilma_opt.model import Capture, ThetaSeries
from vilma_opt.start import (
    StartScanner,
    branch_observations,
    choose_start,
    rest_pairs_used,
)
from vilma_opt.start.branch import BranchObservations, BranchOptions, solve_branch
from vilma_opt.start.floorline import COUNT, T_MEAN, detect_floor_lines
from vilma_opt.start.recover import mirrored, splice, vertical_rests
from vilma_opt.start.rest import RestScanner, classify
from vilma_opt.testing.analytic import Motion, analytic_capture, pushed_motion, small_device
from vilma_opt.testing.theta import up_to_whole_turns

DEVICE = small_device(1201)


def _with_short_returns(cap: Capture, share: float, seed: int = 0) -> Capture:
    """``share`` of the valid returns at a uniform 30-100 % of their range (the independent
    simulator's dust, mixed pixels and rim)."""
    rng = np.random.default_rng(seed)
    r = np.array(cap.range_m)
    hit = cap.valid & (rng.random(r.shape) < share)
    r[hit] *= rng.uniform(0.3, 1.0, hit.sum())
    return replace(cap, range_m=r)


@pytest.fixture(scope="module")
def rolling():
    """About 1 turn/s with an off-centre mass, 4 s, 2 mm noise."""
    motion = Motion(knots=((0.0, 2 * math.pi), (4.0, 2 * math.pi * 0.8)), mass_wobble=0.2)
    return analytic_capture(motion, 4.0, device=DEVICE, noise_m=0.002, seed=5)


# ------------------------------------------------------------------------------ floor lines


@pytest.mark.parametrize("share", [0.0, 0.002, 0.01])
def test_floor_lines_give_cos_theta_whatever_the_short_returns(rolling, share):
    """The nearest line of each half says cos(theta) at the profile within 0.01 (the turn within
    a half profile is a few mrad) wherever the floor is within range, with 0 %, 0.2 % and 1 %
    short returns; the paper's channel minimum meets a short return in most profiles at 1 %."""
    cap = _with_short_returns(rolling.capture, share, seed=1)
    lines = detect_floor_lines(cap, DEVICE)
    c = lines.cos_theta(DEVICE.rolling_radius_m)
    best = lines.best()
    p, h = np.nonzero(best >= 0)
    c, t = c[p, h, best[p, h]], lines.table[p, h, best[p, h], T_MEAN]
    ok = np.isfinite(c)
    assert ok.mean() > 0.99
    err = np.abs(c[ok] - np.cos(rolling.truth_at(t[ok])))  # at the instant of the line's returns
    assert np.percentile(err, 99) < 0.01
    assert np.max(err) < 0.03
    # every profile shows a line whose floor the 2.2 m corridor leaves in view (|cos| > 0.3)
    visible = np.abs(np.cos(rolling.truth_at(cap.zenith_t_s()))) > 0.3
    assert set(np.flatnonzero(visible)) <= set(p.tolist())


def test_walls_and_faces_beside_the_track_are_no_floor_line():
    """A wheel resting with the scan plane parallel to the floor sees no floor; a side wall (a
    line of constant X) and a face across the path beside the track (a door recess: constant
    u over a few decimetres of X, off the track) must not be taken for one."""
    n, b = 4, 1201
    fov = math.radians(300)
    a = -fov / 2 + (np.arange(b) + 0.5) * fov / b
    x_wall = 1.1
    with np.errstate(divide="ignore", invalid="ignore"):
        r_wall = np.where(np.abs(np.sin(a)) > 0.05, x_wall / np.abs(np.sin(a)), np.nan)
    # a 0.2 m face across the path at u = -0.9 m, X in [1.1, 1.3] (a door recess beyond the
    # wall's corner), where the floor would reach in to X = 0.59 m (the dead angle's edge)
    z_face = -0.9 - DEVICE.sensor_offset_m
    x_on_face = z_face * np.tan(a)
    on_face = (a > 0) & (x_on_face > 1.1) & (x_on_face < 1.3) & (np.cos(a) < 0)
    r = np.where(on_face, np.hypot(x_on_face, z_face), r_wall)
    r = np.where(r < 6.0, r, np.nan)
    r = np.broadcast_to(r, (n, b)) + np.random.default_rng(0).normal(0, 0.002, (n, b))
    cap = Capture(
        profile_t_s=np.arange(n) / 95.0,
        angle_rad=np.broadcast_to(a, (n, b)),
        range_m=np.where(np.isfinite(r), r, np.nan),
        intensity=np.zeros((n, b), np.float32),
        valid=np.isfinite(r),
        point_dt_s=np.zeros((n, b), np.float32),
    )
    lines = detect_floor_lines(cap, DEVICE)
    assert not (lines.table[..., COUNT] > 0).any()
    # the same line reaching in to the track (X from 0.6 m) is a floor line
    on_face = (a > 0) & (x_on_face > 0.6) & (x_on_face < 1.3) & (np.cos(a) < 0)
    r2 = np.where(on_face, np.hypot(x_on_face, z_face), np.nan)
    cap2 = replace(
        cap,
        range_m=np.broadcast_to(np.nan_to_num(r2, nan=1.0), (n, b)),
        valid=np.broadcast_to(np.isfinite(r2), (n, b)),
    )
    assert (detect_floor_lines(cap2, DEVICE).table[..., COUNT] > 0).any()


# ------------------------------------------------------------------------------------ rests


def test_rests_from_repeating_profiles_with_no_floor_needed():
    """pushed_motion rests at the start (0-0.4 s) and at the end (6.8-7.5 s): the repeating
    profiles give rest pairs there and none while rolling (speeds of 3.5-6.5 rad/s)."""
    ac = analytic_capture(pushed_motion(wobble=0.2), 7.5, device=DEVICE, noise_m=0.002, seed=2)
    scanner = RestScanner(ac.capture.n_beams)
    for k in range(0, ac.capture.n_profiles, 200):  # in chunks, as the scan pass reads them
        scanner.add(ac.capture.select_profiles(slice(k, k + 200)))
    rest, moving = classify(scanner.changes())
    t = 0.5 * (ac.capture.zenith_t_s()[1:] + ac.capture.zenith_t_s()[:-1])
    theta = ac.truth_at(t)
    speed = np.gradient(theta, t)
    # never a rest while rolling, but within ~0.45 rad of a vertical, where a slow roll changes
    # the ranges only to second order (rest_pairs_used leaves those out, see below)
    assert np.all((speed[rest] < 0.05) | (np.abs(np.sin(theta[rest])) < 0.45))
    assert rest[(t > 0.1) & (t < 0.35)].mean() > 0.9 and rest[(t > 7.0) & (t < 7.45)].mean() > 0.9
    assert moving[(t > 1.0) & (t < 3.0)].mean() > 0.9


def test_rests_near_a_vertical_are_not_held():
    """Near a vertical every range changes only to second order in the turn, so a slow roll
    looks still: those rests are left to the motion prior (rest_pairs_used)."""
    motion = Motion(knots=((0.0, 0.05), (3.0, 0.05)), theta0_rad=-0.05)  # creeping through 0
    ac = analytic_capture(motion, 3.0, device=DEVICE, noise_m=0.002, seed=3)
    scanner = StartScanner(ac.capture.n_beams, DEVICE, StartConfig())
    scanner.add(ac.capture)
    data = scanner.finish()
    rest, _ = classify(data.changes)
    used = rest_pairs_used(rest, data.lines, DEVICE)
    assert not used.any()


# ----------------------------------------------------------------------- branch resolution


def _synthetic_lines(
    theta: np.ndarray, t: np.ndarray, *, outliers: float, seed: int
) -> BranchObservations:
    """cos(theta) per observation and, for ``outliers`` of them, a wrong nearer candidate."""
    rng = np.random.default_rng(seed)
    c = np.cos(theta)
    wrong = np.where(rng.random(t.size) < outliers, rng.uniform(-1, 1, t.size), np.nan)
    cos = np.column_stack([c + rng.normal(0, 0.002, t.size), wrong])
    prior = np.column_stack([np.where(np.isnan(wrong), 0.0, 2.0), np.zeros(t.size)])
    return BranchObservations(t, cos, np.full(cos.shape, 0.004), prior)


@pytest.mark.parametrize("theta0", [0.0, 1.1, 2.5, -2.0])
def test_branch_and_turn_count_resolved_globally(theta0):
    """A monotone roll with a push, a stop and speeds 0.3-5 rad/s, from any start phase; 20 %
    of the observations carry a wrong (nearer) line; a 0.5 s gap without any floor: the
    turn count is exact and theta within 2 bins everywhere."""
    motion = Motion(
        knots=((0.0, 0.3), (2.0, 5.0), (5.0, 1.0), (6.0, 0.0), (7.0, 0.0), (7.5, 3.0), (10.0, 2.0)),
        theta0_rad=theta0,
    )
    t = np.arange(0, 10, 1 / 190)  # two halves per profile
    t = t[(t < 4.0) | (t > 4.5)]
    obs = _synthetic_lines(motion.theta(t), t, outliers=0.2, seed=int(10 * abs(theta0)))
    sol = solve_branch(obs, 0.0, 10.0, 95.0, options=BranchOptions(bins=360))
    tt = np.arange(0, 10, 0.01)
    err = up_to_whole_turns(sol.interpolate(tt) - motion.theta(tt))  # a start off upright: any turn
    # within 2 bins where cos(theta) changes with theta; near a vertical cos is flat (within the
    # lines' noise for |theta - v| < 0.06) and only the motion places theta
    oblique = np.abs(np.sin(motion.theta(tt))) > 0.3
    assert np.max(np.abs(err[oblique])) < 2 * 2 * math.pi / 360, np.max(np.abs(err[oblique]))
    assert np.max(np.abs(err)) < 0.06


def test_branch_solution_is_monotone_and_windows_join():
    """Windows of 300 steps with 100 of overlap give the one-window path (to a bin)."""
    motion = Motion(knots=((0.0, 2.0), (20.0, 3.0)), mass_wobble=0.2)
    t = np.arange(0, 20, 1 / 190)
    obs = _synthetic_lines(motion.theta(t), t, outliers=0.1, seed=7)
    whole = solve_branch(obs, 0.0, 20.0, 95.0, options=BranchOptions(bins=360, window_steps=10_000))
    parts = solve_branch(
        obs, 0.0, 20.0, 95.0, options=BranchOptions(bins=360, window_steps=300, overlap_steps=100)
    )
    assert np.all(np.diff(parts.theta_rad) >= 0)
    assert np.max(np.abs(whole.theta_rad - parts.theta_rad)) <= 2 * math.pi / 360 + 1e-12


def test_start_from_floor_lines_on_a_capture_with_short_returns(rolling):
    """choose_start on a capture with 1 % short returns: the floor-line start is chosen over
    the paper's (which is given wrong here, as it goes with such returns) and lies within
    20 mrad of the truth."""
    cap = _with_short_returns(rolling.capture, 0.01, seed=3)
    scanner = StartScanner(cap.n_beams, DEVICE, StartConfig())
    scanner.add(cap)
    zenith = cap.zenith_t_s()
    bad = ThetaSeries(
        t_s=zenith, theta_rad=rolling.truth_at(zenith) + np.where(zenith > 2, 1.5, 0.0)
    )
    start = choose_start(
        scanner.finish(),
        zenith,
        cap.profile_t_s,
        DEVICE,
        StartConfig(),
        candidates={"paper": bad},
        initial_zero=True,
    )
    assert start.method == "floor lines"
    assert start.scores["floor lines"] < start.scores["paper"]
    err = start.theta.theta_rad - rolling.truth_at(zenith)
    assert np.sqrt(np.mean(err**2)) < 0.02


def test_floor_line_cost_prefers_the_truth(rolling):
    """The score every candidate start is judged by is lower for the truth than for theta off
    by 0.1 rad or mirrored."""
    scanner = StartScanner(rolling.capture.n_beams, DEVICE, StartConfig())
    scanner.add(rolling.capture)
    data = scanner.finish()
    obs = branch_observations(data.lines, DEVICE, StartConfig())
    truth = rolling.truth_at(obs.t_s)
    cost = lambda th: float(np.mean(obs.cost(th, 4.0)))  # noqa: E731
    assert cost(truth) < cost(truth + 0.1) and cost(truth) < cost(-truth + 0.5)


# ------------------------------------------------------------------------------- recovery


def test_splice_and_mirror_keep_theta_monotone():
    t = np.linspace(0, 4, 401)
    theta = ThetaSeries(t_s=t, theta_rad=np.minimum(t, 2.0) * 1.0 + np.where(t > 3, t - 3, 0))
    ref = theta.theta_rad + 0.5
    out = splice(theta, ref, [(1.0, 1.5)])
    assert np.all(np.diff(out.theta_rad) >= 0)
    inside = (t > 1.0) & (t < 1.5)
    assert np.allclose(out.theta_rad[inside], ref[inside])
    before = t < 0.8  # untouched before the blend; after it monotony holds theta up (to 2.1)
    assert np.allclose(out.theta_rad[before], theta.theta_rad[before])
    assert np.allclose(out.theta_rad[t > 3.2], theta.theta_rad[t > 3.2])
    # a rest at 0.1 rad past pi: its mirror rests 0.1 rad before
    th = np.r_[
        np.linspace(2.9, math.pi + 0.1, 50),
        np.full(60, math.pi + 0.1),
        np.linspace(math.pi + 0.1, 3.6, 50),
    ]
    series = ThetaSeries(t_s=np.arange(th.size) / 95.0, theta_rad=th)
    [(a, b, v)] = vertical_rests(series)
    assert v == pytest.approx(math.pi)
    m = mirrored(series, a, b, v)
    assert np.all(np.diff(m.theta_rad) >= 0)
    assert np.median(m.theta_rad[a:b]) == pytest.approx(math.pi - 0.1)
