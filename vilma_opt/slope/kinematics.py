"""The slope-heading trajectory model: theta(t) plus slow states along the distance rolled.

The flat-floor model (paper Eq. 5 and 8) places a sensor-frame return (X, Z) at

    (X, R0 theta + (R0 - R1 + Z) sin theta, R0 + (R0 - R1 + Z) cos theta).

The wheel really rolls on a floor that slopes and turns. Rolling without slip ties the distance
``s = R0 theta`` (3D arc length of the contact) to theta *relative to the local floor*, which is
also what the floor shows the scanner; the world sees the wheel turned by the floor's pitch.
The model here keeps theta (one value per profile, floor-relative, as the 1-DoF refinement) and
adds five slow states, functions of s sampled on a uniform knot grid and interpolated linearly:

* ``pitch`` p(s): the floor frame's rotation about the wheel axis, in theta's sense (the world
  sees theta_world = theta + p; p > 0 rolling downhill);
* ``roll`` r(s): the axis' tilt on a cross slope;
* ``heading`` psi(s): the rolling direction's yaw from the start (counter-clockwise);
* ``lateral`` x(s) and ``elevation`` e(s): the contact point's world x and z, tied to the
  angles by the kinematics dx/ds = -sin(psi) cos(p), de/ds = -cos(r) sin(p) (soft constraints
  between knots in the problem, so every term stays local and the problem banded).

The floor frame is F = Rz(psi) Ry(r) Rx(-p); a return is at

    P = c(s) + Rz(psi) Ry(r) [ (0, R0 sin p, R0 cos p) + (X, W sin(theta + p), W cos(theta + p)) ],

W = R0 - R1 + Z, c(s) = (x(s), y(s), e(s)) with y(s) = s + integral of (cos psi cos p - 1) ds
(the along-track shortening by heading and slope, from the current states). With all five
states zero this is exactly Eq. 8. The sensor's pose is R_world_sensor = Rz(psi) Ry(r) Rx(-theta
- p), the simulator's convention (:mod:`vilma_opt.simulate.motion`).

The model takes the scan plane to contain the axle: a scanner's zenith offset is in the beams'
angles already (:func:`~vilma_opt.model.usable_beams`), a scan plane turned off the axle is
refused (:func:`check_mount`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import DeviceConfig
from ..errors import ConfigError
from ..model import ThetaSeries, Trajectory

STATE_NAMES = ("pitch", "roll", "heading", "lateral", "elevation")
PITCH, ROLL, HEADING, LATERAL, ELEVATION = range(5)
N_STATES = 5


def check_mount(device: DeviceConfig) -> None:
    """Raise :class:`ConfigError` for a scan plane turned off the axle, which this model does
    not place (its returns are (X, W) of the scan plane; the 1-DoF model's Eq. 8 does)."""
    if device.scan_plane_tilt_deg:
        raise ConfigError(
            "device.scan_plane_tilt_deg is applied by the 1-DoF model only; the slope-heading "
            f"model needs it 0 (it is {device.scan_plane_tilt_deg:g} deg): use refine.model = "
            "'theta'"
        )


@dataclass(frozen=True, eq=False)
class SlowStates:
    """The five slow states at knots ``s0_m + k * step_m`` (k = 0..K-1) of the distance rolled.

    ``values`` (K, 5): pitch, roll, heading (rad), lateral, elevation (m). ``origin_s_m``: the
    distance rolled at the capture's start, where heading, lateral and elevation are zero.
    ``sigma`` (K, 5): one-sigma uncertainty (Laplace approximation), when known.
    """

    s0_m: float
    step_m: float
    values: np.ndarray
    origin_s_m: float
    sigma: np.ndarray | None = None

    @property
    def n_knots(self) -> int:
        return int(self.values.shape[0])

    @property
    def knots_m(self) -> np.ndarray:
        return self.s0_m + self.step_m * np.arange(self.n_knots)

    def weights(self, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(k, a): a state at s is (1 - a) v[k] + a v[k + 1] (held beyond the grid's ends)."""
        u = (np.asarray(s_m, float) - self.s0_m) / self.step_m
        k = np.clip(np.floor(u).astype(np.int64), 0, self.n_knots - 2)
        a = np.clip(u - k, 0.0, 1.0)
        return k, a

    def at(self, s_m: np.ndarray) -> np.ndarray:
        """(N, 5) the states at distances s_m."""
        k, a = self.weights(s_m)
        return (1.0 - a)[:, None] * self.values[k] + a[:, None] * self.values[k + 1]

    def along_m(self, s_m: np.ndarray) -> np.ndarray:
        """y(s): the contact's world y (s shortened by heading and slope since the origin)."""
        v = self.values
        rate = np.cos(v[:, HEADING]) * np.cos(v[:, PITCH]) - np.sin(v[:, HEADING]) * np.sin(
            v[:, ROLL]
        ) * np.sin(v[:, PITCH])
        knots = self.knots_m
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1] - 2.0) * self.step_m)])
        at_origin = np.interp(self.origin_s_m, knots, cum)
        return np.asarray(s_m, float) + np.interp(s_m, knots, cum) - at_origin

    def with_values(self, values: np.ndarray, sigma: np.ndarray | None = None) -> SlowStates:
        return SlowStates(self.s0_m, self.step_m, np.asarray(values, float), self.origin_s_m, sigma)

    @staticmethod
    def zeros(s_lo_m: float, s_hi_m: float, step_m: float, origin_s_m: float) -> SlowStates:
        """A grid covering [s_lo, s_hi] with one knot of margin on each side, all states 0."""
        s0 = s_lo_m - step_m
        k = max(3, int(np.ceil((s_hi_m + step_m - s0) / step_m)) + 1)
        return SlowStates(s0, step_m, np.zeros((k, N_STATES)), origin_s_m)


def tangent(st: np.ndarray) -> np.ndarray:
    """(N, 3) the contact's direction of travel dc/ds for states ``st`` (N, 5)."""
    p, r, h = st[:, PITCH], st[:, ROLL], st[:, HEADING]
    sp, cp, sr, cr, sh, ch = np.sin(p), np.cos(p), np.sin(r), np.cos(r), np.sin(h), np.cos(h)
    # Rz(h) Ry(r) (0, cos p, -sin p)
    ux, uy, uz = -sr * sp, cp, -cr * sp
    return np.stack([ch * ux - sh * uy, sh * ux + ch * uy, uz], axis=1)


def world_points(
    x_m: np.ndarray,
    w_m: np.ndarray,
    theta: np.ndarray,
    st: np.ndarray,
    along_m: np.ndarray,
    r0_m: float,
    *,
    jacobian: bool = False,
):
    """World points of sensor-frame returns (X, W = R0 - R1 + Z) at floor-relative theta with
    slow states ``st`` (N, 5) and track y ``along_m``.

    With ``jacobian``: also (N, 3, 6) derivatives by (theta, pitch, roll, heading, lateral,
    elevation); the theta column includes the contact's motion R0 * dc/ds (s = R0 theta).
    """
    p, r, h = st[:, PITCH], st[:, ROLL], st[:, HEADING]
    tw = theta + p
    sp, cp, sr, cr, sh, ch = np.sin(p), np.cos(p), np.sin(r), np.cos(r), np.sin(h), np.cos(h)
    st_w, ct_w = np.sin(tw), np.cos(tw)
    vx = x_m
    vy = r0_m * sp + w_m * st_w
    vz = r0_m * cp + w_m * ct_w
    ux = cr * vx + sr * vz
    uy = vy
    uz = -sr * vx + cr * vz
    out = np.empty((np.size(theta), 3))
    out[:, 0] = st[:, LATERAL] + ch * ux - sh * uy
    out[:, 1] = along_m + sh * ux + ch * uy
    out[:, 2] = st[:, ELEVATION] + uz
    if not jacobian:
        return out
    J = np.zeros((out.shape[0], 3, 6))

    def rot(dvx, dvy, dvz):  # Rz(h) Ry(r) applied to a derivative of v
        dux = cr * dvx + sr * dvz
        duz = -sr * dvx + cr * dvz
        return np.stack([ch * dux - sh * dvy, sh * dux + ch * dvy, duz], axis=1)

    zero = np.zeros_like(theta)
    J[:, :, 0] = rot(zero, w_m * ct_w, -w_m * st_w) + r0_m * tangent(st)
    J[:, :, 1] = rot(zero, r0_m * cp + w_m * ct_w, -r0_m * sp - w_m * st_w)
    dux_r = -sr * vx + cr * vz
    duz_r = -cr * vx - sr * vz
    J[:, :, 2] = np.stack([ch * dux_r, sh * dux_r, duz_r], axis=1)
    J[:, :, 3] = np.stack([-sh * ux - ch * uy, ch * ux - sh * uy, zero], axis=1)
    J[:, 0, 4] = 1.0
    J[:, 2, 5] = 1.0
    return out, J


@dataclass(frozen=True, eq=False)
class SlopeHeadingModel:
    """theta at the profile instants and the slow states: everything the cloud needs."""

    theta: ThetaSeries  # floor-relative, one per profile (at its zenith instant)
    states: SlowStates
    r0_m: float
    sensor_offset_m: float
    # the device's zenith offset: in the beams' angles already, and in the poses' orientation
    zenith_offset_rad: float = 0.0

    @staticmethod
    def of(theta: ThetaSeries, states: SlowStates, device: DeviceConfig) -> SlopeHeadingModel:
        check_mount(device)
        return SlopeHeadingModel(
            theta,
            states,
            device.rolling_radius_m,
            device.sensor_offset_m,
            math.radians(device.zenith_offset_deg),
        )

    def s_at(self, t_s: np.ndarray) -> np.ndarray:
        return self.r0_m * self.theta.interpolate(t_s)

    def points(self, x_m: np.ndarray, z_m: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """(N, 3) world points of sensor-frame (X, Z) recorded at t_s (per-point theta)."""
        th = self.theta.interpolate(t_s)
        s = self.r0_m * th
        st = self.states.at(s)
        return world_points(
            np.asarray(x_m, float),
            self.sensor_offset_m + np.asarray(z_m, float),
            th,
            st,
            self.states.along_m(s),
            self.r0_m,
        )

    def place_fn(self, chunk=None):
        """The :class:`~vilma_opt.reconstruct.Placement` protocol: every beam at its own time."""
        return lambda x, z, t, rows: self.points(x, z, t)

    def extra_outputs(self) -> dict:
        return {}  # the states came from a file; nothing of the model's own to write

    def report_sections(self) -> dict:
        return {}

    def trajectory(self, t_s: np.ndarray | None = None) -> Trajectory:
        """Sensor poses T_world_sensor (TUM convention) at ``t_s`` (default: theta's instants)."""
        from scipy.spatial.transform import Rotation

        t = self.theta.t_s if t_s is None else np.asarray(t_s, float)
        th = self.theta.interpolate(t)
        s = self.r0_m * th
        st = self.states.at(s)
        pos = world_points(
            np.zeros_like(th),
            np.full_like(th, self.sensor_offset_m),
            th,
            st,
            self.states.along_m(s),
            self.r0_m,
        )
        euler = np.column_stack([st[:, HEADING], st[:, ROLL], -(th + st[:, PITCH])])
        pose = Rotation.from_euler("ZYX", euler)
        if self.zenith_offset_rad:  # the scanner's own frame, as Eq. 8's trajectory
            pose = pose * Rotation.from_euler("y", self.zenith_offset_rad)
        q = pose.as_quat()
        flip = np.concatenate([[False], np.einsum("ij,ij->i", q[1:], q[:-1]) < 0])
        q = q * np.where(np.logical_xor.accumulate(flip), -1.0, 1.0)[:, None]
        return Trajectory(t_s=t, positions_xyz=pos, quat_xyzw=q)
