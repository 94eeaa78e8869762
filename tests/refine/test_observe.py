"""Floor observations (vilma_opt/refine/observe.py): each safeguard of the floor selection, by a
case that needs it.

On a noise-free analytic capture (vilma_opt/testing/analytic.py) the module's residual is exact:
under the true theta every observation's height residual R0 + A cos(theta_m) - B sin(theta_m) is
zero to float64 rounding (about 1e-9 m here), so any floor point that is not floor, or any beam
turn that is not accounted for, shows as a residual far above that. Hand-built candidates pin the
robust statistics (median, quartiles, clipping) to exact outcomes.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from vilma_opt.config import RefineConfig
from vilma_opt.model import Capture, ThetaSeries
from vilma_opt.refine.api import observe_options
from vilma_opt.refine.observe import (
    CandidateStore,
    FloorCandidates,
    FloorObservations,
    _half_z_order,
    beam_steps,
    floor_candidates,
    observe_all,
    observe_floor,
)
from vilma_opt.testing.analytic import (
    Corridor,
    analytic_capture,
    constant_speed,
    small_device,
)

DEVICE = small_device(601)
R0, OFFSET = DEVICE.rolling_radius_m, DEVICE.sensor_offset_m
FIRST_PASS = observe_options(RefineConfig())  # the 0.10 m gate of the first pass
EXACT_M = 1e-8  # float64 rounding of the ray-plane ranges and the means: ~1e-9 m measured


@pytest.fixture(scope="module")
def rolling():
    """Half a second at 3 turns/s, noise-free: the scan plane turns 0.2 rad during a profile.
    The side walls stand 2.85 m and more away, beyond the 1.5 m floor range: every candidate is
    floor (a wall's foot can pass the flatness test)."""
    corridor = Corridor(half_width_m=3.0)
    return analytic_capture(constant_speed(3.0), 0.5, device=DEVICE, corridor=corridor)


def _residual_m(obs, ac) -> np.ndarray:
    """Each observation's height residual under the true theta at its instant."""
    th = ac.truth_at(obs.t_s)
    return R0 + obs.a_m * np.cos(th) - obs.b_m * np.sin(th)


def _theta_error_rad(obs, ac) -> np.ndarray:
    """theta solved from each observation alone (the root of its residual nearest the truth),
    minus the truth."""
    th = ac.truth_at(obs.t_s)
    amp, phi = np.hypot(obs.a_m, obs.b_m), np.arctan2(obs.b_m, obs.a_m)
    base = np.arccos(np.clip(-R0 / amp, -1, 1))  # A cos th - B sin th = amp cos(th + phi) = -R0
    roots = np.stack([base - phi, -base - phi])
    roots = roots + 2 * np.pi * np.round((th - roots) / (2 * np.pi))
    return roots[np.argmin(np.abs(roots - th), axis=0), np.arange(th.size)] - th


def _observe(capture: Capture, ac, options=FIRST_PASS):
    return observe_floor(floor_candidates(capture, options), ac.truth(), DEVICE, options)


def _floor_raised(ac, mask: np.ndarray, height_m: float) -> Capture:
    """``ac``'s capture with its floor returns under ``mask`` moved up to a horizontal surface
    ``height_m`` above the floor, along the same beams (an object lying on the floor)."""
    cap = ac.capture
    _, z = cap.points_sensor_xz()
    cos_th = np.cos(ac.beam_theta_rad)
    floor = cap.valid & (np.abs(R0 + (OFFSET + z) * cos_th) < 1e-6)
    sensor_h = R0 + OFFSET * cos_th
    hit = mask & floor & (sensor_h > height_m)
    ranges = np.array(cap.range_m)
    ranges[hit] *= ((sensor_h - height_m) / sensor_h)[hit]
    valid = cap.valid & (ranges >= DEVICE.min_range_m)
    return Capture(
        profile_t_s=cap.profile_t_s,
        angle_rad=cap.angle_rad,
        range_m=np.where(valid, ranges, np.nan),
        intensity=cap.intensity,
        valid=valid,
        point_dt_s=cap.point_dt_s,
        source="raised floor",
    )


def test_the_turn_during_a_profile_is_corrected(rolling):
    """At 3 turns/s the floor beams of one half span up to ~0.05 rad of turn; taken as one
    instant, the residual is off by up to ~1 mm and theta by several mrad near the verticals.
    With each beam's own turn the residual is exact: zero to rounding, and so is the theta each
    observation gives alone."""
    obs = _observe(rolling.capture, rolling)
    assert len(obs) >= 80  # 48 profiles, two halves each, bar the verticals
    assert np.abs(_residual_m(obs, rolling)).max() < EXACT_M
    assert np.abs(_theta_error_rad(obs, rolling)).max() < 1e-6  # arccos near the verticals


def _floor_counts(ac) -> dict[tuple[int, bool], int]:
    """Per (profile, right half): the straight candidates that are true floor with floor
    neighbours (all of them pass every test), from the truth."""
    c = floor_candidates(ac.capture, FIRST_PASS)
    beam_dt = ac.capture.point_dt_s[0, 1] - ac.capture.point_dt_s[0, 0]
    b = np.rint((c.t_s - ac.capture.profile_t_s[c.profile]) / beam_dt).astype(int)
    _, z = ac.capture.points_sensor_xz()
    th = ac.beam_theta_rad
    floor = np.abs(R0 + (OFFSET + z) * np.cos(th) + _tilt_term(ac)) < 1e-6
    step = beam_steps(ac.capture)[0]
    ok = floor[c.profile, b] & floor[c.profile, b - step] & floor[c.profile, b + step]
    ok &= c.straight  # near a horizontal scan plane a turning floor's Z is not (test_candidates)
    keys, counts = np.unique(np.c_[c.profile[ok], c.right[ok]], axis=0, return_counts=True)
    return {(int(p), bool(r)): int(n) for (p, r), n in zip(keys, counts) if n >= 8}


def _tilt_term(ac) -> np.ndarray:
    """-X sin(psi) sin(theta): the height a scan plane turned by psi adds (module docstring)."""
    x, _ = ac.capture.points_sensor_xz()
    sin_psi = math.sin(math.radians(ac.device.scan_plane_tilt_deg))
    return -x * sin_psi * np.sin(ac.beam_theta_rad)


@pytest.mark.parametrize("tilt_deg", [0.0, 5.0])
def test_every_floor_return_is_used(tilt_deg):
    """Noise-free straight floor with floor neighbours passes every test: each half uses
    exactly those returns, also with the scan plane turned 5 deg off the axle (the floor then
    slopes along the beams by sin(psi) sin(theta), which the flatness test allows), and its
    residual stays exact with the turn's X sin(psi) terms in A and B."""
    device = small_device(601, scan_plane_tilt_deg=tilt_deg)
    ac = analytic_capture(
        constant_speed(3.0), 0.5, device=device, corridor=Corridor(half_width_m=3.0)
    )
    obs = observe_floor(floor_candidates(ac.capture, FIRST_PASS), ac.truth(), device, FIRST_PASS)
    expected = _floor_counts(ac)
    assert len(expected) >= 80
    assert sorted(obs.n_points.tolist()) == sorted(expected.values())
    assert np.abs(_residual_m(obs, ac)).max() < EXACT_M


def test_a_bonnet_just_above_the_gate_is_not_floor(rolling):
    """A flat surface 0.15 m up (a car bonnet's edge, a step) fills the right half's floor
    wherever it is below the sensor: flat, below the sensor, 5 cm beyond the 0.10 m gate. Only the
    gate keeps it out; taken for floor it would bias those halves by up to 0.15 m."""
    right = rolling.capture.angle_rad >= 0
    raised = _floor_raised(rolling, right, 0.15)
    obs = _observe(raised, rolling)
    assert np.abs(_residual_m(obs, rolling)).max() < EXACT_M
    # every profile that sees the floor still does, by its untouched left half
    reference = _observe(rolling.capture, rolling)
    assert np.array_equal(np.unique(obs.profile), np.unique(reference.profile))


def test_sporadic_short_returns_are_clipped(rolling):
    """One floor beam in ten comes back 3 cm short of the floor (dust, a mixed pixel): isolated
    returns pass the flatness test (it looks at the neighbours) and the gate. Only the 3-sigma
    clip about the median (sigma = the 2 mm range noise floor here) removes them; kept, they
    bias each half by ~3 mm."""
    rng = np.random.default_rng(1)
    spikes = rng.random(rolling.capture.range_m.shape) < 0.1
    obs = _observe(_floor_raised(rolling, spikes, 0.03), rolling)
    assert len(obs) >= 80
    assert np.abs(_residual_m(obs, rolling)).max() < EXACT_M


def _one_half(heights_m, theta_rad: float) -> tuple[FloorCandidates, ThetaSeries]:
    """Flat candidates of one profile half at one instant, at the given world heights under
    ``theta_rad`` (held constant, so no turn within the half)."""
    h = np.asarray(heights_m, float)
    z = (h - R0) / math.cos(theta_rad) - OFFSET  # Eq. 8 with z_world = h
    k = h.size
    profile, right, t = np.zeros(k, np.int64), np.ones(k, bool), np.full(k, 0.5)
    candidates = FloorCandidates(
        profile=profile,
        right=right,
        t_s=t,
        z_m=z,
        x_m=np.zeros(k, np.float32),
        t_prev_s=t,
        t_next_s=t,
        z_prev_m=z,
        z_next_m=z,
        ds_m=np.full(k, 0.05),
        straight=np.ones(k, bool),
        order=_half_z_order(profile, right, z),
    )
    return candidates, ThetaSeries(np.array([0.0, 1.0]), np.array([theta_rad, theta_rad]))


MM = 1e-3


@pytest.mark.parametrize("offset_mm", [0.0, 10.0])  # a floor 1 cm off the guess's
@pytest.mark.parametrize("theta_rad", [0.8, 2.3])  # heights ascending and descending in Z
@pytest.mark.parametrize(
    "heights_mm",
    [
        [-6.5, -2, -1.5, -1, 0, 1, 1.5, 2, 6.5],  # odd: median 0, IQR 3 mm -> clip at 6.67 mm
        [-5.9, -2, -1.5, -1, -0.5, 0.5, 1, 1.5, 2, 5.9],  # even: median 0, clip at 6.0 mm
    ],
)
def test_median_and_clip_are_exact(heights_mm, theta_rad, offset_mm):
    """The clip window is the median +- 3 robust sigmas (IQR / 1.349, at least the 2 mm range
    noise). The extreme points lie just inside it: a median one point off (or the mean of the
    wrong pair) moves the window by >= 0.5 mm and drops one of them, a 2.5-sigma clip drops both.
    The observation's mean height, scatter and standard error are those of all the points."""
    heights = (np.array(heights_mm) + offset_mm) * MM
    candidates, theta = _one_half(heights, theta_rad)
    obs = observe_floor(candidates, theta, DEVICE, FIRST_PASS)
    assert len(obs) == 1 and obs.n_points[0] == len(heights_mm)
    np.testing.assert_allclose(R0 + obs.a_m[0] * math.cos(theta_rad), offset_mm * MM, atol=1e-12)
    assert obs.b_m[0] == 0.0
    spread = float(np.std(heights))
    np.testing.assert_allclose(obs.spread_m[0], spread, rtol=1e-9)
    np.testing.assert_allclose(obs.sigma_m[0], max(spread, 0.002) / math.sqrt(obs.n_points[0]))
    assert obs.profile.tolist() == [0] and obs.t_s.tolist() == [0.5]


@pytest.mark.parametrize(
    "heights_mm, kept",
    [
        # 11 points: quartiles at sorted points 2 and 7 (IQR 5 mm, clip at 11.12 mm)
        ([-11.3, -3, -2.5, -1, -0.5, 0, 0.5, 2.5, 3, 3.5, 11.0], 10),
        # 13 points: quartiles at sorted points 3 and 9 (IQR 5 mm)
        ([-11.3, -3.5, -3, -2.5, -1, -0.5, 0, 0.5, 1, 2.5, 3, 3.5, 11.0], 12),
    ],
)
def test_the_quartiles_set_the_clip(heights_mm, kept):
    """Robust sigma = IQR / 1.349 of the quartiles at sorted points (n-1)//4 and 3(n-1)//4:
    +11.0 mm is inside 3 sigmas, -11.3 mm outside. A quartile one point off, or the IQR not
    divided by 1.349, moves the window past one of them."""
    candidates, theta = _one_half(np.array(heights_mm) * MM, 0.8)
    obs = observe_floor(candidates, theta, DEVICE, FIRST_PASS)
    assert obs.n_points.tolist() == [kept]


def test_a_step_along_the_beams_is_not_floor():
    """Flatness: the neighbours' heights under the guess may differ by max_slope (5 %) of their
    distance plus 3 sqrt(2) range sigmas (8.5 mm; the difference of two noisy returns). Three
    sets of candidates (10 each) whose neighbours differ by 8 mm over 1 um (flat), by 9 mm over
    1 um (not), and by 3 cm over 10 cm (beyond the slope allowance: not)."""
    theta_rad = 0.8
    parts = []
    for t, dh, ds in ((0.5, 0.008, 1e-6), (0.6, 0.009, 1e-6), (0.7, 0.03, 0.1)):
        c, theta = _one_half(np.zeros(10), theta_rad)
        dz = dh / math.cos(theta_rad) / 2  # the neighbours' heights 0 -+ dh / 2
        parts.append(
            replace(
                c,
                t_s=np.full(10, t),
                t_prev_s=np.full(10, t),
                t_next_s=np.full(10, t),
                z_prev_m=c.z_m - dz,
                z_next_m=c.z_m + dz,
                ds_m=np.full(10, ds),
                profile=np.full(10, int(t * 10)),
            )
        )
    fields = {
        k: np.concatenate([getattr(p, k) for p in parts])
        for k in FloorCandidates.__dataclass_fields__
        if k != "order"
    }
    fields["order"] = _half_z_order(fields["profile"], fields["right"], fields["z_m"])
    obs = observe_floor(FloorCandidates(**fields), theta, DEVICE, FIRST_PASS)
    assert obs.profile.tolist() == [5]


def test_a_half_needs_min_floor_points():
    """8 points (min_floor_points) make an observation, 7 do not; the noise floor of 2 mm
    stands in for the scatter of identical heights in the standard error."""
    for n, rows in ((8, 1), (7, 0)):
        candidates, theta = _one_half(np.zeros(n), 0.8)
        obs = observe_floor(candidates, theta, DEVICE, FIRST_PASS)
        assert len(obs) == rows
    obs = observe_floor(*_one_half(np.zeros(8), 0.8), DEVICE, FIRST_PASS)
    np.testing.assert_allclose(obs.sigma_m, 0.002 / math.sqrt(8))
    assert obs.n_points.dtype == np.int64


def test_a_candidate_that_is_not_straight_is_not_floor():
    """``straight`` (from the beams' own Z, theta-free) vetoes a candidate even where its
    height under the guess is flat: a wall looks flat in height under a guess with the scan
    plane parallel to the floor. Half the points marked not straight: only the others count."""
    candidates, theta = _one_half(np.zeros(20), 0.8)
    straight = np.arange(20) % 2 == 0
    obs = observe_floor(replace(candidates, straight=straight), theta, DEVICE, FIRST_PASS)
    assert obs.n_points.tolist() == [10]


def test_an_empty_store_observes_nothing(rolling):
    obs = observe_all(CandidateStore(), rolling.truth(), DEVICE, FIRST_PASS)
    assert len(obs) == 0
    assert all(getattr(obs, k).size == 0 for k in FloorObservations.__dataclass_fields__)


@pytest.mark.parametrize("theta_rad", [0.8, 2.3])
def test_points_beyond_three_sigmas_are_clipped(theta_rad):
    """Twelve floor points at 0 +- 1 mm and two at +7 mm and -7 mm: the robust sigma is the 2 mm
    noise floor, so the clip at 6 mm drops both; at 4 sigmas they would stay."""
    heights = np.r_[np.tile([-1.0, 0.0, 1.0, 0.0], 3), 7.0, -7.0] * MM
    candidates, theta = _one_half(heights, theta_rad)
    obs = observe_floor(candidates, theta, DEVICE, FIRST_PASS)
    assert obs.n_points.tolist() == [12]


@pytest.mark.parametrize("cos_theta", [-1.0, -0.89])
def test_returns_at_the_sensors_height_are_not_floor(cos_theta):
    """With the sensor near the bottom of its turn (0.13-0.14 m up), a flat sill 4.5 cm below it
    is within the 0.10 m gate, but the floor is at least 5 cm below the sensor (``below``: its
    height under the sensor, Z cos theta, not Z / cos theta, which at cos theta = -0.89 would
    put the sill 5.7 cm down). Twelve floor points and ten of the sill: taken for floor the sill
    would lift the half by ~4 cm (the IQR spans both, so the clip keeps it)."""
    theta_rad = math.acos(cos_theta)
    sensor_h = R0 + OFFSET * cos_theta
    heights = np.r_[np.zeros(12), np.full(10, sensor_h - 0.045)]
    assert heights.max() < FIRST_PASS.gate_m
    candidates, theta = _one_half(heights, theta_rad)
    obs = observe_floor(candidates, theta, DEVICE, FIRST_PASS)
    assert obs.n_points.tolist() == [12]
    assert abs(R0 + obs.a_m[0] * cos_theta) < 1e-12


def _store(ac, spill_dir=None, chunk: int = 16) -> CandidateStore:
    """``ac``'s floor candidates in parts of ``chunk`` profiles, as the streaming pipeline
    collects them (:func:`vilma_opt.refine.api.collect_candidates`)."""
    store = CandidateStore(spill_dir)
    steps = beam_steps(ac.capture)
    for a in range(0, ac.capture.n_profiles, chunk):
        part = ac.capture.select_profiles(slice(a, a + chunk))
        store.add(floor_candidates(part, FIRST_PASS, steps=steps, first_profile=a))
    return store


def _fields(store: CandidateStore) -> dict[str, np.ndarray]:
    parts = list(store)
    return {
        k: np.concatenate([getattr(p, k) for p in parts])
        for k in FloorCandidates.__dataclass_fields__
        if k != "order"
    }


@pytest.mark.parametrize("spilled", [False, True])
@pytest.mark.parametrize("lo, hi", [(20, 40), (16, 32), (0, 48)])
def test_a_candidate_window_is_the_whole_restricted_to_it(rolling, tmp_path, spilled, lo, hi):
    """``window(lo, hi)`` (a local re-solve) holds exactly the candidates of profiles lo..hi-1
    (a part wholly outside is skipped, not the end of the search), and observes the floor exactly
    as the whole store does on those profiles: same rows, bit for bit."""
    store = _store(rolling, tmp_path if spilled else None)
    assert len(store) == 3 and (spilled == any(tmp_path.iterdir()))
    parts = list(store)
    assert store.n_candidates == sum(len(p) for p in parts)
    assert store.nbytes == sum(
        getattr(p, k).nbytes for p in parts for k in FloorCandidates.__dataclass_fields__
    )
    window = store.window(lo, hi)
    whole, part = _fields(store), _fields(window)
    inside = (whole["profile"] >= lo) & (whole["profile"] < hi)
    for k, values in whole.items():
        np.testing.assert_array_equal(part[k], values[inside], err_msg=k)
    everything = observe_all(store, rolling.truth(), DEVICE, FIRST_PASS)
    local = observe_all(window, rolling.truth(), DEVICE, FIRST_PASS)
    expected = everything.select((everything.profile >= lo) & (everything.profile < hi))
    assert len(local) == len(expected) > 0
    for k in FloorObservations.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(local, k), getattr(expected, k), err_msg=k)


def test_release_drops_the_spill_files(rolling, tmp_path):
    """Once theta is solved the spill files go, also when one went already (a cleaned temp
    directory is not an error)."""
    store = _store(rolling, tmp_path)
    files = sorted(tmp_path.iterdir())
    assert len(files) == 3
    files[1].unlink()
    store.release()
    assert len(store) == 0 and not any(tmp_path.iterdir())
