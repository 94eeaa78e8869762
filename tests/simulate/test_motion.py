"""The wheel's motion: Eq. 5 on a flat floor, rolling without slip on slopes, and the dynamics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vilma_opt.simulate.motion import brake_time_for_phase
from vilma_opt.simulate.scene import AnalyticFloor, HeightField, load_scene
from vilma_opt.testing.simulated import STRAIGHT, config, flat_floor, motion_on


def test_flat_floor_follows_eq5():
    """Sensor position is the contracted cycloid of Eq. 5 to 1e-9 m; R_world_sensor = Rx(-theta)."""
    m, cfg = motion_on(flat_floor(), *STRAIGHT, duration_s=8.0)
    r0, r1 = cfg.device.rolling_radius_m, cfg.device.ptf_floor_distance_m
    s = m.state(np.linspace(0, 8, 4001))
    th = s.theta_world_rad
    np.testing.assert_allclose(s.sensor_xyz[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(s.sensor_xyz[:, 1], r0 * th + (r0 - r1) * np.sin(th), atol=1e-9)
    np.testing.assert_allclose(s.sensor_xyz[:, 2], r0 + (r0 - r1) * np.cos(th), atol=1e-9)
    q = s.quat_xyzw()
    expected = np.column_stack(
        [np.sin(-th / 2), np.zeros_like(th), np.zeros_like(th), np.cos(-th / 2)]
    )
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", q, expected)), 1.0, atol=1e-12)
    assert th[-1] > 4 * math.pi  # it did roll a few turns


def test_one_turn_advances_two_pi_r0():
    """Rolling one full turn moves the axis by 2*pi*R0 = distance_per_turn_m (1e-9 m)."""
    m, cfg = motion_on(flat_floor(), *STRAIGHT, duration_s=6.0)
    t = np.linspace(0, 6, 60001)
    s = m.state(t)
    th = s.theta_world_rad
    start = th[np.searchsorted(t, 1.5)]
    t_turn = np.interp([start, start + 2 * math.pi], th, t)
    y = m.state(t_turn).centre_xyz[:, 1]
    assert y[1] - y[0] == pytest.approx(2 * math.pi * cfg.device.rolling_radius_m, abs=1e-6)
    assert y[1] - y[0] == pytest.approx(cfg.device.distance_per_turn_m, abs=1e-6)


def test_heading_drift_rolls_the_same_arc_per_turn():
    """With drift the path curves, but the contact still covers R0 per radian (relative 1e-5)."""
    m, cfg = motion_on(flat_floor(), "simulate.motion.heading_drift_m_per_10m=0.3", duration_s=10.0)
    s = m.state(np.linspace(0, 10, 20001))
    arc = np.sum(np.linalg.norm(np.diff(s.contact_xyz, axis=0), axis=1))
    turned = s.theta_floor_rad[-1] - s.theta_floor_rad[0]
    assert arc == pytest.approx(cfg.device.rolling_radius_m * turned, rel=1e-5)
    assert np.ptp(s.centre_xyz[:, 0]) > 0.05  # it did leave the straight line


def test_heading_drift_matches_the_paper_measure():
    """Lateral offset per 10 m over the first 30 m equals heading_drift_m_per_10m (2 %)."""
    for drift in (0.1, 0.25):
        m, _ = motion_on(
            flat_floor(), f"simulate.motion.heading_drift_m_per_10m={drift}", duration_s=1.0
        )
        u, x = m.path.u_m, m.path.contact_xyz[:, 0]
        sel = u <= 30.0
        measure = np.max(np.abs(x[sel]) * 10.0 / np.maximum(u[sel], 10.0))
        assert measure == pytest.approx(drift, rel=0.02)
        assert np.max(np.abs(x[u <= 10.0])) <= drift * 1.02
    m, _ = motion_on(flat_floor(), *STRAIGHT, duration_s=1.0)
    assert np.all(m.path.contact_xyz[:, 0] == 0.0)


def _sloped_scene(tmp_path):
    path = tmp_path / "slope.toml"
    path.write_text(
        "[floor]\nx_m = [-4.0, 4.0]\ny_m = [-2.0, 30.0]\ncell_m = 0.1\ngrade = [0.01, -0.02]\n"
        "[[floor.drains]]\nxy_m = [0.5, 6.0]\ndepth_m = 0.08\nradius_m = 4.0\n"
    )
    return load_scene(path)


def test_sloped_floor_wheel_stays_in_contact(tmp_path):
    """On a sloped, drained floor the axis stays R0 from the floor surface.

    Against the analytic surface: 1e-5 m (dense sampling around the contact). Against the
    triangulated mesh (0.1 m cells): 3e-4 m, its chord error.
    """
    scene = _sloped_scene(tmp_path)
    m, cfg = motion_on(
        scene.floor, "simulate.motion.push_times_s=[0.2]", "simulate.motion.push_impulses_N_s=[25]"
    )
    r0 = cfg.device.rolling_radius_m
    s = m.state(np.linspace(0.0, 10.0, 400))
    assert s.rolled_rad[-1] * r0 > 8.0  # it crossed the drain
    d_mesh = scene.distance_to_surface_m(s.centre_xyz)
    np.testing.assert_allclose(d_mesh, r0, atol=3e-4)
    g = np.linspace(-0.1, 0.1, 101)
    gx, gy = np.meshgrid(g, g)
    for c, p in zip(s.centre_xyz[::40], s.contact_xyz[::40]):
        x, y = p[0] + gx.ravel(), p[1] + gy.ravel()
        surface = np.column_stack([x, y, scene.floor.height_m(x, y)])
        assert np.min(np.linalg.norm(surface - c, axis=1)) == pytest.approx(r0, abs=1e-5)


def test_sloped_floor_rolls_without_slip_relative_to_the_floor(tmp_path):
    """Contact arc length = R0 * delta(theta_world - tilt) (relative 1e-5), not R0 * delta(theta_world)."""
    scene = _sloped_scene(tmp_path)
    m, cfg = motion_on(
        scene.floor, "simulate.motion.push_times_s=[0.2]", "simulate.motion.push_impulses_N_s=[25]"
    )
    r0 = cfg.device.rolling_radius_m
    s = m.state(np.linspace(0.0, 10.0, 40001))
    arc = np.sum(np.linalg.norm(np.diff(s.contact_xyz, axis=0), axis=1))
    floor_turn = s.theta_floor_rad[-1] - s.theta_floor_rad[0]
    assert arc == pytest.approx(r0 * floor_turn, rel=1e-5)
    np.testing.assert_allclose(s.theta_world_rad - s.theta_floor_rad, s.tilt_rad, atol=1e-12)
    # Over the drain the two differ by the change of tilt: centimetres of rolled distance.
    assert np.max(np.abs(s.tilt_rad - s.tilt_rad[0])) * r0 > 0.005


def test_uphill_tilt_sign_and_pose():
    """On a constant uphill grade the floor normal leans back: tilt = -atan(grade)."""
    grade = 0.05
    m, _ = motion_on(AnalyticFloor(HeightField(grade=(0.0, grade))), *STRAIGHT, duration_s=3.0)
    s = m.state(np.linspace(0, 3, 100))
    np.testing.assert_allclose(s.tilt_rad, -math.atan(grade), atol=1e-12)
    # The sensor zenith from the quaternion is (0, sin theta_world, cos theta_world).
    from scipy.spatial.transform import Rotation

    z = Rotation.from_quat(s.quat_xyzw()).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(z[:, 1], np.sin(s.theta_world_rad), atol=1e-12)
    np.testing.assert_allclose(z[:, 2], np.cos(s.theta_world_rad), atol=1e-12)


def _coast(imbalance_kg: float):
    m, _cfg = motion_on(
        flat_floor(),
        *STRAIGHT,
        "simulate.motion.push_times_s=[0.2]",
        "simulate.motion.push_impulses_N_s=[25]",
        f"simulate.motion.imbalance_mass_kg={imbalance_kg}",
        duration_s=7.0,
    )
    t = np.linspace(2.0, 6.0, 4001)
    s = m.state(t)
    w, q = s.rate_rad_s, s.theta_floor_rad
    trend = np.polyval(np.polyfit(t, w, 2), t)
    basis = np.column_stack([np.cos(q), np.sin(q), np.cos(2 * q), np.sin(2 * q)])
    coef = np.linalg.lstsq(basis, w - trend, rcond=None)[0]
    return math.hypot(coef[0], coef[1]), math.hypot(coef[2], coef[3])


def test_off_centre_mass_modulates_rate_once_per_turn():
    """Fig. 6: an off-centre mass speeds up and slows the wheel once per turn (first harmonic
    above 0.03 rad/s and 3x the second); a balanced wheel shows none (below 1e-3 rad/s)."""
    first, second = _coast(0.4)
    assert first > 0.03 and first > 3 * second
    first0, _ = _coast(0.0)
    assert first0 < 1e-3


def test_push_raises_speed_by_impulse_over_effective_mass():
    """A push of impulse J raises the axle speed by about J / (I_total / R0^2) (15 %)."""
    cfg = config()
    mo = cfg.simulate.motion
    m, _ = motion_on(flat_floor(), duration_s=8.0)
    r0 = cfg.device.rolling_radius_m
    t_push = mo.push_times_s[1]
    before, after = (
        m.state(np.array([t_push - 0.01, t_push + mo.push_duration_s + 0.01])).rate_rad_s * r0
    )
    j_total = (mo.wheel_mass_kg + mo.imbalance_mass_kg) * r0**2 * (1 + mo.inertia_ratio)
    expected = mo.push_impulses_N_s[1] / (j_total / r0**2)
    assert after - before == pytest.approx(expected, rel=0.15)
    assert after > before + 0.2


def test_stop_keeps_theta_constant_and_never_decreasing():
    """Without further pushes rolling resistance stops the wheel: theta then stays exactly
    constant, and theta never decreases (1e-12 rad), also with the off-centre mass."""
    m, _ = motion_on(
        flat_floor(),
        "simulate.motion.push_times_s=[0.2]",
        "simulate.motion.push_impulses_N_s=[10]",
        duration_s=15.0,
    )
    t = np.linspace(0, 15, 30001)
    s = m.state(t)
    th = s.theta_world_rad
    assert np.all(np.diff(th) >= -1e-12)
    stopped = np.flatnonzero(s.rate_rad_s == 0.0)
    t_stop = t[stopped[stopped > 100][0]]
    assert 2.0 < t_stop < 14.0
    after = t >= t_stop
    assert np.all(th[after] == th[after][0])
    assert np.all(s.rate_rad_s[after] == 0.0)


def test_rest_before_first_push_and_start_phase():
    """The wheel rests at its start phase until the first push."""
    m, cfg = motion_on(
        flat_floor(), *STRAIGHT, "simulate.motion.start_theta_deg=123", duration_s=2.0
    )
    s = m.state(np.array([0.0, 0.49]))
    np.testing.assert_allclose(s.theta_floor_rad, math.radians(123), atol=1e-15)
    r0 = cfg.device.rolling_radius_m
    assert s.contact_xyz[0, 1] == pytest.approx(r0 * math.radians(123), abs=1e-9)


def test_slip_events_break_the_no_slip_tie():
    """A skid moves the wheel with theta held; a spin turns theta with the wheel held."""
    m, cfg = motion_on(
        flat_floor(),
        *STRAIGHT,
        "simulate.motion.slips=[{start_s=2.0, duration_s=0.5, kind='skid'}, {start_s=4.0, duration_s=0.5, kind='spin'}]",
        duration_s=6.0,
    )
    r0 = cfg.device.rolling_radius_m
    skid = m.state(np.linspace(2.01, 2.49, 50))
    assert np.ptp(skid.theta_world_rad) == 0.0 and np.ptp(skid.centre_xyz[:, 1]) > 0.2
    spin = m.state(np.linspace(4.01, 4.49, 50))
    assert np.ptp(spin.centre_xyz[:, 1]) == 0.0 and np.ptp(spin.theta_world_rad) > 1.0
    # The no-slip identity y = R0 theta (flat floor) is off by what each slip broke.
    a, b, c = m.state(np.array([2.0, 2.5, 4.0])), m.state(np.array([4.5])), m.state(np.array([6.0]))
    skid_m = a.centre_xyz[1, 1] - a.centre_xyz[0, 1]
    spin_rad = b.theta_world_rad[0] - a.theta_world_rad[2]
    offset = c.centre_xyz[0, 1] - r0 * c.theta_world_rad[0]
    assert offset == pytest.approx(skid_m - r0 * spin_rad, abs=1e-9)


def test_brake_stops_holds_and_the_next_push_restarts():
    """A brake at 3 s stops the rolling wheel within 0.3 s and holds theta (1e-9 rad) until it
    ends; the wheel then rests until the next push (6.5 s) and rolls on; before the brake the
    motion is the unbraked one."""
    common = (*STRAIGHT, "simulate.motion.imbalance_mass_kg=0")
    free, _ = motion_on(flat_floor(), *common, duration_s=9.0)
    m, _ = motion_on(
        flat_floor(),
        *common,
        "simulate.motion.brake_times_s=[3.0]",
        "simulate.motion.brake_durations_s=[2.0]",
        duration_s=9.0,
    )
    t = np.linspace(0.0, 9.0, 9001)
    s, f = m.state(t), free.state(t)
    before = t < 3.0
    np.testing.assert_allclose(s.theta_floor_rad[before], f.theta_floor_rad[before], atol=1e-9)
    assert f.rate_rad_s[np.searchsorted(t, 3.0)] > 2.0  # it was rolling fast
    t_stop = t[np.flatnonzero((t >= 3.0) & (s.rate_rad_s == 0.0))[0]]
    assert t_stop < 3.3
    held = (t >= t_stop) & (t < 6.5)
    assert np.ptp(s.theta_floor_rad[held]) < 1e-9 and np.all(s.rate_rad_s[held] == 0.0)
    assert np.all(s.rate_rad_s[(t > 6.7) & (t < 7.5)] > 0.3)  # the push at 6.5 s
    assert s.theta_floor_rad[-1] > s.theta_floor_rad[held][0] + 1.0


def test_gravity_restarts_the_wheel_when_the_brake_lets_go():
    """Braked where the off-centre mass pulls forward harder than the rolling resistance holds,
    the wheel rolls off as soon as the brake ends, without a push."""
    over = (
        *STRAIGHT,
        "simulate.motion.imbalance_mass_kg=1.0",
        "simulate.motion.imbalance_angle_deg=40",
        "simulate.motion.push_times_s=[0.5, 9.0]",
        "simulate.motion.push_impulses_N_s=[25]",
    )
    cfg = config(*over)
    phase = math.pi / 2 - math.radians(40.0)  # the mass level with the axis, ahead of it
    t_b = brake_time_for_phase(
        flat_floor(),
        cfg.device,
        cfg.simulate.motion,
        phase_rad=phase,
        duration_s=9.0,
        brake_duration_s=1.0,
        earliest_s=1.0,
    )
    assert t_b is not None
    m, _ = motion_on(flat_floor(), *over, f"simulate.motion.brake_times_s=[{t_b}]", duration_s=9.0)
    s = m.state(np.array([t_b + 0.5, t_b + 0.99, t_b + 1.3]))
    assert s.rate_rad_s[0] == 0.0 and s.rate_rad_s[1] == 0.0
    assert s.theta_floor_rad[2] > s.theta_floor_rad[1] + 0.01  # rolled off before the push
    # Held by the brake's static limit: one rest over the window (no stop/start chatter).
    held = [g for g in m.segments if g.t0_s < t_b + 0.99 and g.t1_s > t_b + 0.3]
    assert len(held) == 1 and held[0].solution is None


def test_brake_time_for_phase_rests_the_wheel_with_the_floor_out_of_view():
    """Brake time from the unbraked run: the wheel rests with theta_floor within 0.1 rad of pi/2
    (mod pi) on the sloped car park; while it rests neither of the paper's channels sees the
    floor within no_floor_distance_m (the scan plane lies parallel to it)."""
    from vilma_opt.simulate import simulate
    from vilma_opt.testing.simulated import CLEAN, SMALL_TLS, carpark

    cfg = config()
    scene = carpark()
    hold = 1.5
    t_b = brake_time_for_phase(
        scene.floor,
        cfg.device,
        cfg.simulate.motion,
        phase_rad=math.pi / 2,
        modulo_rad=math.pi,
        duration_s=6.0,
        seed=0,
        brake_duration_s=hold,
        earliest_s=2.2,
    )
    assert t_b is not None and 2.2 <= t_b <= 6.0 - hold
    sim_cfg = config(
        *CLEAN,
        *SMALL_TLS,
        "simulate.duration_s=6.0",
        "device.beams_per_profile=400",
        f"simulate.motion.brake_times_s=[{t_b}]",
        f"simulate.motion.brake_durations_s=[{hold}]",
    )
    sim = simulate(sim_cfg.simulate, sim_cfg.device, scene=scene)
    zen = sim.theta_floor_truth.t_s
    resting = (zen > t_b + 0.3) & (zen < t_b + hold)
    theta = sim.theta_floor_truth.theta_rad[resting]
    assert resting.sum() > 100 and np.ptp(theta) < 1e-9
    off = (theta[0] - math.pi / 2 + math.pi / 2) % math.pi - math.pi / 2
    assert abs(off) < 0.1
    cap, dev = sim.capture, cfg.device
    a = np.abs(cap.angle_rad[0])
    up = a <= math.radians(dev.up_channel_width_deg / 2)
    down = a >= math.radians(dev.field_of_view_deg / 2 - dev.down_channel_width_deg)
    r = np.where(cap.valid, cap.range_m, np.inf)
    limit = 1.0  # the paper's no-floor distance (estimate.no_floor_distance_m's default)
    assert np.all(r[resting][:, up].min(axis=1) > limit)
    assert np.all(r[resting][:, down].min(axis=1) > limit)
    upright = zen < 0.5  # before the first push the wheel stands upright: the floor in view
    assert np.all(r[upright][:, down].min(axis=1) < limit)


def test_brake_settings_are_validated():
    from vilma_opt.errors import ConfigError

    with pytest.raises(ConfigError, match="brake_times_s must be >= 0 and increasing"):
        config("simulate.motion.brake_times_s=[5.0, 2.0]")
    with pytest.raises(ConfigError, match="brake_durations_s has 2 values for 3 brakes"):
        config(
            "simulate.motion.brake_times_s=[1, 2, 3]", "simulate.motion.brake_durations_s=[1, 2]"
        )
    with pytest.raises(ConfigError, match="brake durations"):
        config("simulate.motion.brake_times_s=[1]", "simulate.motion.brake_durations_s=[0]")
    with pytest.raises(ConfigError, match="brake_force_N"):
        config("simulate.motion.brake_force_N=-1")
    ok = config("simulate.motion.brake_times_s=[1, 2]", "simulate.motion.brake_durations_s=[0.5]")
    assert ok.simulate.motion.brake_times_s == (1.0, 2.0)
