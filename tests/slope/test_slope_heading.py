"""The slope-heading model (issue 9): theta plus pitch, roll, heading, drift and elevation.

Unit tests check the kinematics against Eq. 8 and the simulator's own pose convention, the
Jacobians against finite differences, the surface observations against an exact analytic
corridor, and the monotone step against CasADi's QP. Integration tests simulate short car-park
captures with the simulator's floor (drains and grade: about 5 cm over 3-9 m) and heading
drift (the paper's 0.1 m per 10 m), and check that the model recovers the injected pitch,
elevation and lateral drift within the issue's targets, that vertical faces come out vertical,
and that on a flat, straight capture it is not worse than the 1-DoF model.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import scipy.sparse as sp

from vilma_opt.config import SlopeConfig, VilmaConfig, load_config
from vilma_opt.reconstruct import place, sensor_to_world
from vilma_opt.slope import SlopeHeadingModel, SlowStates, collect, refine_slope_heading
from vilma_opt.slope.kinematics import world_points
from vilma_opt.slope.problem import Layout
from vilma_opt.slope.solvers import _MonotoneQP, _StepSolver
from vilma_opt.testing.analytic import Corridor, analytic_capture, pushed_motion, small_device

# ----------------------------------------------------------------------------- kinematics


def test_zero_states_are_eq8():
    """With every slow state zero the model is the paper's Eq. 8, to rounding."""
    rng = np.random.default_rng(0)
    dev = VilmaConfig().device
    n = 500
    x, z = rng.uniform(-5, 5, n), rng.uniform(-5, 5, n)
    th = np.sort(rng.uniform(0, 60, n))
    st = np.zeros((n, 5))
    got = world_points(
        x, dev.sensor_offset_m + z, th, st, dev.rolling_radius_m * th, dev.rolling_radius_m
    )
    np.testing.assert_allclose(got, sensor_to_world(x, z, th, dev), atol=1e-12)


def test_world_point_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    n, r0 = 200, 0.25
    x, w = rng.uniform(-3, 3, n), rng.uniform(-4, 4, n)
    th = rng.uniform(0, 20, n)
    st = rng.normal(0, [0.03, 0.03, 0.05, 0.2, 0.05], (n, 5))
    along = rng.uniform(0, 10, n)
    _, J = world_points(x, w, th, st, along, r0, jacobian=True)
    h = 1e-6
    for j in range(6):
        d_th = h if j == 0 else 0.0
        d_st = np.zeros(5)
        if j:
            d_st[j - 1] = h
        up = world_points(x, w, th + d_th, st + d_st, along, r0)
        dn = world_points(x, w, th - d_th, st - d_st, along, r0)
        fd = (up - dn) / (2 * h)
        if j == 0:  # the contact's motion R0 * tangent, checked with the states' own tangent
            from vilma_opt.slope.kinematics import tangent

            fd = fd + r0 * tangent(st)
        np.testing.assert_allclose(J[:, :, j], fd, atol=1e-6, err_msg=f"column {j}")


@functools.cache
def _motion_on_sloped_floor():
    """The simulator's wheel rolling on a graded floor with drains and heading drift."""
    from vilma_opt.simulate.motion import simulate_motion
    from vilma_opt.simulate.scene import AnalyticFloor, HeightField

    floor = AnalyticFloor(
        HeightField(grade=(0.01, 0.004), drains=((0.8, 4.0, 0.05, 3.0), (-0.8, 9.0, 0.05, 4.0)))
    )
    cfg = VilmaConfig()
    motion = simulate_motion(
        floor, cfg.device, cfg.simulate.motion, duration_s=12.0, rng=np.random.default_rng([3, 0])
    )
    return motion, cfg.device


def _truth_states(path, r0: float, step: float = 0.02) -> SlowStates:
    s = r0 * path.rolled_rad
    knots = np.arange(-0.5, s[-1], step)
    vals = np.column_stack(
        [
            np.interp(knots, s, v)
            for v in (
                path.tilt_rad,
                path.roll_rad,
                path.heading_rad,
                path.contact_xyz[:, 0],
                path.contact_xyz[:, 2],
            )
        ]
    )
    return SlowStates(float(knots[0]), step, vals, 0.0)


def test_model_poses_match_the_simulator():
    """The model's pose (Rz(heading) Ry(roll) Rx(-theta - pitch), contact + R0 n + offset zenith)
    is the simulator's, given the simulator's path states: an independent check of the model."""
    motion, dev = _motion_on_sloped_floor()
    t = np.linspace(0.0, 12.0, 600)
    truth = motion.trajectory(t)
    assert np.ptp(motion.path.tilt_rad) > 0.02 and np.ptp(motion.path.roll_rad) > 0.01
    model = SlopeHeadingModel.of(
        motion.theta_series(t, floor_relative=True),
        _truth_states(motion.path, dev.rolling_radius_m),
        dev,
    )
    traj = model.trajectory()
    np.testing.assert_allclose(
        traj.positions_xyz, truth.positions_xyz, atol=2e-4
    )  # 2 cm knots: < 0.2 mm
    dots = np.abs(np.einsum("ij,ij->i", traj.quat_xyzw, truth.quat_xyzw))
    assert np.degrees(2 * np.arccos(np.clip(dots, -1, 1))).max() < 0.01


# --------------------------------------------------------------------------- observations


@functools.cache
def _corridor():
    dev = small_device(beams=601)
    corridor = Corridor(ceiling_m=2.5)
    return analytic_capture(pushed_motion(), 7.0, device=dev, corridor=corridor), dev


def test_surface_observations_are_exact_on_the_analytic_corridor():
    """Under the true theta the floor line's height on the track is 0 and the ceiling lines'
    mean height is the ceiling's, to a fraction of a millimetre (no range noise)."""
    ac, dev = _corridor()
    truth = ac.truth()
    data = collect(ac.capture, truth, dev, SlopeConfig())
    assert len(data.floor) > 300 and len(data.ceiling) > 300 and len(data.sweeps) >= 3
    model = SlopeHeadingModel.of(truth, SlowStates.zeros(-2, 10, 0.25, 0.0), dev)
    from vilma_opt.slope.api import _surface_heights

    floor_h = _surface_heights(data.floor, model)  # the floor is at z = 0
    ceil_h = _surface_heights(data.ceiling, model)
    assert np.percentile(np.abs(floor_h), 95) < 2e-4
    assert np.percentile(np.abs(ceil_h - 2.5), 95) < 2e-4
    assert np.all(data.floor.xbar_m == pytest.approx(0.0, abs=1e-9))  # heights on the wheel's track


def test_chunked_reconstruction_equals_whole():
    ac, dev = _corridor()
    grid = SlowStates.zeros(-2, 10, 0.25, 0.0)
    model = SlopeHeadingModel.of(
        ac.truth(),
        grid.with_values(np.tile([0.01, -0.005, 0.02, 0.0, 0.0], (grid.n_knots, 1))),
        dev,
    )
    whole = place(ac.capture, model, chunk_profiles=10_000)
    parts = [
        place(ac.capture.select_profiles(slice(a, a + 97)), model, first_profile=a)
        for a in range(0, ac.capture.n_profiles, 97)
    ]
    np.testing.assert_array_equal(np.concatenate([p.points_xyz for p in parts]), whole.points_xyz)
    np.testing.assert_array_equal(
        np.concatenate([p.profile_index for p in parts]), whole.profile_index
    )


# ---------------------------------------------------------------------------------- solver


def test_active_set_step_equals_the_casadi_qp():
    """Where the free step would turn theta backwards, the active-set step is the monotone QP's
    minimiser (CasADi piqp)."""
    rng = np.random.default_rng(4)
    P, K = 60, 6
    L = Layout(P, K, 1)
    n = L.size
    # theta block: banded (jerk-like) + diagonal data; slow block dense; a sparse coupling
    D3 = sp.diags([-1.0, 3.0, -3.0, 1.0], [0, 1, 2, 3], shape=(P - 3, P))
    Htt = (D3.T @ D3) * 50.0 + sp.diags(rng.uniform(0.5, 2.0, P))
    A = rng.normal(size=(n - P, n - P))
    Hss = A @ A.T + np.eye(n - P)
    Hts = sp.random(P, n - P, density=0.05, random_state=5) * 0.3
    H = sp.bmat([[Htt, Hts], [Hts.T, sp.csr_matrix(Hss)]]).tocsr()
    theta = np.r_[np.zeros(20), np.linspace(0.0, 4.0, 40)]  # at rest, then rolling
    g = rng.normal(size=n) * 5.0
    g[:20] = np.linspace(-3, 3, 20)  # pushes the rest period backwards in places
    stepper = _StepSolver(L, allow_backwards=False)
    step, used = stepper.step(H, H, g, theta)
    assert used == "active"
    qp = _MonotoneQP(abs(H) + sp.eye(n, format="csr"), L)
    ref, ok = qp.solve(H, g, theta, np.full(n, 1e3))
    assert ok

    def model(d):
        return g @ d + 0.5 * d @ (H @ d)

    assert np.min(np.diff(theta + step[:P])) > -1e-6  # held at zero by a stiff penalty: ~1e-8 rad
    assert model(step) <= model(ref) + 1e-6 * abs(model(ref))
    np.testing.assert_allclose(step, ref, atol=1e-5)


@functools.cache
def _ramp(slope_rad: float, tilt_sigma: float):
    """The analytic corridor (vilma_opt/testing/analytic.py, independent of the simulator) tilted by
    ``slope_rad``: its ceiling is parallel to the floor, only the end walls stand vertical."""
    from vilma_opt.run import refine_source
    from vilma_opt.testing.analytic import Motion

    dev = small_device(beams=1067)
    motion = Motion(
        knots=((0.0, 0.0), (0.3, 0.0), (0.8, 5.0), (6.0, 3.0), (6.5, 5.0), (11.0, 2.0)),
        mass_wobble=0.2,
    )
    corridor = Corridor(
        slope_rad=slope_rad, start_wall_y_m=-3.0, end_wall_y_m=16.0, half_width_m=1.5
    )
    ac = analytic_capture(motion, 11.0, device=dev, corridor=corridor, noise_m=0.002)
    run = refine_source(ac.capture, VilmaConfig(device=dev))
    res = refine_slope_heading(
        ac.capture,
        run.theta,
        dev,
        SlopeConfig(level_tilt_sigma_rad=tilt_sigma),
        start_upright=run.start_upright,
    )
    return ac, run, res


def test_ramp_pitch_from_vertical_faces_when_the_ceiling_may_tilt():
    """A ramp whose ceiling follows the floor: with the levels free to tilt, the vertical end
    walls give the slope (and theta stays as good as the 1-DoF model's); with the default
    (ceilings held level, the issue's premise) the parallel ceiling hides it."""
    ac, run, res = _ramp(0.02, 0.05)
    s = _inside(res, 0.3)
    pitch = res.state("pitch", s)
    assert (
        abs(np.mean(pitch) - (-0.02)) < 0.001 and np.std(pitch) < 0.001
    )  # floor frame rises: p = -slope
    truth = ac.truth()
    assert _theta_rms(res.theta, truth) < 1.5 * _theta_rms(run.theta, truth) + 2e-4
    _, _, held = _ramp(0.02, 1e-4)
    assert abs(np.mean(held.state("pitch", s))) < 0.002  # the documented limit of a level ceiling


def test_without_a_ceiling_the_floor_and_faces_carry_it():
    """Outdoors (no ceiling in range): the floor sets theta and the walls and sweeps the rest. The
    states of the flat analytic corridor stay near zero, and theta stays within 2x the 1-DoF
    model's error (the documented cost: one quadratic fit across the track per profile, which
    ignores cross curvature, is noisier than the 1-DoF model's two half-profile means)."""
    from vilma_opt.run import refine_source

    dev = small_device(beams=601)
    ac = analytic_capture(
        pushed_motion(), 7.0, device=dev, corridor=Corridor(ceiling_m=60.0), noise_m=0.002
    )
    run = refine_source(ac.capture, VilmaConfig(device=dev))
    res = refine_slope_heading(
        ac.capture, run.theta, dev, SlopeConfig(), start_upright=run.start_upright
    )
    assert res.status == "converged" and len(res.levels_m) == 0
    s = _inside(res, 0.3)
    assert (
        np.max(np.abs(res.state("pitch", s))) < 0.003
        and np.max(np.abs(res.state("roll", s))) < 0.002
    )
    assert np.max(np.abs(res.state("elevation", s))) < 0.003
    truth = ac.truth()
    assert _theta_rms(res.theta, truth) < 2.0 * _theta_rms(run.theta, truth)


# ----------------------------------------------------------------------------- integration

_TARGET_TILT_DEG = 0.1
_TARGET_DZ_M = 0.01
_TARGET_LATERAL_PER_10M = 0.02
DURATION_S = 16.0


def _sim_config(*extra: str) -> VilmaConfig:
    return load_config(
        None,
        [
            f"simulate.duration_s={DURATION_S}",
            "device.beams_per_profile=1067",
            "simulate.tls.stations=1",
            "simulate.tls.angular_step_deg=5.0",
            *extra,
        ],
    )


@functools.cache
def _case(kind: str):
    """(sim, cfg, 1-DoF run, slope-heading result) of a short car-park capture."""
    from vilma_opt.run import refine_source
    from vilma_opt.simulate import simulate

    extra = {
        "sloped": ("simulate.floor_relief_scale=1.0",),
        "flat": ("simulate.floor_relief_scale=0.0", "simulate.motion.heading_drift_m_per_10m=0.0"),
    }[kind]
    cfg = _sim_config(*extra)
    sim = simulate(cfg.simulate, cfg.device)
    run = refine_source(sim.capture, cfg)
    res = refine_slope_heading(
        sim.capture,
        run.theta,
        cfg.device,
        cfg.slope,
        refine_config=cfg.refine,
        start_upright=run.start_upright,
    )
    return sim, cfg, run, res


def _truth_along(sim, res, name: str, s: np.ndarray) -> np.ndarray:
    path = sim.motion.path
    s_true = sim.motion.rolling_radius_m * path.rolled_rad
    source = {
        "pitch": path.tilt_rad,
        "roll": path.roll_rad,
        "heading": path.heading_rad,
        "lateral": path.contact_xyz[:, 0],
        "elevation": path.contact_xyz[:, 2],
    }[name]
    return np.interp(s, s_true, source)


def _inside(res, margin: float = 0.5) -> np.ndarray:
    lo, hi = res.seen_range_m()
    return np.linspace(lo + margin, hi - margin, 300)


def _theta_rms(theta, truth) -> float:
    return float(np.sqrt(np.mean((theta.theta_rad - truth.interpolate(theta.t_s)) ** 2)))


def _max_change_10m(s: np.ndarray, e: np.ndarray) -> float:
    """The paper's lateral measure: the largest change of an error over 10 m travelled."""
    later = np.interp(s + 10.0, s, e, right=np.nan)
    return float(np.nanmax(np.abs(later - e)))


def test_sloped_floor_pitch_and_elevation_recovered():
    sim, _, _, res = _case("sloped")
    s = _inside(res)
    pitch = _truth_along(sim, res, "pitch", s)
    assert np.ptp(pitch) > 0.02  # the injected slope profile: about 2 deg of pitch variation
    err = res.state("pitch", s) - pitch
    assert np.sqrt(np.mean(err**2)) < 0.001 and np.max(np.abs(err)) < math.radians(_TARGET_TILT_DEG)
    elev = _truth_along(sim, res, "elevation", s)
    assert np.ptp(elev) > 0.03  # centimetres of relief along the path
    assert np.max(np.abs(res.state("elevation", s) - elev)) < _TARGET_DZ_M / 2
    roll_err = res.state("roll", s) - _truth_along(sim, res, "roll", s)
    assert np.max(np.abs(roll_err)) < math.radians(_TARGET_TILT_DEG)


def test_heading_drift_recovered_within_two_cm_per_ten_metres():
    sim, _, _, res = _case("sloped")
    s = _inside(res)
    lateral = _truth_along(sim, res, "lateral", s)
    assert _max_change_10m(s, lateral - lateral[0]) > 0.05  # the injected drift: > 5 cm in 10 m
    err = res.state("lateral", s) - lateral
    A = np.column_stack([s, np.ones_like(s)])  # a constant heading offset is a rigid rotation
    err -= A @ np.linalg.lstsq(A, err, rcond=None)[0]
    assert _max_change_10m(s, err) < _TARGET_LATERAL_PER_10M / 2
    head_err = res.state("heading", s) - _truth_along(sim, res, "heading", s)
    assert np.std(head_err) < 0.001


def test_sloped_theta_better_than_one_dof_and_uncertainty_honest():
    sim, _, run, res = _case("sloped")
    truth = sim.theta_floor_truth
    rms_1, rms_s = _theta_rms(run.theta, truth), _theta_rms(res.theta, truth)
    assert rms_s < 0.5 * rms_1 and rms_s < 0.0015
    s = _inside(res)
    err = np.abs(res.state("pitch", s) - _truth_along(sim, res, "pitch", s))
    sigma = res.state_sigma("pitch", s)
    assert (
        np.all(np.isfinite(sigma)) and np.percentile(err / sigma, 95) < 3.0
    )  # never overconfident
    assert np.median(sigma) < 0.003  # and informative
    # what each source contributed: the registration carries the heading, the ceiling the height
    assert res.contributions["registration"]["heading"] > 2.0
    assert res.contributions["ceiling"]["elevation"] > 2.0


def test_windows_join_like_one_solve():
    """A long path is solved in overlapping windows (bounded memory); on this capture split into
    three, the joined solution equals the one-window solution within a fraction of the targets."""
    sim, cfg, run, res = _case("sloped")
    windowed = refine_slope_heading(
        sim.capture,
        run.theta,
        cfg.device,
        cfg.slope.model_copy(update={"window_m": 5.0, "window_overlap_m": 2.0}),
        refine_config=cfg.refine,
        start_upright=run.start_upright,
    )
    assert windowed.counts["windows"] >= 2
    s = _inside(res)
    for name, bound in (
        ("pitch", 5e-4),
        ("roll", 2e-4),
        ("heading", 5e-4),
        ("lateral", 0.003),
        ("elevation", 0.002),
    ):
        d = windowed.state(name, s) - res.state(name, s)
        assert np.max(np.abs(d)) < bound, (name, np.max(np.abs(d)))
    assert _theta_rms(windowed.theta, sim.theta_floor_truth) < 1.2 * _theta_rms(
        res.theta, sim.theta_floor_truth
    )


def test_verticals_come_out_vertical():
    """Pillar and wall faces in the cloud: tilted by the slope in the 1-DoF cloud, vertical here."""
    from vilma_opt.compare.pillars import detect_vertical_features
    from vilma_opt.config import CompareConfig, ReconstructMode
    from vilma_opt.reconstruct import reconstruct as reconstruct_1dof

    sim, cfg, run, res = _case("sloped")
    sub = slice(None, None, 3)

    def tilts(points: np.ndarray) -> np.ndarray:
        feats = detect_vertical_features(points[np.abs(points[:, 0]) < 6.0], CompareConfig())
        t = np.array([f.tilt_deg for p in feats.pillars for f in p.faces])
        return t[np.isfinite(t)]

    slope_cloud = place(sim.capture, res, chunk_profiles=2048).points_xyz[sub]
    one_dof = reconstruct_1dof(
        sim.capture, run.theta, cfg.device, ReconstructMode.PER_POINT
    ).points_xyz[sub]
    t_slope, t_1dof = tilts(slope_cloud), tilts(one_dof)
    assert t_slope.size >= 4
    assert np.sqrt(np.mean(t_slope**2)) < _TARGET_TILT_DEG
    assert t_1dof.size == 0 or np.sqrt(np.mean(t_1dof**2)) > 2 * _TARGET_TILT_DEG


def _rigid_residuals(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-point distance to the truth after the best rigid fit (Kabsch; same beams, same
    order): what a registration to a reference leaves."""
    a, b = points - points.mean(0), truth - truth.mean(0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    R = (U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt).T
    return np.linalg.norm(a @ R.T - b, axis=1)


def test_flat_straight_capture_not_worse_than_one_dof():
    from vilma_opt.config import ReconstructMode
    from vilma_opt.reconstruct import reconstruct as reconstruct_1dof

    sim, cfg, run, res = _case("flat")
    truth = sim.theta_floor_truth
    assert _theta_rms(res.theta, truth) <= 1.1 * _theta_rms(run.theta, truth)
    s = _inside(res)
    for name, bound in (("pitch", 0.001), ("roll", 0.001), ("elevation", 0.002)):
        assert np.max(np.abs(res.state(name, s))) < bound, name
    lateral = res.state("lateral", s)
    assert np.max(np.abs(lateral - np.polyval(np.polyfit(s, lateral, 1), s))) < 0.005
    pick = np.random.default_rng(0).choice(sim.capture.n_valid, 50_000, replace=False)
    ref = sim.truth_cloud.points_xyz[pick]
    e_slope = _rigid_residuals(place(sim.capture, res, chunk_profiles=2048).points_xyz[pick], ref)
    e_1dof = _rigid_residuals(
        reconstruct_1dof(sim.capture, run.theta, cfg.device, ReconstructMode.PER_POINT).points_xyz[
            pick
        ],
        ref,
    )
    # the flat, straight world is the 1-DoF model's own: it is exact there up to its theta; the
    # slope model adds its heading noise, which must stay well below the 2 mm range noise
    assert np.median(e_slope) <= np.median(e_1dof) + 0.001
    assert np.percentile(e_slope, 95) <= np.percentile(e_1dof, 95) + 0.003


def test_capture_ending_a_few_profiles_into_a_turn():
    """A 10 s flat car-park capture whose last turn is cut 0.08 turn in: that partial sweep sees a
    sliver of the scene and is left out of the registration (its pairs once pulled the last
    profiles' theta 29 mrad off, where the 1-DoF model is 0.5 mrad off); the end stays as good
    as the 1-DoF model's."""
    from vilma_opt.run import refine_source
    from vilma_opt.simulate import simulate

    cfg = load_config(
        None,
        [
            "simulate.duration_s=10.0",
            "device.beams_per_profile=1067",
            "simulate.seed=0",
            "simulate.floor_relief_scale=0.0",
            "simulate.tls.stations=1",
            "simulate.tls.angular_step_deg=5.0",
        ],
    )
    sim = simulate(cfg.simulate, cfg.device)
    run = refine_source(sim.capture, cfg)
    res = refine_slope_heading(
        sim.capture,
        run.theta,
        cfg.device,
        cfg.slope,
        refine_config=cfg.refine,
        start_upright=run.start_upright,
    )
    assert res.counts["partial_sweeps_left_out"] == 1
    truth = sim.theta_floor_truth
    e_1 = np.abs(run.theta.theta_rad - truth.interpolate(run.theta.t_s))
    e_s = np.abs(res.theta.theta_rad - truth.interpolate(res.theta.t_s))
    assert e_s[-20:].max() <= e_1[-20:].max() + 0.002
    assert np.sqrt(np.mean(e_s**2)) <= 1.1 * np.sqrt(np.mean(e_1**2))


def test_report_is_json_ready():
    import json

    _, _, _, res = _case("flat")
    rep = res.report()
    text = json.dumps(rep)
    assert rep["model"] == "slope-heading" and "contributions_sigma_growth_without_source" in rep
    assert set(rep["states"]) == {"pitch", "roll", "heading", "lateral", "elevation"}
    assert "NaN" not in text


# ------------------------------------------------------------------------------- the wiring


def test_cli_refine_model_slope_heading(tmp_path):
    """``vilma-opt refine --model slope-heading``: the pipeline runs the model, writes its states
    and 6-DoF trajectory, and the cloud comes from it (a tilted analytic corridor)."""
    import json

    from typer.testing import CliRunner

    from vilma_opt.cli.main import app
    from vilma_opt.io import read_cloud, read_theta, read_trajectory, write_capture

    dev = small_device(beams=601)
    corridor = Corridor(slope_rad=0.02, start_wall_y_m=-3.0, end_wall_y_m=12.0, half_width_m=1.5)
    ac = analytic_capture(pushed_motion(), 7.0, device=dev, corridor=corridor, noise_m=0.002)
    path = tmp_path / "capture.npz"
    write_capture(path, ac.capture)
    sets = [
        "--set",
        f"device.upright_down_channel_distance_m={dev.upright_down_channel_distance_m}",
        "--set",
        "device.beams_per_profile=601",
        "--set",
        "slope.level_tilt_sigma_rad=0.05",
        "--set",
        "filter.enabled=false",
    ]
    out = tmp_path / "out"
    result = CliRunner().invoke(
        app, ["refine", str(path), "--out", str(out), "--model", "slope-heading", *sets]
    )
    assert result.exit_code == 0, result.output
    assert "without registration" in result.output  # the summary says what each source brought
    assert {
        "theta.csv",
        "trajectory.tum",
        "slope_states.csv",
        "slope.png",
        "cloud.laz",
        "report.json",
    } <= {p.name for p in out.iterdir()}
    report = json.loads((out / "report.json").read_text())
    assert (
        report["slope_heading"]["model"] == "slope-heading"
        and report["slope_heading"]["status"] == "converged"
    )
    assert "slope" in report["seconds"]
    states = np.genfromtxt(out / "slope_states.csv", delimiter=",", names=True)
    lo, hi = ac.motion.theta(np.array([0.5, 6.5])) * dev.rolling_radius_m
    inside = (states["s"] > lo) & (states["s"] < hi)
    assert (
        abs(np.mean(states["pitch"][inside]) + 0.02) < 0.002
    )  # the corridor's slope, from its end walls
    theta = read_theta(out / "theta.csv")
    assert np.sqrt(np.mean((theta.theta_rad - ac.truth_at(theta.t_s)) ** 2)) < 2e-3
    traj = read_trajectory(out / "trajectory.tum")
    assert len(traj) == len(theta)
    # the poses carry the pitch: the sensor's height follows the slope along y
    assert np.polyfit(traj.positions_xyz[:, 1], traj.positions_xyz[:, 2], 1)[0] == pytest.approx(
        0.02, abs=0.003
    )
    cloud = read_cloud(out / "cloud.ply")
    assert len(cloud) > 1000
    # slope_states.csv + theta.csv place the points again (reconstruct --states): the refine's
    # own cloud, point for point, to the CSVs' 9 significant digits
    rec = tmp_path / "rec"
    result = CliRunner().invoke(
        app,
        [
            "reconstruct",
            str(path),
            "--theta",
            str(out / "theta.csv"),
            "--states",
            str(out / "slope_states.csv"),
            "--out",
            str(rec),
            *sets,
        ],
    )
    assert result.exit_code == 0, result.output
    again = read_cloud(rec / "cloud.ply")
    assert len(again) == len(cloud)
    np.testing.assert_allclose(again.points_xyz, cloud.points_xyz, atol=2e-5)
    np.testing.assert_allclose(
        read_trajectory(rec / "trajectory.tum").positions_xyz, traj.positions_xyz, atol=2e-5
    )
    bad = CliRunner().invoke(
        app, ["refine", str(path), "--out", str(tmp_path / "x"), "--model", "helical", *sets]
    )
    assert bad.exit_code == 2 and "refine.model" in bad.output
    backward = CliRunner().invoke(
        app,
        [
            "refine",
            str(path),
            "--out",
            str(tmp_path / "y"),
            "--model",
            "slope-heading",
            "--set",
            "input.rolling_direction='backward'",
            *sets,
        ],
    )
    assert (
        backward.exit_code == 2
        and "forward" in backward.output
        and not (tmp_path / "y" / "report.json").exists()
    )


@pytest.mark.parametrize(
    "damage", ["truncated", "nan", "other capture", "not uniform", "no header"]
)
def test_reconstruct_with_bad_states_is_one_line(tmp_path, damage):
    """A damaged or foreign slope_states.csv: one error line naming the file, nothing published."""
    from typer.testing import CliRunner

    from vilma_opt.cli.main import app
    from vilma_opt.io import write_capture, write_theta

    ac, dev = _corridor()
    cap = tmp_path / "capture.npz"
    write_capture(cap, ac.capture)
    truth = ac.truth()
    write_theta(tmp_path / "theta.csv", truth)
    grid = SlowStates.zeros(-2, 10, 0.25, 0.0)
    lines = ["s,pitch,roll,heading,lateral,elevation"] + [
        f"{k:.6f},0,0,0,0,0" for k in grid.knots_m
    ]
    if damage == "truncated":
        lines = lines[:2] + ["0.5,0,0"]
    elif damage == "nan":
        lines[5] = lines[5].replace(",0,0,0,0,0", ",nan,0,0,0,0")
    elif damage == "other capture":
        lines = lines[:1] + [f"{100 + k:.6f},0,0,0,0,0" for k in grid.knots_m]
    elif damage == "not uniform":
        lines[5] = "0.123,0,0,0,0,0"
    elif damage == "no header":
        lines = lines[1:]
    states = tmp_path / "slope_states.csv"
    states.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    result = CliRunner().invoke(
        app,
        [
            "reconstruct",
            str(cap),
            "--theta",
            str(tmp_path / "theta.csv"),
            "--states",
            str(states),
            "--out",
            str(out),
            "--set",
            "device.beams_per_profile=601",
            "--set",
            f"device.upright_down_channel_distance_m={dev.upright_down_channel_distance_m}",
        ],
    )
    assert result.exit_code == 2, result.output
    errors = [ln for ln in result.output.splitlines() if ln.startswith("vilma-opt: error:")]
    assert len(errors) == 1 and "slope_states.csv" in errors[0], result.output
    assert not out.exists() or not any(out.iterdir())


def test_streamed_slope_heading_equals_the_in_memory_pipeline(tmp_path, monkeypatch):
    """refine_file (native capture read chunk by chunk, cloud streamed in 50-profile chunks,
    both filters) gives run_refine's in-memory slope-heading theta and cloud."""
    from vilma_opt.io import read_cloud, read_theta, write_capture
    from vilma_opt.run import cloud as pipeline_cloud
    from vilma_opt.run import refine_file, run_refine
    from vilma_opt.slope import SlopeHeadingResult

    dev = small_device(beams=601)
    corridor = Corridor(slope_rad=0.02, start_wall_y_m=-3.0, end_wall_y_m=12.0, half_width_m=1.5)
    ac = analytic_capture(pushed_motion(), 7.0, device=dev, corridor=corridor, noise_m=0.002)
    cfg = load_config(
        None,
        [
            f"device.upright_down_channel_distance_m={dev.upright_down_channel_distance_m}",
            "device.beams_per_profile=601",
            "slope.level_tilt_sigma_rad=0.05",
            "refine.model='slope-heading'",
            "output.cloud_formats=['ply']",
        ],
    )
    ref = run_refine(ac.capture, cfg)
    assert isinstance(ref.placement, SlopeHeadingResult)
    path = tmp_path / "capture.npz"
    write_capture(path, ac.capture)
    monkeypatch.setattr(pipeline_cloud, "CHUNK_PROFILES", 50)
    report = refine_file(path, tmp_path / "out", cfg)
    np.testing.assert_allclose(
        read_theta(tmp_path / "out" / "theta.csv").theta_rad, ref.theta.theta_rad, atol=2e-9
    )
    streamed = read_cloud(tmp_path / "out" / "cloud.ply")
    order_s = np.lexsort((streamed.beam_index, streamed.profile_index))
    order_m = np.lexsort((ref.cloud.beam_index, ref.cloud.profile_index))
    assert len(streamed) == len(ref.cloud) == report["cloud"]["points"]
    np.testing.assert_allclose(
        streamed.points_xyz[order_s], ref.cloud.points_xyz[order_m], atol=1e-6
    )


def test_demo_points_to_the_slope_heading_model(tmp_path):
    """``vilma-opt demo`` (the README's first command, here short) publishes its capture and
    refine, and the command it prints for the slope-heading model runs on that capture and beats
    the 1-DoF refine on the sloped car park."""
    import shlex

    from typer.testing import CliRunner

    from vilma_opt.cli.main import app
    from vilma_opt.io import read_theta

    out = tmp_path / "demo"
    result = CliRunner().invoke(
        app,
        ["demo", "--out", str(out), "--duration", "8", "--beams", "267"],
        env={"COLUMNS": "400"},
    )  # one line per table row
    assert result.exit_code == 0, result.output
    line = next(ln for ln in result.output.splitlines() if "beyond the paper" in ln)
    command = shlex.split(line[line.index("vilma-opt refine") :].strip(" │|"))
    again = CliRunner().invoke(app, command[1:])
    assert again.exit_code == 0, again.output
    truth = read_theta(out / "truth_theta_floor.csv")

    def rms(path):
        theta = read_theta(path)
        return float(np.sqrt(np.mean((theta.theta_rad - truth.interpolate(theta.t_s)) ** 2)))

    assert (out / "slope" / "slope_states.csv").exists()
    assert rms(out / "slope" / "theta.csv") < 0.5 * rms(out / "refine" / "theta.csv")
