"""R0 from the distance rolled per turn (issue 19): consecutive turns registered along the track.

Captures come from the simulator, whose device is nominal (R0 = 1.572 m / 2 pi); "2 mm off" is a
configuration with ``distance_per_turn_m = 2 pi (R0 + 2 mm)``, refined and placed with it (the
issue's case). The car park's floor is made flat (``relief_scale=0``): its drains tilt the wheel
by up to ~10 mrad, which the floor-relative theta does not follow, and that bends each turn's
cloud differently (pairs then scatter by about a millimetre).

Tolerances come from sweeps over seeds 0-9 (10 s, 600 beams, flat car park, refined theta):
with the right config |error| has median 0.08 mm, worst 0.45 mm; with the config 2 mm off one
pass leaves +0.43 mm (median; all +0.12..+0.52 mm): the refined theta's errors under the wrong
R0 are not quite the same every turn, so one pass recovers ~80 % of the offset, and a second
pass (refined again with the first pass's R0) leaves median 0.08 mm, worst 0.19 mm.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from vilma_opt.calibrate.turns import TurnRadius, radius_from_turns
from vilma_opt.config import DeviceConfig
from vilma_opt.model import ThetaSeries
from vilma_opt.run.theta import refine_source
from vilma_opt.simulate.scene import load_scene
from vilma_opt.testing.simulated import CLEAN, QUIET, STILL, config, run

BEAMS = 600
R0 = config().device.rolling_radius_m
OFF_M = 0.002
TOLERANCE_M = 0.6e-3  # one pass; the sweeps' worst: 0.45 mm (right config), 0.52 mm (2 mm off)

CORRIDOR = """
name = "corridor"
description = "a straight corridor of bare side walls, no end within the scanner's range"
[floor]
x_m = [-1.6, 1.6]
y_m = [-150.0, 150.0]
cell_m = 0.5
[ceiling]
z_m = 2.7
[[wall]]
from_m = [1.1, -150.0]
to_m = [1.1, 150.0]
thickness_m = 0.25
[[wall]]
from_m = [-1.1, 150.0]
to_m = [-1.1, -150.0]
thickness_m = 0.25
"""


@functools.cache
def _flat_carpark():
    return load_scene("carpark", relief_scale=0.0)


@functools.cache
def _capture(seed: int, duration_s: float = 10.0, *sets: str):
    return run(
        *CLEAN,
        f"simulate.duration_s={duration_s}",
        f"device.beams_per_profile={BEAMS}",
        f"simulate.seed={seed}",
        *sets,
        scene=_flat_carpark(),
    )


def _device(off_m: float) -> DeviceConfig:
    cfg = config(*CLEAN, f"device.beams_per_profile={BEAMS}")
    return cfg.device.model_copy(update={"distance_per_turn_m": 2 * math.pi * (R0 + off_m)})


def _refined(sim, device: DeviceConfig) -> ThetaSeries:
    cfg = config(*CLEAN, f"device.beams_per_profile={BEAMS}")
    return refine_source(sim.capture, cfg.model_copy(update={"device": device})).theta


@functools.cache
def _radius(seed: int, off_m: float) -> TurnRadius:
    sim = _capture(seed)
    device = _device(off_m)
    return radius_from_turns(sim.capture, _refined(sim, device), device)


def _second_pass(seed: int, first: TurnRadius) -> TurnRadius:
    sim = _capture(seed)
    device = _device(first.r0_m - R0)
    return radius_from_turns(sim.capture, _refined(sim, device), device)


@pytest.mark.parametrize("off_m", [OFF_M, 0.0])
def test_r0_recovered_from_a_config_2mm_off_and_from_the_right_one(off_m):
    res = _radius(0, off_m)
    assert res.observable and res, res.reason
    assert res.nominal_r0_m == pytest.approx(R0 + off_m)
    assert res.n_turns == 6 and res.n_pairs >= 4
    assert abs(res.r0_m - R0) <= TOLERANCE_M, (res.r0_m - R0, res.report())
    assert abs(res.r0_m - R0) <= 3 * res.sigma_m < 1e-3
    # each pair's shift is a turn's 2 pi (R0 - R0n) (-12.6 mm when 2 mm off), whatever theta's
    # phase errors, within the pairs' scatter (a few mm: 0.5 mm of R0 is 3.1 mm of shift)
    miss = np.array([p.shift_y_m for p in res.pairs if p.used]) - 2 * math.pi * -off_m
    assert np.all(np.abs(miss) < 2 * math.pi * 1.1e-3) and np.median(np.abs(miss)) < 3e-3, miss
    assert all(p.rotation_deg < 3.0 and p.information_y >= 60 for p in res.pairs if p.used)


def test_second_pass_from_a_config_2mm_off_reaches_the_right_configs_level():
    first = _radius(0, OFF_M)
    second = _second_pass(0, first)
    assert second.observable, second.reason
    assert abs(second.r0_m - R0) <= 0.25e-3, (first.r0_m - R0, second.r0_m - R0)
    assert abs(second.r0_m - R0) <= 3 * second.sigma_m


def test_true_theta_and_quiet_sensor_give_r0_within_a_tenth_of_a_millimetre():
    """The mechanism without theta's errors: placed with the true theta and R0n = R0 + 2 mm,
    each turn lies 2 pi * 2 mm = 12.6 mm ahead of the one before (ICP's t_y = -12.6 mm), and
    the pairs' median comes back within 0.1 mm of R0 (the pairs scatter by up to ~0.9 mm of R0: the
    wheel's heading drift bends each turn's straight-line cloud a little differently)."""
    sim = _capture(0, 10.0, *QUIET)
    res = radius_from_turns(sim.capture, sim.theta_truth_full, _device(OFF_M))
    assert res.observable and res.n_pairs >= 4, res.reason
    assert abs(res.r0_m - R0) <= 0.1e-3, (res.r0_m - R0, res.report())
    assert abs(res.r0_m - R0) <= 3 * res.sigma_m
    assert np.median(np.abs(np.array(res.shifts_m) + 2 * math.pi * OFF_M)) < 3e-3, res.shifts_m


def _refused(res: TurnRadius, *words: str) -> None:
    assert not res.observable and not res
    assert res.r0_m == res.nominal_r0_m and math.isinf(res.sigma_m) and res.n_pairs == 0
    for word in words:
        assert word in res.reason, res.reason


def test_corridor_of_side_walls_only_is_refused(tmp_path: Path):
    """Side walls, floor and ceiling face across the track: the shift along it is free."""
    (tmp_path / "corridor.toml").write_text(CORRIDOR)
    sim = run(
        *CLEAN,
        "simulate.duration_s=5.0",
        "device.beams_per_profile=400",
        scene=load_scene(tmp_path / "corridor.toml"),
    )
    res = radius_from_turns(sim.capture, sim.theta_truth_full, _device(0.0))
    _refused(res, "along the track", "y information")
    assert res.pairs and all(p.information_y < 60 and not p.used for p in res.pairs)


def test_capture_shorter_than_two_turns_is_refused():
    sim = _capture(0, 2.5)  # about 1.3 turns after the first push
    res = radius_from_turns(sim.capture, sim.theta_truth_full, _device(0.0))
    _refused(res, "turns rolled", "two full turns")


def test_wheel_at_rest_is_refused():
    sim = _capture(0, 2.0, *STILL)
    res = radius_from_turns(sim.capture, sim.theta_truth_full, _device(0.0))
    _refused(res, "stands still")


@pytest.mark.slow
@pytest.mark.parametrize("off_m", [OFF_M, 0.0])
def test_error_over_ten_seeds(off_m):
    """The sweep behind the tolerances: worst and median over seeds 0-9, and sigma's cover."""
    results = [_radius(seed, off_m) for seed in range(10)]
    errors = np.array([r.r0_m - R0 for r in results])
    sigmas = np.array([r.sigma_m for r in results])
    assert np.max(np.abs(errors)) <= TOLERANCE_M, errors
    if off_m == 0.0:
        assert np.median(np.abs(errors)) <= 0.1e-3, errors
        assert np.all(np.abs(errors) <= 3 * sigmas), errors / sigmas
    else:  # one pass recovers 80 % of the offset: the rest is a bias sigma cannot see
        assert np.all((errors > -0.1e-3) & (errors < 0.3 * off_m)), errors


@pytest.mark.slow
def test_two_passes_from_a_config_2mm_off_over_ten_seeds():
    results = [_second_pass(seed, _radius(seed, OFF_M)) for seed in range(10)]
    errors = np.array([r.r0_m - R0 for r in results])
    sigmas = np.array([r.sigma_m for r in results])
    assert np.max(np.abs(errors)) <= 0.25e-3, errors
    assert np.median(np.abs(errors)) <= 0.12e-3, errors
    assert np.all(np.abs(errors) <= 3 * sigmas), errors / sigmas


def test_chunking_does_not_change_the_result():
    """Turns are thinned chunk by chunk on a grid fixed in the world: the same points, so the
    same shifts, whether the capture is read 64 profiles at a time or whole."""
    sim = _capture(0, 6.0)
    device = _device(OFF_M)
    small = radius_from_turns(sim.capture, sim.theta_truth_full, device, chunk_profiles=64)
    whole = radius_from_turns(sim.capture, sim.theta_truth_full, device, chunk_profiles=10**6)
    assert small.observable and small.n_pairs >= 2
    # (to the last digits, which Open3D's threads may sum in another order)
    assert np.allclose(small.shifts_m, whole.shifts_m, rtol=0, atol=1e-9)
    assert small.r0_m == pytest.approx(whole.r0_m, abs=1e-9)
