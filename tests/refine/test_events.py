"""Pushes and brakes found in the refined theta (refine.png's markers, report.json's
push_times_s / brake_times_s) against the simulator's own: its pushes are force pulses at
``simulate.motion.push_times_s``, its brakes at ``brake_times_s``."""

from __future__ import annotations

import numpy as np
import pytest

from vilma_opt.config import load_config
from vilma_opt.refine.events import speed_events
from vilma_opt.run import refine_source
from vilma_opt.simulate import simulate
from vilma_opt.testing.analytic import Motion

TOLERANCE_S = 0.3


def _sim(*sets: str, duration_s: float, relief: float = 0.0):
    cfg = load_config(
        None,
        [
            "simulate.scene='carpark'",
            f"simulate.floor_relief_scale={relief}",
            "simulate.tls.stations=1",
            "simulate.tls.angular_step_deg=5.0",
            f"simulate.duration_s={duration_s}",
            "device.beams_per_profile=800",
            *sets,
        ],
    )
    return cfg, simulate(cfg.simulate, cfg.device)


def _matches(found: np.ndarray, truth: list[float]) -> None:
    """Each true event found within TOLERANCE_S, and nothing else found."""
    found = np.asarray(found)
    assert found.size == len(truth), f"found {found.tolist()}, simulated {truth}"
    assert np.all(np.abs(found - np.asarray(truth)) <= TOLERANCE_S), (found.tolist(), truth)


def test_the_simulated_pushes_are_found_in_the_true_theta():
    """The detector itself, on the simulator's exact theta: the off-centre mass speeds the wheel
    up and slows it down every turn, and none of that is a push."""
    cfg, sim = _sim(duration_s=14.0)
    truth = sim.theta_floor_truth
    events = speed_events(truth.t_s, truth.theta_rad)
    pushes = [t for t in cfg.simulate.motion.push_times_s if t < 14.0]
    _matches(events.push_t_s, pushes)
    assert events.brake_t_s.size == 0


@pytest.mark.parametrize("relief", [0.0, 1.0], ids=["flat floor", "sloped floor"])
def test_the_pushes_marked_are_the_simulated_ones(relief):
    """On the refined theta of a flat and of the demo's sloped car park (where the data are
    down-weighted and the jerk prior rings ahead of each push): the jerk once marked 35
    "pushes" on the sloped demo capture and 6 on the flat one, 4 of them false."""
    cfg, sim = _sim(duration_s=14.0, relief=relief)
    run = refine_source(sim.capture, cfg)
    report = run.refined.report()
    pushes = [t for t in cfg.simulate.motion.push_times_s if t < 14.0]
    _matches(np.array(report["push_times_s"]), pushes)
    assert report["pushes"] == len(pushes) and report["brakes"] == 0


def test_a_capture_without_pushes_shows_none():
    """Started by one push, then left to roll out: one push, no other event."""
    cfg, sim = _sim(
        "simulate.motion.push_times_s=[0.5]",
        "simulate.motion.push_impulses_N_s=[22.0]",
        duration_s=10.0,
    )
    run = refine_source(sim.capture, cfg)
    _matches(run.refined.push_t_s, [0.5])
    assert run.refined.brake_t_s.size == 0


def test_a_brake_is_marked_as_a_brake():
    """The wheel stopped and held at 4 s (here with no floor in view) until the next push."""
    cfg, sim = _sim("simulate.motion.brake_times_s=[4.0]", duration_s=10.0)
    pushes = [t for t in cfg.simulate.motion.push_times_s if t < 10.0]
    truth = sim.theta_floor_truth
    run = refine_source(sim.capture, cfg)
    for theta in (truth, run.theta):
        events = speed_events(theta.t_s, theta.theta_rad)
        _matches(events.push_t_s, pushes)
        _matches(events.brake_t_s, [4.0])


def _analytic_events(motion: Motion, duration_s: float):
    """speed_events of an exact theta at 95 profiles/s (no capture, no refinement)."""
    t = np.arange(round(duration_s * 95)) / 95
    return speed_events(t, motion.theta(t))


# From rest a push to 6 rad/s, friction, a second push, a brake to near rest at 6 s, rolling
# out; an off-centre mass (wobble 0.25) speeds the wheel up and slows it every turn.
_PUSHED_AND_BRAKED = Motion(
    knots=(
        (0.0, 0.0),
        (0.5, 0.0),
        (0.8, 6.0),
        (3.0, 4.5),
        (3.3, 7.0),
        (6.0, 5.5),
        (6.2, 0.6),
        (9.0, 0.0),
    ),
    mass_wobble=0.25,
)


def test_pushes_and_brakes_of_an_exact_theta_begin_where_the_speed_jumps():
    """Each push (0.5 s, 3.0 s) and the brake (6.0 s) is found at the sample where the speed
    starts to change (the onset: the raw excess crosses the threshold within two samples of
    the knot), and the mass's once-a-turn rhythm and the friction are none: the fitted
    dynamics remove them."""
    events = _analytic_events(_PUSHED_AND_BRAKED, 10.0)
    # the sample at or just before each knot (0.5 s falls between samples 47 and 48)
    np.testing.assert_array_equal(np.rint(events.push_t_s * 95), [47, 285])
    np.testing.assert_array_equal(np.rint(events.brake_t_s * 95), [570])
    assert events.threshold_rad_s2 >= 1.5


def test_a_capture_too_short_for_two_windows_has_no_events():
    """Fewer than 8 instants, or less than two push windows (0.8 s) of them: no events and the
    floor threshold, as empty arrays (report.json lists them)."""
    t = np.arange(60) / 95  # 0.62 s
    for n in (7, 60):
        events = speed_events(t[:n], _PUSHED_AND_BRAKED.theta(t[:n] + 0.3))
        assert events.push_t_s.shape == (0,) and events.brake_t_s.shape == (0,)
        assert events.threshold_rad_s2 == 1.5


def test_rolling_out_shows_no_event():
    """Rolling at 1 turn/s and slowing by friction alone, with the off-centre mass: none."""
    events = _analytic_events(Motion(knots=((0.0, 6.5), (8.0, 3.0)), mass_wobble=0.25), 8.0)
    assert events.push_t_s.size == 0 and events.brake_t_s.size == 0
