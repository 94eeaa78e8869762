"""Sensor-frame profiles to a world-frame cloud with theta(t) (paper Eq. 5 and 8).

For a sensor point (X, Z) at rotation angle theta (Eq. 8)::

    x = X
    y = R0 theta + (R0 - R1) sin(theta) + sin(theta) Z
    z = R0 + (R0 - R1) cos(theta) + cos(theta) Z

Two ways to pick theta for a point: the paper's one theta per profile (at the profile's zenith
beam, the instant a per-profile theta describes) for all of its points, or per point, theta
interpolated at each beam's own time. The wheel turns while the mirror sweeps the 300 deg of a
profile (about 8.8 ms at 95 Hz), so the paper's way skews the ends of every profile by up to
``omega * 4.4 ms`` (0.028 rad at one turn per second); per point removes that skew.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from .config import DeviceConfig, ReconstructMode
from .model import Capture, Cloud, ThetaSeries, Trajectory
from .numerics import ProgressFn

PlaceFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class Placement(Protocol):
    """How a capture's beams become world points: what every model of the motion provides.

    Eq. 8 under theta (:class:`Eq8Placement`) and the slope-heading model
    (:class:`vilma_opt.slope.SlopeHeadingResult`, :class:`vilma_opt.slope.SlopeHeadingModel`)
    both satisfy it, so the cloud, the trajectory and the outputs need no fork per model.
    """

    @property
    def theta(self) -> ThetaSeries: ...  # the rotation angle at the profiles' instants

    def place_fn(self, chunk: Capture) -> PlaceFn: ...  # world points of one chunk's beams

    def trajectory(self) -> Trajectory: ...  # the sensor poses T_world_sensor at theta's instants

    def extra_outputs(
        self,
    ) -> dict[str, Callable[[Path], None]]: ...  # file name -> writer, the model's own files

    def report_sections(self) -> dict[str, Any]: ...  # the model's own sections of report.json


@dataclass(frozen=True, eq=False)
class Eq8Placement:
    """The paper's model: Eq. 8 under ``theta``, per point or per profile (``mode``)."""

    theta: ThetaSeries
    device: DeviceConfig
    mode: ReconstructMode = ReconstructMode.PER_POINT

    def place_fn(self, chunk: Capture) -> PlaceFn:
        return _eq8(chunk, self.theta, self.device, self.mode)

    def trajectory(self) -> Trajectory:
        return trajectory_from_theta(self.theta, self.device)

    def extra_outputs(self) -> dict[str, Callable[[Path], None]]:
        return {}  # theta.csv and trajectory.tum say it all

    def report_sections(self) -> dict[str, Any]:
        return {}


def place(
    capture: Capture,
    placement: Placement,
    *,
    first_profile: int = 0,
    chunk_profiles: int | None = None,
    progress: ProgressFn | None = None,
) -> Cloud:
    """Every valid beam of ``capture`` (or of one chunk of a longer capture whose first profile
    has index ``first_profile``) in the world frame under ``placement``."""
    return place_beams(
        capture,
        placement.place_fn(capture),
        first_profile=first_profile,
        chunk_profiles=chunk_profiles,
        progress=progress,
    )


def sensor_position_yz(
    theta_rad: np.ndarray, device: DeviceConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 5: the scanner's (y, z) on the contracted cycloid."""
    r0, offset = device.rolling_radius_m, device.sensor_offset_m
    return r0 * theta_rad + offset * np.sin(theta_rad), r0 + offset * np.cos(theta_rad)


def sensor_to_world(
    x_m: np.ndarray, z_m: np.ndarray, theta_rad: np.ndarray, device: DeviceConfig
) -> np.ndarray:
    """Eq. 8 for arrays of sensor-frame (X, Z) and their theta: (..., 3) world points.

    The same arithmetic as :func:`sensor_position_yz` plus the rotation, with each sine and
    cosine computed once and written straight into the output (this runs on every beam).
    """
    r0, offset = device.rolling_radius_m, device.sensor_offset_m
    th = np.asarray(theta_rad, dtype=np.float64)
    x_m, z_m = np.asarray(x_m, dtype=np.float64), np.asarray(z_m, dtype=np.float64)
    out = np.empty(np.broadcast_shapes(x_m.shape, z_m.shape, th.shape) + (3,))
    s, c = np.sin(th), np.cos(th)
    out[..., 0] = x_m
    y = out[..., 1]
    np.multiply(s, z_m, out=y)
    y += r0 * th + offset * s
    z = out[..., 2]
    np.multiply(c, z_m, out=z)
    z += r0 + offset * c
    return out


def reconstruct(
    capture: Capture,
    theta: ThetaSeries,
    device: DeviceConfig,
    mode: ReconstructMode = ReconstructMode.PAPER,
    *,
    chunk_profiles: int = 2048,
    progress: ProgressFn | None = None,
) -> Cloud:
    """Every valid beam of ``capture`` in the world frame (Eq. 8), in capture order.

    The cloud carries each point's own time, intensity, profile index (row of the capture) and
    beam index (column). Profiles are processed in chunks so memory stays bounded.
    """
    placement = Eq8Placement(theta, device, mode)
    return place(capture, placement, chunk_profiles=chunk_profiles, progress=progress)


def place_beams(
    capture: Capture,
    place: PlaceFn,
    *,
    first_profile: int = 0,
    chunk_profiles: int | None = None,
    progress: ProgressFn | None = None,
) -> Cloud:
    """Every valid beam of ``capture`` as a cloud, its world points from
    ``place(x_m, z_m, t_s, rows)``: sensor-frame X and Z, each beam's own time and its row in
    ``capture``. The one loop behind every :class:`Placement` (:func:`place`: Eq. 8 and the
    slope-heading model); ``capture`` may be a chunk of a longer capture whose first profile
    has index ``first_profile``."""
    n = capture.n_profiles
    step = chunk_profiles or max(n, 1)
    parts: list[Cloud] = []
    for a in range(0, n, step) if chunk_profiles else [0]:  # one chunk: its cloud, even empty
        b = min(a + step, n)
        valid = capture.valid[a:b]
        rows, cols = np.nonzero(valid)
        r = capture.range_m[a:b][valid]
        angle = capture.angle_rad[a:b][valid]
        t = capture.profile_t_s[a:b][rows] + capture.point_dt_s[a:b][valid].astype(np.float64)
        parts.append(
            Cloud(
                points_xyz=place(r * np.sin(angle), r * np.cos(angle), t, rows + a),
                t_s=t,
                intensity=capture.intensity[a:b][valid],
                profile_index=rows.astype(np.int64) + a + first_profile,
                beam_index=cols.astype(np.int32),
            )
        )
        if progress:
            progress(b, n)
    return parts[0] if len(parts) == 1 else Cloud.concatenate(parts)


def _eq8(
    capture: Capture, theta: ThetaSeries, device: DeviceConfig, mode: ReconstructMode
) -> PlaceFn:
    """Eq. 8 with theta per point (at each beam's time) or per profile (at its zenith beam)."""
    if ReconstructMode(mode) is ReconstructMode.PER_POINT:
        return lambda x, z, t, rows: sensor_to_world(x, z, theta.interpolate(t), device)
    zenith_theta = theta.interpolate(capture.zenith_t_s())
    return lambda x, z, t, rows: sensor_to_world(x, z, zenith_theta[rows], device)


def trajectory_from_theta(theta: ThetaSeries, device: DeviceConfig) -> Trajectory:
    """The scanner's poses T_world_sensor at theta's instants (Eq. 5).

    Position ``(0, R0 theta + (R0-R1) sin theta, R0 + (R0-R1) cos theta)``; orientation a rotation
    about x by ``-theta`` (the sensor's zenith Z maps to ``(0, sin theta, cos theta)``), as the
    quaternion ``(sin(-theta/2), 0, 0, cos(-theta/2))``.
    """
    th = theta.theta_rad
    y, z = sensor_position_yz(th, device)
    half = -0.5 * th
    zeros = np.zeros_like(th)
    return Trajectory(
        t_s=theta.t_s,
        positions_xyz=np.stack([zeros, y, z], axis=1),
        quat_xyzw=np.stack([np.sin(half), zeros, zeros, np.cos(half)], axis=1),
    )
