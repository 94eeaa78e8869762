"""Analytic VILMA captures: exact ray-plane intersections in a box corridor.

Independent of :mod:`vilma_opt.simulate` on purpose: it is the project's cross-check of the
simulator's habits, so it shares nothing with it but the conventions of :mod:`vilma_opt.model`.

Geometry (the paper's Eq. 5 in the *floor frame*, whose z axis is the floor's normal):
the sensor sits at ``(x0, R0*theta + (R0-R1) sin theta, R0 + (R0-R1) cos theta)`` and a beam of
angle ``a`` points along ``sin(a) x + cos(a) (0, sin theta, cos theta)``. The scene is a box:
floor ``z = 0``, a ceiling parallel to it, side walls ``x = +-half_width``, and optional end walls
that are vertical in the *world*. A floor tilted by ``slope_rad`` about x is modelled by rotating
the world into the floor frame, so the end walls lean by the slope there; the theta the wheel
rolls through is the floor frame's. Each beam is traced at its own time with the true theta of that
instant (beams ``i = 0..n-1`` at ``i * (fov/360) / (rate * n)`` after the profile's start, angles
at bin centres over ``[-fov/2, fov/2]``, as in :mod:`vilma_opt.testing.random_data`).

Device errors (``device_error``, :class:`~vilma_opt.config.simulate.SimDeviceErrorConfig`, as
in the simulator): the beams are traced with the true device, ``device`` plus the errors; a
beam reported at ``a`` then points along ``sin(a + delta) cos(psi) x + sin(a + delta) sin(psi)
(0, cos theta, -sin theta) + cos(a + delta) (0, sin theta, cos theta)`` (the device's mounting
angles delta and psi), while the capture keeps the nominal angles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vilma_opt.config import DeviceConfig
from vilma_opt.config.simulate import SimDeviceErrorConfig, true_device
from vilma_opt.model import Capture, ThetaSeries


@dataclass(frozen=True)
class Motion:
    """theta(t) = phi(t) + mass_wobble * sin(phi(t)) + theta0, with phi' piecewise linear.

    ``knots`` are (t_s, omega_rad_s) points of the base speed phi'; before the first knot and after
    the last the speed is held. ``mass_wobble`` in [0, 1) models an off-centre mass (the wheel
    speeds up and slows down within each turn) while keeping theta non-decreasing.
    """

    knots: tuple[tuple[float, float], ...]
    mass_wobble: float = 0.0
    theta0_rad: float = 0.0

    def __post_init__(self) -> None:
        t = np.array([k[0] for k in self.knots], float)
        w = np.array([k[1] for k in self.knots], float)
        if np.any(np.diff(t) <= 0) or np.any(w < 0) or not 0 <= self.mass_wobble < 1:
            raise ValueError("knots need increasing times and speeds >= 0; wobble in [0, 1)")

    def _phi(self, t_s: np.ndarray) -> np.ndarray:
        t_k = np.array([k[0] for k in self.knots], float)
        w_k = np.array([k[1] for k in self.knots], float)
        # phi at the knots: trapezoids are exact for a piecewise-linear speed.
        phi_k = np.concatenate([[0.0], np.cumsum(0.5 * (w_k[1:] + w_k[:-1]) * np.diff(t_k))])
        t = np.asarray(t_s, float)
        out = np.empty_like(t)
        before, after = t < t_k[0], t >= t_k[-1]
        out[before] = w_k[0] * (t[before] - t_k[0])
        out[after] = phi_k[-1] + w_k[-1] * (t[after] - t_k[-1])
        mid = ~(before | after)
        j = np.clip(np.searchsorted(t_k, t[mid], side="right") - 1, 0, len(t_k) - 2)
        dt = t[mid] - t_k[j]
        accel = (w_k[j + 1] - w_k[j]) / (t_k[j + 1] - t_k[j])
        out[mid] = phi_k[j] + w_k[j] * dt + 0.5 * accel * dt**2
        return out

    def theta(self, t_s: np.ndarray) -> np.ndarray:
        phi = self._phi(np.asarray(t_s, float))
        return self.theta0_rad + phi + self.mass_wobble * np.sin(phi)

    def truth(self, t0_s: float, t1_s: float, rate_hz: float = 20_000.0) -> ThetaSeries:
        t = np.arange(t0_s, t1_s, 1.0 / rate_hz)
        return ThetaSeries(t_s=t, theta_rad=self.theta(t))


def constant_speed(turns_per_s: float, theta0_rad: float = 0.0) -> Motion:
    w = 2 * math.pi * turns_per_s
    return Motion(knots=((0.0, w), (1.0, w)), theta0_rad=theta0_rad)


def pushed_motion(*, wobble: float = 0.25) -> Motion:
    """At rest, a push, slowing down, a second push, slowing to a stop, at rest (about 3 turns)."""
    return Motion(
        knots=(
            (0.0, 0.0),
            (0.4, 0.0),
            (0.7, 6.0),  # push
            (3.2, 3.5),  # friction
            (3.5, 6.5),  # second push
            (6.8, 0.0),  # rolls to a stop
            (7.5, 0.0),
        ),
        mass_wobble=wobble,
    )


@dataclass(frozen=True)
class Corridor:
    """A box corridor in the floor frame; end walls vertical in the world (see module doc)."""

    half_width_m: float = 1.1
    ceiling_m: float = 2.5
    start_wall_y_m: float | None = -4.0
    end_wall_y_m: float | None = 14.0
    slope_rad: float = 0.0  # floor tilt about x (rising with y); 0 for a flat floor
    sensor_x_m: float = 0.15  # the wheel's track, off the centre line

    def planes(self) -> list[tuple[np.ndarray, float, float]]:
        """(unit normal n, offset c, intensity): the plane n . p = c in the floor frame."""
        s, c = math.sin(self.slope_rad), math.cos(self.slope_rad)
        # A world-vertical wall y_w = Y has, in the floor frame, normal R^T (0, 1, 0).
        wall_n = np.array([0.0, c, -s])
        out = [
            (np.array([0.0, 0.0, 1.0]), 0.0, 0.3),
            (np.array([0.0, 0.0, 1.0]), self.ceiling_m, 0.5),
            (np.array([1.0, 0.0, 0.0]), self.half_width_m, 0.7),
            (np.array([1.0, 0.0, 0.0]), -self.half_width_m, 0.8),
        ]
        for y in (self.start_wall_y_m, self.end_wall_y_m):
            if y is not None:
                out.append((wall_n, y, 0.9))
        return out

    def floor_to_world(self, points: np.ndarray) -> np.ndarray:
        """Rotate floor-frame points into the world (z up)."""
        s, c = math.sin(self.slope_rad), math.cos(self.slope_rad)
        y, z = points[..., 1], points[..., 2]
        return np.stack([points[..., 0], c * y - s * z, s * y + c * z], axis=-1)


# A wider, higher corridor with a 3 % floor slope and the wheel 0.8 m off the centre line: the
# tests' and benchmarks' "sloped car park" (vilma_opt.testing: shared synthetic data).
SLOPED_CAR_PARK = Corridor(
    half_width_m=3.0,
    ceiling_m=2.7,
    start_wall_y_m=-6.0,
    end_wall_y_m=20.0,
    slope_rad=0.03,
    sensor_x_m=-0.8,
)


@dataclass(frozen=True)
class AnalyticCapture:
    capture: Capture
    motion: Motion
    corridor: Corridor
    device: DeviceConfig
    beam_theta_rad: np.ndarray = field(repr=False)  # (P, B) true theta at every beam
    true_device: DeviceConfig  # what was traced: ``device`` plus the device error

    def truth(self) -> ThetaSeries:
        return self.motion.truth(self.capture.profile_t_s[0] - 0.05, self.capture.duration_s + 0.05)

    def truth_at(self, t_s: np.ndarray) -> np.ndarray:
        return self.motion.theta(t_s)


def small_device(beams: int = 1201, **changes) -> DeviceConfig:
    """The paper's wheel with fewer beams, and R2 equal to this geometry's upright down-channel
    minimum.

    R2 is a measured property of a device; for the paper's R0, R1 and a 300 deg field of view the
    geometry gives (2 R0 - R1) / cos(30 deg) = 0.4277 m, not the paper's rounded 0.42 m.
    """
    base = DeviceConfig(beams_per_profile=beams, **changes)
    edge = base.field_of_view_deg / 2 * (1 - 1 / base.beams_per_profile)  # outermost bin centre
    r2 = (2 * base.rolling_radius_m - base.ptf_floor_distance_m) / abs(math.cos(math.radians(edge)))
    values = base.model_dump() | {"upright_down_channel_distance_m": round(r2, 6)} | changes
    return DeviceConfig(**values)


def device_sets(device: DeviceConfig) -> tuple[str, ...]:
    """The CLI's ``--set`` options that make the default config this :func:`small_device`."""
    return (
        "--set",
        f"device.upright_down_channel_distance_m={device.upright_down_channel_distance_m}",
        "--set",
        f"device.beams_per_profile={device.beams_per_profile}",
    )


def analytic_capture(
    motion: Motion,
    duration_s: float,
    *,
    device: DeviceConfig | None = None,
    corridor: Corridor | None = None,
    noise_m: float = 0.0,
    instantaneous: bool = False,
    seed: int = 0,
    chunk_profiles: int = 256,
    profiles: slice | None = None,
    device_error: SimDeviceErrorConfig | None = None,
) -> AnalyticCapture:
    """Trace every beam of ``duration_s`` of rolling; ``instantaneous`` records a profile at once.

    ``profiles``: only these profiles of the capture (a window, for captures generated chunk by
    chunk); their noise then depends only on ``seed`` and each profile's index, so any split into
    windows gives the same beams. ``device_error``: trace with ``device`` plus it (module
    docstring); the capture's angles stay nominal.
    """
    device = device or small_device()
    traced = true_device(device, device_error) if device_error is not None else device
    corridor = corridor or Corridor()
    rate, n = device.profile_rate_hz, device.beams_per_profile
    fov = math.radians(device.field_of_view_deg)
    angles = -fov / 2 + (np.arange(n) + 0.5) * fov / n
    dt = (
        np.zeros(n)
        if instantaneous
        else np.arange(n) * (device.field_of_view_deg / 360) / (rate * n)
    )
    profile_t = np.arange(round(duration_s * rate)) / rate
    rows = np.arange(profile_t.size)
    if profiles is not None:
        rows = rows[profiles]
        profile_t = profile_t[profiles]
    rng = np.random.default_rng(seed)
    r0, off = traced.rolling_radius_m, traced.sensor_offset_m
    delta, psi = math.radians(traced.zenith_offset_deg), math.radians(traced.scan_plane_tilt_deg)
    planes = corridor.planes()
    ranges, intens, thetas = [], [], []
    for start in range(0, profile_t.size, chunk_profiles):
        t = profile_t[start : start + chunk_profiles, None] + dt[None, :]
        th = motion.theta(t)
        sin_th, cos_th = np.sin(th), np.cos(th)
        # sensor position and beam direction by component (no (P, B, 3) stacks: this generator
        # also feeds the hour-long streaming benchmark)
        sx, sy, sz = corridor.sensor_x_m, r0 * th + off * sin_th, r0 + off * cos_th
        sa, ca = np.sin(angles + delta)[None, :], np.cos(angles + delta)[None, :]
        ux, uy, uz = sa, ca * sin_th, ca * cos_th
        if psi:  # the sensor's Y, (0, cos theta, -sin theta), takes sin(psi) of the beam
            ux = sa * math.cos(psi)
            uy = uy + sa * math.sin(psi) * cos_th
            uz = uz - sa * math.sin(psi) * sin_th
        best = np.full(th.shape, np.inf)
        best_i = np.zeros(th.shape, np.float32)
        for normal, c, value in planes:
            nx, ny, nz = (float(v) for v in normal)
            nu = nx * ux + ny * uy + nz * uz
            with np.errstate(divide="ignore", invalid="ignore"):
                dist = (c - (nx * sx + ny * sy + nz * sz)) / nu
            closer = (dist > 0) & (dist < best)
            best = np.where(closer, dist, best)
            best_i = np.where(closer, np.float32(value), best_i)
        ranges.append(best)
        intens.append(best_i)
        thetas.append(th)
    r = np.concatenate(ranges)
    if noise_m > 0 and profiles is not None:
        r = r + np.stack([np.random.default_rng([seed, k]).normal(0.0, noise_m, n) for k in rows])
    elif noise_m > 0:
        r = r + rng.normal(0.0, noise_m, r.shape)
    valid = np.isfinite(r) & (r >= device.min_range_m) & (r <= device.max_range_m)
    shape = r.shape
    capture = Capture(
        profile_t_s=profile_t,
        angle_rad=np.broadcast_to(angles, shape),
        range_m=np.where(valid, r, np.nan),
        intensity=np.concatenate(intens),
        valid=valid,
        point_dt_s=np.broadcast_to(dt, shape),
        source="analytic corridor",
    )
    return AnalyticCapture(capture, motion, corridor, device, np.concatenate(thetas), traced)
