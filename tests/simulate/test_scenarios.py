"""Random scenarios: reproducible per seed, every drawn value in its range, valid motion."""

from __future__ import annotations

import collections
import functools
import math

import numpy as np
import pytest

from vilma_opt.config import load_config
from vilma_opt.simulate import simulate
from vilma_opt.simulate.motion import simulate_motion
from vilma_opt.simulate.scenarios import SCENES, check_motion, random_scenario
from vilma_opt.simulate.scene import load_floor


@functools.cache
def scenario(seed: int, floor: str = "any"):
    return random_scenario(seed, floor=floor)


def test_reproducible_per_seed():
    for seed in (0, 5, 17):
        a, b = random_scenario(seed), scenario(seed)
        assert a == b and a.overrides == b.overrides and a.label == b.label
        assert hash(a) == hash(b)
    assert scenario(1).overrides != scenario(2).overrides


def test_drawn_parameters_lie_in_their_ranges():
    """Over 100 seeds every drawn value lies in its stated range, the overrides load and carry
    them, and the draws spread over those ranges (scenes, floors, start phases, stops)."""
    seen: collections.Counter = collections.Counter()
    beams = []
    for seed in range(100):
        s = scenario(seed)
        p, cfg = s.params, load_config(None, s.overrides)
        sim, mo, se = cfg.simulate, cfg.simulate.motion, cfg.simulate.sensor
        assert sim.seed == seed and s.label.startswith(p["scene"])
        assert sim.scene == p["scene"] and p["scene"] in SCENES
        if p["floor"] == "flat":
            assert sim.floor_relief_scale == 0.0
        else:
            assert p["floor"] == "sloped" and 0.5 <= sim.floor_relief_scale <= 1.5
        assert 20.0 <= sim.duration_s <= 40.0
        n_beams = cfg.device.beams_per_profile
        assert 500 <= n_beams <= 8534
        assert n_beams * math.ceil(sim.duration_s * cfg.device.profile_rate_hz) <= 8e6
        assert 0.001 <= se.range_noise_m <= 0.005
        assert 0.0 <= se.short_return_probability <= 0.01
        assert 0.0 <= se.long_return_probability <= 0.003
        assert 0.0 <= se.dropout_burst_probability <= 0.05
        assert 0.0 <= se.rim_return_probability <= 0.1
        assert 0.0 <= mo.start_theta_deg < 360.0
        assert 0.0 <= mo.imbalance_mass_kg <= 1.0 and 0.0 <= mo.imbalance_angle_deg < 360.0
        assert 0.005 <= mo.rolling_resistance <= 0.03
        assert 1 <= len(mo.push_times_s) <= 6 and len(mo.push_impulses_N_s) == len(mo.push_times_s)
        assert 0.2 <= mo.push_duration_s <= 0.8 and mo.push_times_s[-1] < sim.duration_s
        assert 0.0 <= mo.heading_drift_m_per_10m <= 0.15
        assert len(mo.brake_times_s) <= 2
        lengths = np.broadcast_to(mo.brake_durations_s, len(mo.brake_times_s))
        for t0, length in zip(mo.brake_times_s, lengths):
            assert 0.5 <= length <= 3.0 and t0 + length < sim.duration_s
            for tp in mo.push_times_s:  # a brake never swallows a push
                assert t0 + length <= tp or t0 >= tp + mo.push_duration_s
        assert sim.tls.stations == 1 and sim.tls.angular_step_deg == 5.0
        seen[p["scene"]] += 1
        seen[p["floor"]] += 1
        seen["at zero"] += mo.start_theta_deg == 0.0
        seen["braked"] += bool(mo.brake_times_s)
        seen["out of view"] += sum(b["placed"] == "floor-out-of-view" for b in p["brakes"])
        seen[f"{len(mo.push_times_s)} pushes"] += 1
        beams.append(n_beams)
    assert all(seen[name] >= 10 for name in SCENES)
    assert 30 <= seen["flat"] <= 70 and 20 <= seen["at zero"] <= 47
    assert 25 <= seen["braked"] <= 55 and seen["out of view"] >= 5
    assert seen["1 pushes"] > 0 and seen["6 pushes"] > 0
    assert min(beams) < 700 and max(beams) > 3000


def test_motion_is_valid_for_the_simulation():
    """For 20 seeds the exact motion simulate() runs stays on the scene's floor, turns at least
    1.5 times at a mean rolling speed of 0.3..4 rad/s; brakes placed for it rest the wheel with
    theta_floor within 0.1 rad of pi/2 (mod pi): the floor out of view."""
    rests = 0
    for seed in range(20):
        cfg = scenario(seed).config()
        floor, extent = load_floor(cfg.simulate.scene, relief_scale=cfg.simulate.floor_relief_scale)
        m = simulate_motion(
            floor,
            cfg.device,
            cfg.simulate.motion,
            duration_s=cfg.simulate.duration_s,
            rng=np.random.default_rng([cfg.simulate.seed, 0]),
        )
        check = check_motion(m, extent, margin_m=0.0)
        assert check.on_floor and check.turns >= 1.5, (seed, check)
        assert 0.3 <= check.mean_speed_rad_s <= 4.0, (seed, check)
        for brake in scenario(seed).params["brakes"]:
            held = m.state(np.array([brake["time_s"] + 0.999 * brake["duration_s"]]))
            assert held.rate_rad_s[0] == 0.0
            if brake["placed"] == "floor-out-of-view":
                off = (held.theta_floor_rad[0] % math.pi) - math.pi / 2
                assert abs(off) < 0.1
                rests += 1
    assert rests >= 1


def test_floor_switch():
    """floor="flat" gives relief 0, "sloped" 0.5..1.5; for one seed the switch changes the floor
    only (scene, duration, resolution and sensor stay)."""
    for seed in range(12):
        flat, sloped = scenario(seed, "flat"), scenario(seed, "sloped")
        assert flat.params["floor"] == "flat" and flat.params["floor_relief_scale"] == 0.0
        assert sloped.params["floor"] == "sloped"
        assert 0.5 <= sloped.params["floor_relief_scale"] <= 1.5
        for key in ("scene", "duration_s", "beams_per_profile", "range_noise_m", "start_theta_deg"):
            assert flat.params[key] == sloped.params[key]
    with pytest.raises(ValueError, match="floor must be one of"):
        random_scenario(0, floor="bumpy")


def test_a_scenario_simulates():
    """The overrides drive simulate() as they are (here with few beams to keep it quick)."""
    s = scenario(3)
    cfg = load_config(None, [*s.overrides, "device.beams_per_profile=40"])
    sim = simulate(cfg.simulate, cfg.device)
    assert sim.scene.name == s.params["scene"]
    theta = sim.theta_floor_truth.theta_rad
    turns = (theta[-1] - theta[0]) / (2 * math.pi)
    assert turns == pytest.approx(s.params["planned_turns"], abs=0.01)
