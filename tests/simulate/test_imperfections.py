"""The real scanner's imperfections: short and long returns, dropout bursts, rim returns, jitter.

Each is compared against the same seed with it switched off: the imperfections draw from their
own random streams, so every beam they leave alone is bit-identical to the clean capture.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vilma_opt.testing.simulated import CLEAN, QUIET, STRAIGHT, carpark, config, hallway, run

SMALL = ("simulate.duration_s=1.0", "device.beams_per_profile=600", "simulate.seed=4")


def _binomial_ok(k: int, n: int, p: float, z: float = 4.5) -> bool:
    return abs(k - n * p) <= z * math.sqrt(n * p * (1 - p)) + 1


def _changed(clean, other):
    """(P, B) beams valid in the clean capture that the imperfection changed or lost."""
    a, b = clean.capture, other.capture
    return a.valid & (~b.valid | (np.nan_to_num(b.range_m) != np.nan_to_num(a.range_m)))


def test_everything_off_is_the_previous_clean_model():
    """All imperfections off: the capture of the model before they existed (fingerprint of the
    previous code's capture for this seed) and no spurious return flagged."""
    sim = run(*CLEAN, *SMALL, "simulate.seed=3", scene=carpark())
    c = sim.capture
    assert int(c.valid.sum()) == 56626
    # float32 ray arithmetic rounds differently on other CPUs (2.8e-9 of the sum seen between
    # two machines of this workplace); the counts above and below are exact everywhere
    assert float(np.nansum(c.range_m)) == pytest.approx(240289.3253836281, rel=2e-8)
    assert float(np.nansum(c.intensity)) == pytest.approx(18662.09375, rel=1e-6)
    assert float(sim.truth_cloud.points_xyz.sum()) == pytest.approx(115073.29078759806, rel=2e-8)
    assert int(sim.mixed_pixel.sum()) == 44
    assert not sim.spurious_return.any()


def test_short_returns_share_and_ranges():
    """Short returns: the share of changed beams is the probability (binomial, 4.5 sigma), their
    ranges lie in [0.3, 1) of the clean ones (and fill it: uniform), they are flagged, and every
    other beam keeps its clean range exactly (separate random streams)."""
    p = 0.02
    clean = run(*CLEAN, *SMALL, scene=hallway())
    short = run(*CLEAN, *SMALL, f"simulate.sensor.short_return_probability={p}", scene=hallway())
    changed = _changed(clean, short)
    n = int(clean.capture.valid.sum())
    assert _binomial_ok(int(changed.sum()), n, p)
    still = changed & short.capture.valid
    ratio = short.capture.range_m[still] / clean.capture.range_m[still]
    assert np.all((ratio >= 0.3) & (ratio < 1.0))
    assert ratio.min() < 0.35 and ratio.max() > 0.95
    assert np.mean(ratio) == pytest.approx(0.65, abs=0.03)
    np.testing.assert_array_equal(short.spurious_return, still)
    keep = clean.capture.valid & ~changed
    np.testing.assert_array_equal(short.capture.range_m[keep], clean.capture.range_m[keep])
    np.testing.assert_array_equal(short.capture.intensity[keep], clean.capture.intensity[keep])


def test_long_returns_share_ranges_and_max_range():
    """Long returns: share within the binomial tolerance, longer by a factor in (1, 3]; those
    beyond device.max_range_m are lost (they come from beams longer than max_range / 3)."""
    p, max_range = 0.02, 12.0
    base = (*CLEAN, *SMALL, f"device.max_range_m={max_range}")
    clean = run(*base, scene=hallway())
    long = run(*base, f"simulate.sensor.long_return_probability={p}", scene=hallway())
    changed = _changed(clean, long)
    assert _binomial_ok(int(changed.sum()), int(clean.capture.valid.sum()), p)
    still = changed & long.capture.valid
    ratio = long.capture.range_m[still] / clean.capture.range_m[still]
    assert np.all((ratio > 1.0) & (ratio <= 3.0)) and ratio.max() > 2.8
    assert np.all(long.capture.range_m[still] <= max_range)
    lost = changed & ~long.capture.valid
    assert lost.sum() > 0
    assert np.all(clean.capture.range_m[lost] > max_range / 3.0)
    np.testing.assert_array_equal(long.spurious_return, still)


def _runs(row: np.ndarray) -> list[int]:
    """Lengths of the runs of True in a 1-D bool array."""
    padded = np.concatenate([[False], row, [False]]).astype(np.int8)
    d = np.diff(padded)
    return list(np.flatnonzero(d == -1) - np.flatnonzero(d == 1))


def test_dropout_bursts_are_runs_of_the_configured_mean_length():
    """Bursts: about p of the profiles hold one run of lost consecutive beams; the runs' mean
    angular length is the configured 5 deg (4 sigma of the mean) and their spread is an
    exponential's (standard deviation about the mean)."""
    p, mean_deg, beams = 0.5, 5.0, 3000
    base = (
        *CLEAN,
        "simulate.duration_s=3.0",
        f"device.beams_per_profile={beams}",
        "simulate.sensor.dropout_probability=0",
        "simulate.sensor.max_incidence_deg=90",
    )
    clean = run(*base, scene=hallway())
    assert clean.capture.valid.mean() > 0.9999  # the closed hallway returns every beam
    burst = run(
        *base,
        f"simulate.sensor.dropout_burst_probability={p}",
        f"simulate.sensor.dropout_burst_deg={mean_deg}",
        scene=hallway(),
    )
    lost = clean.capture.valid & ~burst.capture.valid
    assert np.all(burst.capture.valid | lost | ~clean.capture.valid)  # bursts only remove
    runs = [_runs(row) for row in lost]
    assert all(len(r) <= 1 for r in runs)  # one burst per profile at most, contiguous
    hit = sum(len(r) == 1 for r in runs)
    step_deg = config().device.field_of_view_deg / beams
    covers_a_beam = mean_deg / step_deg * (1 - math.exp(-step_deg / mean_deg))  # E[min(L/step, 1)]
    assert _binomial_ok(hit, len(runs), p * covers_a_beam)
    lengths = np.array([r[0] for r in runs if r]) * step_deg
    assert np.mean(lengths) == pytest.approx(mean_deg, abs=4 * mean_deg / math.sqrt(hit))
    assert np.std(lengths) == pytest.approx(np.mean(lengths), rel=0.25)
    np.testing.assert_array_equal(
        burst.capture.range_m[burst.capture.valid], clean.capture.range_m[burst.capture.valid]
    )


def test_rim_returns_sit_on_the_disc_next_to_the_dead_angle_only():
    """Rim returns: only beams within rim_band_deg of the dead angle change; there they read
    rim_half_width / |sin a| (6 sigma of the range noise), in every profile at the configured
    rate; a disc closer than min_range_m gives lost beams instead."""
    p, band_deg, half_width = 0.3, 2.0, 0.16
    base = (*CLEAN, *SMALL, f"simulate.sensor.rim_return_probability={p}")
    clean = run(*CLEAN, *SMALL, scene=hallway())
    rim = run(*base, scene=hallway())
    angle = rim.capture.angle_rad[0]
    fov = math.radians(config().device.field_of_view_deg)
    band = np.abs(angle) >= fov / 2 - math.radians(band_deg)
    changed = _changed(clean, rim) | (rim.capture.valid & ~clean.capture.valid)
    assert not changed[:, ~band].any()
    assert band.sum() >= 6
    assert _binomial_ok(int(changed[:, band].sum()), changed[:, band].size, p)
    assert np.all(changed[:, band].mean(axis=0) > p / 3)  # the disc shows in every column
    expected = np.broadcast_to(half_width / np.abs(np.sin(angle)), changed.shape)
    sigma = config().simulate.sensor.range_noise_m
    np.testing.assert_allclose(rim.capture.range_m[changed], expected[changed], atol=6 * sigma)
    np.testing.assert_array_equal(rim.spurious_return, changed & rim.capture.valid)
    assert rim.capture.valid[changed].all()
    near = run(*base, "simulate.sensor.rim_half_width_m=0.04", scene=hallway())  # 8 cm < 10 cm
    hidden = _changed(clean, near)
    assert hidden.sum() > 0 and not near.capture.valid[hidden].any()
    assert not near.spurious_return.any()


def test_default_imperfections_are_on_and_flagged():
    """By default a capture holds short, long and rim returns (flagged, never also as mixed
    pixels) and dropout bursts."""
    sim = run("simulate.duration_s=2.0", "device.beams_per_profile=800", scene=carpark())
    s = config().simulate.sensor
    assert s.short_return_probability > 0 and s.rim_return_probability > 0
    assert s.long_return_probability > 0 and s.dropout_burst_probability > 0
    assert s.profile_time_jitter_s > 0
    assert sim.spurious_return.sum() > 100
    assert not np.any(sim.spurious_return & sim.mixed_pixel)
    assert np.all(sim.capture.valid[sim.spurious_return])


def test_profile_time_jitter_moves_the_poses_not_the_clock():
    """Jitter: the capture keeps the nominal k / rate; the beams were cast from the poses at
    k / rate + N(0, jitter), which the truth cloud's times record (per-profile offsets with the
    configured spread); the default 20 us moves theta by microradians. Eq. 8 with theta at the
    real instants puts the floor at z = 0 (1e-4 m); at the nominal ones (500 us jitter) not."""
    base = (*QUIET, *STRAIGHT, "simulate.duration_s=2.0", "device.beams_per_profile=1000")
    plain = run(*base)
    jitter = config().simulate.sensor.profile_time_jitter_s
    small = run(*base, f"simulate.sensor.profile_time_jitter_s={jitter}")
    big = run(*base, "simulate.sensor.profile_time_jitter_s=5e-4")
    rate = config().device.profile_rate_hz
    offsets = {}
    for name, sim in (("plain", plain), ("small", small), ("big", big)):
        cap, cloud = sim.capture, sim.truth_cloud
        np.testing.assert_array_equal(cap.profile_t_s, np.arange(cap.n_profiles) / rate)
        eps = cloud.t_s - cap.point_t_s()[cloud.profile_index, cloud.beam_index]
        per_profile = np.full(cap.n_profiles, np.nan)
        per_profile[cloud.profile_index] = eps
        assert np.allclose(per_profile[cloud.profile_index], eps, rtol=0, atol=1e-12)
        offsets[name] = per_profile[np.isfinite(per_profile)]
    assert np.all(offsets["plain"] == 0.0)
    assert np.std(offsets["small"]) == pytest.approx(jitter, rel=0.25)
    assert abs(np.mean(offsets["small"])) < 4 * jitter / math.sqrt(offsets["small"].size)
    zen = plain.capture.zenith_t_s()
    rate_rad_s = small.motion.state(zen).rate_rad_s
    dtheta = np.abs(offsets["small"] * rate_rad_s)
    assert 1e-6 < dtheta.max() < 1e-3
    both = plain.capture.valid & small.capture.valid
    diff = np.abs(small.capture.range_m - plain.capture.range_m)[both]
    assert diff.max() > 0 and np.median(diff) < 1e-4

    dev = config().device
    r0, r1 = dev.rolling_radius_m, dev.ptf_floor_distance_m
    cap, cloud = big.capture, big.truth_cloud
    X, Z = (v[cloud.profile_index, cloud.beam_index] for v in cap.points_sensor_xz())

    def floor_z(theta):
        return r0 + (r0 - r1) * np.cos(theta) + np.cos(theta) * Z  # Eq. 8

    real = big.motion.state(cloud.t_s).theta_world_rad
    nominal = big.motion.state(cap.point_t_s()[cloud.profile_index, cloud.beam_index])
    moving = big.motion.state(cloud.t_s).rate_rad_s > 3.0
    down = (np.cos(real) * Z < -0.3) & (np.abs(X) < 0.9) & moving  # floor hits while rolling
    assert down.sum() > 5000
    np.testing.assert_allclose(floor_z(real)[down], 0.0, atol=1e-4)
    assert np.max(np.abs(floor_z(nominal.theta_world_rad)[down])) > 1e-3
