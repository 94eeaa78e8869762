"""Floor candidates (vilma_opt/refine/observe.py): which returns the floor test looks at, and
its neighbours' spacing, for the scanners the project reads."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vilma_opt.config import RefineConfig
from vilma_opt.model import Capture
from vilma_opt.refine.api import observe_options
from vilma_opt.refine.observe import FloorCandidates, _half_z_order, beam_steps, floor_candidates
from vilma_opt.testing.analytic import Corridor, analytic_capture, constant_speed, small_device

FIRST_PASS = observe_options(RefineConfig())
_DEVICE = small_device(601)
R0, OFFSET = _DEVICE.rolling_radius_m, _DEVICE.sensor_offset_m


@pytest.mark.parametrize(
    "beams, expected",
    [
        (601, (4, 1)),  # 0.50 deg a beam: neighbours 4 beams away, every beam a centre
        (2134, (14, 1)),  # 0.14 deg: a stride of 2 is not worth thinning for
        (3201, (21, 3)),  # 0.094 deg: one centre in 3
        (8534, (57, 8)),  # a Faro's 0.035 deg: neighbours 57 beams (2 deg) away, 8:1 thinning
    ],
)
def test_beam_steps_are_two_degrees_and_a_centre_every_0_28(beams, expected):
    """(step, stride) = (round(2 deg / spacing), round(0.28 deg / spacing)) over the 300 deg
    field of view, at least 2; a stride of 2 or less thins nothing."""
    capture = analytic_capture(constant_speed(1.0), 0.03, device=small_device(beams)).capture
    assert beam_steps(capture) == expected


def _capture(beams: int = 601, turns_per_s: float = 3.0, **corridor):
    """Half a second of a noise-free analytic capture; the default corridor's side walls stand
    within the 1.5 m floor range (a wall's foot is among the candidates)."""
    return analytic_capture(
        constant_speed(turns_per_s),
        0.5,
        device=small_device(beams),
        corridor=Corridor(**corridor) if corridor else None,
    ).capture


def _beam_index(c, capture) -> np.ndarray:
    """Each candidate's beam, from its time within its profile (beams are evenly timed)."""
    beam_dt = capture.point_dt_s[0, 1] - capture.point_dt_s[0, 0]
    return np.rint((c.t_s - capture.profile_t_s[c.profile]) / beam_dt).astype(int)


@pytest.mark.parametrize("beams", [601, 3201])
def test_candidates_carry_their_neighbours_step_beams_away(beams):
    """The documented contract: each candidate's own Z, X (float32), half (angle >= 0: the
    zenith beam of an odd count goes right), and the time and Z of the returns ``step`` beams
    before and after it, their in-plane distance; only centres every ``stride`` beams, none
    within ``step`` beams of either end, all within the floor range."""
    capture = _capture(beams)
    step, stride = beam_steps(capture)
    c = floor_candidates(capture, FIRST_PASS)
    assert len(c) > 1000
    p, b = c.profile, _beam_index(c, capture)
    assert b.min() >= step and b.max() < beams - step and np.all(b % stride == 0)
    x, z = capture.points_sensor_xz()
    t = capture.profile_t_s[:, None] + capture.point_dt_s
    np.testing.assert_array_equal(c.z_m, z[p, b])
    assert c.x_m.dtype == np.float32
    np.testing.assert_array_equal(c.x_m, x[p, b].astype(np.float32))
    np.testing.assert_array_equal(c.right, capture.angle_rad[p, b] >= 0)
    np.testing.assert_allclose(c.t_prev_s, t[p, b - step], rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.t_next_s, t[p, b + step], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(c.z_prev_m, z[p, b - step])
    np.testing.assert_array_equal(c.z_next_m, z[p, b + step])
    ds = np.hypot(x[p, b + step] - x[p, b - step], z[p, b + step] - z[p, b - step])
    np.testing.assert_allclose(c.ds_m, np.where(np.isfinite(ds), ds, np.inf), rtol=1e-12)
    assert np.all(capture.range_m[p, b] <= FIRST_PASS.max_floor_range_m)
    if beams == 601:  # the zenith beam (angle 0) sees the floor when the sensor is down
        assert np.any(capture.angle_rad[p, b] == 0.0)


def test_a_wall_is_not_straight_and_the_floor_is():
    """Along the beams a wall's sensor-frame Z changes about one for one with the distance
    between the neighbours, the floor's hardly: of the candidates on the side walls (2 cm and
    more above the floor) none is straight; of those on the floor every one is."""
    ac = analytic_capture(constant_speed(1.0), 0.5, device=small_device(601))
    c = floor_candidates(ac.capture, FIRST_PASS)
    b, step = _beam_index(c, ac.capture), beam_steps(ac.capture)[0]
    th = ac.beam_theta_rad[c.profile, b]
    height = R0 + (OFFSET + c.z_m) * np.cos(th)
    # neighbours on the same surface: both more than 2 cm up, or both on the floor
    h_prev = R0 + (OFFSET + c.z_prev_m) * np.cos(ac.beam_theta_rad[c.profile, b - step])
    h_next = R0 + (OFFSET + c.z_next_m) * np.cos(ac.beam_theta_rad[c.profile, b + step])
    wall = (height > 0.02) & (h_prev > 0.02) & (h_next > 0.02) & (height < 1.0)
    floor = (np.abs(height) < 1e-6) & (np.abs(h_prev) < 1e-6) & (np.abs(h_next) < 1e-6)
    assert wall.sum() > 100 and floor.sum() > 1000
    assert not c.straight[wall].any()
    assert c.straight[floor].all()


def test_candidates_do_not_depend_on_the_chunking():
    """Extracted 16 profiles at a time (and, as a chunk of a longer capture, numbered from
    ``first_profile``) the candidates are the same as in one piece numbered from 0."""
    capture = _capture()
    whole = floor_candidates(capture, FIRST_PASS)
    chunked = floor_candidates(capture, replace(FIRST_PASS, chunk_profiles=16))
    later = floor_candidates(capture, FIRST_PASS, first_profile=1000)
    assert whole.profile.min() == 0 and whole.profile.max() == capture.n_profiles - 1
    for k in FloorCandidates.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(chunked, k), getattr(whole, k), err_msg=k)
    np.testing.assert_array_equal(later.profile, whole.profile + 1000)
    np.testing.assert_array_equal(later.order, whole.order)


def test_half_z_order_sorts_by_profile_half_then_z():
    """The order every pass's quantiles rely on: by profile, left half before right, then Z
    ascending; Z spans more than a metre and is mostly negative, and the largest Z sits in an
    earlier half than the smallest (a key that leaks past its half would misplace them)."""
    rng = np.random.default_rng(2)
    profile = rng.integers(0, 5, 300)
    right = rng.random(300) < 0.5
    z = rng.uniform(-2.5, 0.3, 300)
    first = np.flatnonzero((profile == 0) & ~right)[0]
    last = np.flatnonzero((profile == 0) & right)[0]
    z[first], z[last] = 0.9, -3.0  # the largest Z in half (0, left), the smallest in (0, right)
    np.testing.assert_array_equal(
        _half_z_order(profile, right, z), np.lexsort((z, right, profile))
    )
    assert _half_z_order(np.zeros(0, int), np.zeros(0, bool), np.zeros(0)).size == 0


def test_beam_steps_of_a_degenerate_head_fall_back_to_two():
    """Angles that do not advance (a capture whose angles were not decoded: all equal) give the
    smallest neighbour step, 2, and no thinning, not a division by zero."""
    capture = _capture()
    flat = replace(capture, angle_rad=np.zeros_like(capture.angle_rad))
    assert beam_steps(flat) == (2, 1)


def _points_capture(x_m, z_m) -> Capture:
    """One profile whose returns are at the given sensor-frame points."""
    x, z = np.atleast_2d(x_m), np.atleast_2d(z_m)
    shape = x.shape
    return Capture(
        profile_t_s=np.zeros(1),
        angle_rad=np.arctan2(x, z),
        range_m=np.hypot(x, z),
        intensity=np.ones(shape, np.float32),
        valid=np.ones(shape, bool),
        point_dt_s=(np.arange(shape[1]) * 1e-5).astype(np.float32)[None, :],
        source="points",
    )


def test_straight_allows_three_sigmas_of_two_returns():
    """Neighbours straight above one another (no X between them) are straight while their Z
    differ by less than 2 x 3 sqrt(2) range sigmas (17 mm: |dZ| < 0.5 |dZ| + 8.5 mm): the
    candidate whose neighbours differ by 12 mm is, the one whose differ by 18 mm is not."""
    z = [-0.300, -0.31, -0.290, -0.31, -0.288, -0.31, -0.272]  # beams 0..6, neighbours +-2
    capture = _points_capture(np.full(7, 0.5), z)
    c = floor_candidates(capture, FIRST_PASS, steps=(2, 1))
    b = _beam_index(c, capture)
    assert b.tolist() == [2, 3, 4]
    assert c.straight.tolist() == [True, True, False]  # dZ = 12 mm, 0 mm, 18 mm


def test_observe_options_follow_the_config():
    """Each refine.* floor setting reaches the floor extraction; the refined gate only once
    theta is refined (outer passes 2+)."""
    config = RefineConfig(
        floor_gate_m=0.2,
        floor_gate_refined_m=0.04,
        max_floor_range_m=1.2,
        min_floor_points=5,
        range_noise_m=0.003,
    )
    first, refined = observe_options(config), observe_options(config, refined=True)
    assert (first.gate_m, refined.gate_m) == (0.2, 0.04)
    for options in (first, refined):
        assert options.max_floor_range_m == 1.2
        assert options.min_points == 5
        assert options.range_noise_m == 0.003
