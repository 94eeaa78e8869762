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

A scanner mounted off the wheel's axes (:mod:`vilma_opt.model`, *Sensor frame*): its zenith
offset is in the angles already (:func:`~vilma_opt.model.usable_beams`); a scan plane turned by
psi about the zenith puts the return at ``(X cos psi, X sin psi, Z)`` in the wheel's frame, so
Eq. 8 becomes, with ``Y' = X sin psi``,

    x = X cos psi
    y = R0 theta + (R0 - R1) sin theta + sin(theta) Z + cos(theta) Y'
    z = R0 + (R0 - R1) cos theta + cos(theta) Z - sin(theta) Y'
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from .config import DeviceConfig, ReconstructMode
from .model import Capture, Cloud, ThetaSeries, Trajectory, usable_beams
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
    has index ``first_profile``) in the world frame under ``placement``.

    Eq. 8 per point, what ``refine`` places every beam with, runs as one compiled pass
    (:func:`vilma_opt._kernels.eq8_per_point`, the same floats as :func:`place_beams`).
    """
    if (
        isinstance(placement, Eq8Placement)
        and ReconstructMode(placement.mode) is ReconstructMode.PER_POINT
    ):
        return _place_per_point(
            capture, placement, first_profile, chunk_profiles=chunk_profiles, progress=progress
        )
    return place_beams(
        capture,
        placement.place_fn(capture),
        first_profile=first_profile,
        chunk_profiles=chunk_profiles,
        progress=progress,
    )


def _place_per_point(
    capture: Capture,
    placement: Eq8Placement,
    first_profile: int,
    *,
    chunk_profiles: int | None,
    progress: ProgressFn | None,
) -> Cloud:
    from ._kernels import eq8_per_point

    device = placement.device
    psi = math.radians(device.scan_plane_tilt_deg)

    def cloud_of(a: int, b: int) -> Cloud:
        xyz, t, intensity, rows, cols = eq8_per_point(
            capture,
            slice(a, b),
            placement.theta,
            device.rolling_radius_m,
            device.sensor_offset_m,
            psi,
        )
        rows += a + first_profile
        return Cloud(
            points_xyz=xyz, t_s=t, intensity=intensity, profile_index=rows, beam_index=cols
        )

    return _by_chunks(capture.n_profiles, chunk_profiles, progress, cloud_of)


def _by_chunks(
    n: int,
    chunk_profiles: int | None,
    progress: ProgressFn | None,
    cloud_of: Callable[[int, int], Cloud],
) -> Cloud:
    """``cloud_of(a, b)`` of profiles [a, b) in chunks of ``chunk_profiles`` (None: one chunk,
    its cloud even when empty), concatenated; ``progress(b, n)`` after each chunk."""
    step = chunk_profiles or max(n, 1)
    parts: list[Cloud] = []
    for a in range(0, n, step) if chunk_profiles else [0]:
        b = min(a + step, n)
        parts.append(cloud_of(a, b))
        if progress:
            progress(b, n)
    return parts[0] if len(parts) == 1 else Cloud.concatenate(parts)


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
    cosine computed once and written straight into the output (this runs on every beam). With
    ``device.scan_plane_tilt_deg`` psi the return leaves the plane x = X (the module's
    docstring); psi = 0 costs nothing.
    """
    r0, offset = device.rolling_radius_m, device.sensor_offset_m
    psi = math.radians(device.scan_plane_tilt_deg)
    th = np.asarray(theta_rad, dtype=np.float64)
    x_m, z_m = np.asarray(x_m, dtype=np.float64), np.asarray(z_m, dtype=np.float64)
    out = np.empty(np.broadcast_shapes(x_m.shape, z_m.shape, th.shape) + (3,))
    s, c = np.sin(th), np.cos(th)
    out[..., 0] = x_m if psi == 0 else math.cos(psi) * x_m
    y = out[..., 1]
    np.multiply(s, z_m, out=y)
    y += r0 * th + offset * s
    z = out[..., 2]
    np.multiply(c, z_m, out=z)
    z += r0 + offset * c
    if psi != 0:
        y_wheel = math.sin(psi) * x_m  # the wheel frame's Y of the return
        y += c * y_wheel
        z -= s * y_wheel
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
    return place(
        usable_beams(capture, device), placement, chunk_profiles=chunk_profiles, progress=progress
    )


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

    def cloud_of(a: int, b: int) -> Cloud:
        valid = capture.valid[a:b]
        rows, cols = np.nonzero(valid)
        r = capture.range_m[a:b][valid]
        angle = capture.angle_rad[a:b][valid]
        t = capture.profile_t_s[a:b][rows] + capture.point_dt_s[a:b][valid].astype(np.float64)
        return Cloud(
            points_xyz=place(r * np.sin(angle), r * np.cos(angle), t, rows + a),
            t_s=t,
            intensity=capture.intensity[a:b][valid],
            profile_index=rows.astype(np.int64) + a + first_profile,
            beam_index=cols.astype(np.int32),
        )

    return _by_chunks(capture.n_profiles, chunk_profiles, progress, cloud_of)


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
    quaternion ``(sin(-theta/2), 0, 0, cos(-theta/2))``. A scanner mounted off the wheel's axes
    turns by its mount after that: ``Rx(-theta) Rz(psi) Ry(delta)`` (the device's
    ``scan_plane_tilt_deg`` psi, ``zenith_offset_deg`` delta), the scanner's own frame, in which
    a return the file reports at angle a and range r is ``r (sin a, 0, cos a)``: the pose maps
    the file's points to the cloud's.
    """
    th = theta.theta_rad
    y, z = sensor_position_yz(th, device)
    half = -0.5 * th
    zeros = np.zeros_like(th)
    quat = np.stack([np.sin(half), zeros, zeros, np.cos(half)], axis=1)
    if device.zenith_offset_deg or device.scan_plane_tilt_deg:
        quat = _quat_product(quat, _mount_quat(device))
    return Trajectory(t_s=theta.t_s, positions_xyz=np.stack([zeros, y, z], axis=1), quat_xyzw=quat)


def _mount_quat(device: DeviceConfig) -> np.ndarray:
    """(4,) x, y, z, w of the mount's rotation Rz(psi) Ry(delta): the scanner's frame in the
    wheel's (its reported (sin a, 0, cos a) to the wheel's (sin(a+delta) cos psi,
    sin(a+delta) sin psi, cos(a+delta)))."""
    d = 0.5 * math.radians(device.zenith_offset_deg)
    p = 0.5 * math.radians(device.scan_plane_tilt_deg)
    z_turn = np.array([0.0, 0.0, math.sin(p), math.cos(p)])
    y_turn = np.array([0.0, math.sin(d), 0.0, math.cos(d)])
    return _quat_product(z_turn[None], y_turn)[0]


def _quat_product(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Hamilton products ``q r`` of (N, 4) and (4,) or (N, 4) quaternions in x, y, z, w order."""
    qx, qy, qz, qw = np.moveaxis(q, -1, 0)
    rx, ry, rz, rw = np.moveaxis(np.broadcast_to(r, q.shape), -1, 0)
    return np.stack(
        [
            qw * rx + qx * rw + qy * rz - qz * ry,
            qw * ry - qx * rz + qy * rw + qz * rx,
            qw * rz + qx * ry - qy * rx + qz * rw,
            qw * rw - qx * rx - qy * ry - qz * rz,
        ],
        axis=-1,
    )
