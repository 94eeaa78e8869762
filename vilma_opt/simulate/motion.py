"""The wheel's motion: where it rolls (the path on the floor) and how fast (an ODE for theta).

Geometry (the contact track). The contact point moves along the floor with a slowly drifting
heading; ``u`` is its horizontal arc length from the world origin. At each point of the track
the floor frame has the floor normal ``n``, the wheel axis ``a`` (horizontal part perpendicular
to the heading, lying in the floor's tangent plane) and the forward tangent ``t = n x a``. The
wheel centre sits ``R0`` along ``n``; the sensor sits ``R0 - R1`` from the centre along its
zenith (paper Eq. 5). The world pose of the sensor is

    R_world_sensor = Rz(heading) Ry(roll) Rx(-theta_world)

where ``roll`` is the axis' tilt on a cross slope and ``theta_world`` the sensor zenith's angle
from the vertical about the axis (on a flat floor without heading this is Eq. 5's theta and the
TUM quaternion is ``(sin(-theta/2), 0, 0, cos(-theta/2))``).

Rolling without slip. The floor frame itself is turned about the axis by ``tilt`` (the floor
normal's angle from the vertical, in the sense theta grows: negative going uphill). The wheel's
rotation *relative to the floor frame*, ``theta_floor = theta_world - tilt``, is what no-slip
rolling ties to the distance: the contact point's 3D arc length is ``S = R0 * theta_floor``
(for a wheel rolling over a hill of radius rho, S = rho*phi while theta_world = (rho + R0)/R0 *
phi, and the tangent turns by phi, so S = R0 (theta_world - phi)). ``theta_floor`` is also what
the scanner measures intrinsically: the zenith's angle from the floor normal.

Dynamics. One generalised coordinate, ``q = theta_floor`` (rolled angle). The kinetic energy of
the balanced wheel (mass M, inertia k M R0^2) plus an off-centre point mass m at radius r_m and
angle beta from the zenith is ``T = J(q) qdot^2 / 2`` with

    J(q) = (M + m) R0^2 + k M R0^2 + m r_m^2 + 2 m R0 r_m cos(q + beta)

(the centre moves at R0 qdot along the tangent; the floor's curvature radius is taken as large
against R0). The potential is ``V = g [(M + m) z_centre(q) + m r_m cos(theta_world + beta)]``.
Lagrange's equation with the generalised forces of the pushes (force pulses at the axle, along
the path), Coulomb rolling resistance ``Crr N R0`` and viscous drag gives

    J qddot + J'(q) qdot^2 / 2 = F_push(t) R0 - Crr N R0 - c_v R0^2 qdot - dV/dq.

The rolling resistance only opposes motion: when qdot reaches 0 the wheel rests (theta
constant; it never rolls backwards, as the paper's monotone theta assumes) until the drive
(push plus gravity) exceeds the static limit ``Crr N R0`` again. Slip events break the no-slip
tie for an interval: a ``skid`` holds theta while the wheel moves on, a ``spin`` moves theta while
the wheel stays.

Brakes (``brake_times_s``, ``brake_durations_s``): the operator stops the wheel at whatever phase
it has and holds it. While a brake acts, a Coulomb force of up to ``brake_force_N`` at the
contact opposes the motion (generalised force ``F_brake R0``, added to the rolling resistance):
it decelerates the wheel to rest within a fraction of a second (400 N: about 90 rad/s^2) and
raises the static limit to ``(Crr N + F_brake) R0``, which holds it. After the window the wheel
rests until gravity (the off-centre mass) or the next push starts it, as above.
:func:`brake_time_for_phase` finds a brake time at which the wheel comes to rest at a chosen
phase (e.g. ``theta_floor = pi/2``: both channels parallel to the floor, which is then out of
the paper's view).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import DeviceConfig, SimMotionConfig, SlipKind
from ..model import ThetaSeries, Trajectory
from .scene import Floor

GRAVITY_M_S2 = 9.81
_PATH_STEP_M = 0.02
_REST_SEARCH_STEP_S = 1e-3


# ------------------------------------------------------------------------------------ path


@dataclass(frozen=True, eq=False)
class PathTable:
    """The contact track sampled every ``_PATH_STEP_M`` of horizontal arc length (N samples)."""

    u_m: np.ndarray  # (N,) horizontal arc length of the contact point from the origin
    rolled_rad: np.ndarray  # (N,) 3D arc length / R0: theta_floor reached there without slip
    contact_xyz: np.ndarray  # (N, 3)
    centre_xyz: np.ndarray  # (N, 3) wheel axis centre
    heading_rad: np.ndarray  # (N,) yaw of the rolling direction, 0 = +y, counter-clockwise
    roll_rad: np.ndarray  # (N,) tilt of the axis (cross slope)
    tilt_rad: np.ndarray  # (N,) floor normal's angle about the axis, theta's sense

    def at(self, rolled_rad: np.ndarray, name: str) -> np.ndarray:
        """Linear interpolation of a per-sample array at rolled angles."""
        values = getattr(self, name)
        if values.ndim == 1:
            return np.interp(rolled_rad, self.rolled_rad, values)
        return np.column_stack(
            [np.interp(rolled_rad, self.rolled_rad, values[:, k]) for k in range(3)]
        )


def heading_drift(u_m: np.ndarray, drift_m_per_10m: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth random heading psi(u), psi(0) = 0, scaled to the paper's lateral drift measure.

    A sum of sinusoids with wavelengths 10..60 m; scaled so that over the first 30 m the worst
    lateral offset from the start line per 10 m travelled, ``max |x(u)| * 10 / max(u, 10)``,
    equals ``drift_m_per_10m`` (paper Sec. 4: within 0.1 m per 10 m).
    """
    k = 8
    wavelength = np.exp(rng.uniform(np.log(10.0), np.log(60.0), k))
    phase = rng.uniform(0, 2 * np.pi, k)
    amp = rng.standard_normal(k) * wavelength / 60.0
    if drift_m_per_10m == 0.0:
        return np.zeros_like(u_m)

    def raw(u: np.ndarray) -> np.ndarray:
        arg = 2 * np.pi * u[:, None] / wavelength + phase
        return (amp * (np.sin(arg) - np.sin(phase))).sum(axis=1)

    probe = np.arange(0.0, 30.0 + _PATH_STEP_M, _PATH_STEP_M)
    lateral = np.concatenate(
        [[0.0], np.cumsum(0.5 * (raw(probe)[1:] + raw(probe)[:-1]) * _PATH_STEP_M)]
    )
    measure = float(np.max(np.abs(lateral) * 10.0 / np.maximum(probe, 10.0)))
    if measure < 1e-12:
        return np.zeros_like(u_m)
    return raw(u_m) * (drift_m_per_10m / measure)


def _integrate_track(u: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    du = np.diff(u)
    dx = -np.sin(heading)
    dy = np.cos(heading)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (dx[1:] + dx[:-1]) * du)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (dy[1:] + dy[:-1]) * du)])
    return x, y


def build_path(
    floor: Floor,
    device: DeviceConfig,
    cfg: SimMotionConfig,
    rng: np.random.Generator,
    length_m: float,
) -> PathTable:
    """The contact track from the origin, ``length_m`` of horizontal arc length long.

    The heading is the random drift plus cross-slope steering (a wheel on a cross slope turns
    downhill); the two are coupled through the floor, so the track is found by fixed-point
    iteration (the coupling is weak: three passes change it by far less than a millimetre).
    """
    r0 = device.rolling_radius_m
    u = np.arange(0.0, length_m + _PATH_STEP_M, _PATH_STEP_M)
    drift = heading_drift(u, cfg.heading_drift_m_per_10m, rng)
    heading = drift
    for _ in range(4 if cfg.cross_slope_steering_per_m else 1):
        x, y = _integrate_track(u, heading)
        gx, gy = floor.gradient(x, y)
        # Rise per metre towards the wheel's axis direction (+x at heading 0: the right).
        cross = gx * np.cos(heading) + gy * np.sin(heading)
        steer = cfg.cross_slope_steering_per_m * np.arctan(cross)
        turned = np.concatenate([[0.0], np.cumsum(0.5 * (steer[1:] + steer[:-1]) * np.diff(u))])
        heading = drift + turned
    x, y = _integrate_track(u, heading)
    contact = np.column_stack([x, y, floor.height_m(x, y)])
    n = floor.normal(x, y)
    forward = np.column_stack([-np.sin(heading), np.cos(heading), np.zeros_like(heading)])
    axis = np.cross(forward, n)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    yaw = np.arctan2(axis[:, 1], axis[:, 0])
    roll = -np.arcsin(np.clip(axis[:, 2], -1.0, 1.0))
    # Floor normal in the frame Rz(yaw) Ry(roll): it lies in that frame's y-z plane.
    c, s = np.cos(yaw), np.sin(yaw)
    n1x, n1y = c * n[:, 0] + s * n[:, 1], -s * n[:, 0] + c * n[:, 1]
    cr, sr = np.cos(roll), np.sin(roll)
    mz = sr * n1x + cr * n[:, 2]
    tilt = np.arctan2(n1y, mz)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(contact, axis=0), axis=1))])
    return PathTable(
        u_m=u,
        rolled_rad=arc / r0,
        contact_xyz=contact,
        centre_xyz=contact + r0 * n,
        heading_rad=yaw,
        roll_rad=roll,
        tilt_rad=tilt,
    )


# -------------------------------------------------------------------------------- dynamics


@dataclass(frozen=True)
class _Segment:
    t0_s: float
    t1_s: float
    solution: object | None  # scipy OdeSolution while rolling, None while resting
    rest_q: float = 0.0


class _Dynamics:
    """Right-hand side and rest test of the wheel's equation of motion (module docstring)."""

    def __init__(self, path: PathTable, device: DeviceConfig, cfg: SimMotionConfig):
        self.r0 = device.rolling_radius_m
        self.cfg = cfg
        m, M = cfg.imbalance_mass_kg, cfg.wheel_mass_kg
        self.m, self.mt = m, M + m
        self.mr = m * cfg.imbalance_radius_m
        self.beta = math.radians(cfg.imbalance_angle_deg)
        self.j0 = (
            self.mt * self.r0**2
            + cfg.inertia_ratio * M * self.r0**2
            + m * cfg.imbalance_radius_m**2
        )
        # The RHS runs per scalar step: resample onto a uniform q grid for O(1) lookups.
        self.dq = _PATH_STEP_M / self.r0
        q = np.arange(0.0, path.rolled_rad[-1], self.dq)
        dzc_dq = np.gradient(path.centre_xyz[:, 2], path.rolled_rad)
        normal_z = np.cos(path.tilt_rad) * np.cos(path.roll_rad)
        self.tilt = np.interp(q, path.rolled_rad, path.tilt_rad).tolist()
        self.dzc_dq = np.interp(q, path.rolled_rad, dzc_dq).tolist()
        self.n_force = (self.mt * GRAVITY_M_S2 * np.interp(q, path.rolled_rad, normal_z)).tolist()
        self.n_grid = len(q)
        times = np.asarray(cfg.push_times_s, float)
        impulses = (
            np.broadcast_to(np.asarray(cfg.push_impulses_N_s, float), times.shape)
            if times.size
            else times
        )
        self.push_t, self.push_j = times, impulses
        self.pushes = list(zip(times.tolist(), impulses.tolist()))
        b_times = list(cfg.brake_times_s)
        b_durations = (
            list(cfg.brake_durations_s) * len(b_times)
            if len(cfg.brake_durations_s) == 1
            else list(cfg.brake_durations_s)
        )
        self.brakes = [(t0, t0 + d) for t0, d in zip(b_times, b_durations)]
        self.brake_torque = cfg.brake_force_N * self.r0

    def braking(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.brakes)

    def brake_limit(self, t: np.ndarray) -> np.ndarray:
        """The brakes' share of the static resistance limit at each instant (N m)."""
        on = np.zeros(np.shape(t), bool)
        for a, b in self.brakes:
            on |= (t >= a) & (t < b)
        return np.where(on, self.brake_torque, 0.0)

    def breakpoints(self, *, pushes: bool) -> list[float]:
        """Instants where the right-hand side jumps (brake edges), optionally the push edges."""
        edges = {x for window in self.brakes for x in window}
        if pushes:
            T = self.cfg.push_duration_s
            edges |= {x for t0 in self.push_t.tolist() for x in (t0, t0 + T)}
        return sorted(edges)

    def push_force(self, t: np.ndarray | float) -> np.ndarray:
        """Raised-cosine force pulses (newtons), each integrating to its impulse."""
        t = np.atleast_1d(np.asarray(t, float))
        T = self.cfg.push_duration_s
        f = np.zeros_like(t)
        for t0, j in zip(self.push_t, self.push_j):
            phase = (t - t0) / T
            inside = (phase >= 0) & (phase <= 1)
            f += np.where(inside, j / T * (1.0 - np.cos(2 * np.pi * phase)), 0.0)
        return f

    def _lookup(self, table: list[float], q: float) -> float:
        x = q / self.dq
        i = min(max(int(x), 0), self.n_grid - 2)
        f = min(max(x - i, 0.0), 1.0)
        return table[i] + f * (table[i + 1] - table[i])

    def _push_scalar(self, t: float) -> float:
        T = self.cfg.push_duration_s
        f = 0.0
        for t0, j in self.pushes:
            if t0 <= t <= t0 + T:
                f += j / T * (1.0 - math.cos(2 * math.pi * (t - t0) / T))
        return f

    def _terms(self, q: float) -> tuple[float, float]:
        """(dV/dq, static resistance limit) at rolled angle q."""
        tilt = self._lookup(self.tilt, q)
        dzc = self._lookup(self.dzc_dq, q)
        dv = GRAVITY_M_S2 * (self.mt * dzc - self.mr * math.sin(q + tilt + self.beta))
        limit = self.cfg.rolling_resistance * self._lookup(self.n_force, q) * self.r0
        return dv, limit

    def rhs(self, t: float, y: np.ndarray, braking: bool = False) -> list[float]:
        """(q', w') while rolling; ``braking``: a brake acts (constant over an integration piece,
        so that no step sees the force switch at its end)."""
        q, w = float(y[0]), float(y[1])
        dv, resist = self._terms(q)
        if braking:
            resist += self.brake_torque
        J = self.j0 + 2 * self.mr * self.r0 * math.cos(q + self.beta)
        dJ = -2 * self.mr * self.r0 * math.sin(q + self.beta)
        force = self._push_scalar(t) * self.r0
        drag = self.cfg.viscous_drag_N_s_per_m * self.r0**2 * w
        return [w, (force - resist - drag - dv - 0.5 * dJ * w * w) / J]

    def start_time(self, t_from: float, t_end: float, q: float) -> float | None:
        """First instant >= t_from at which the drive overcomes the static resistance at q.

        The drive is gravity plus the pushes; the limit is the rolling resistance plus any
        brake acting then (so a brake's end can be the instant gravity starts the wheel).
        """
        dv, limit = self._terms(q)
        if not self.brakes:
            if -dv > limit:
                return t_from
            windows = [(t0, t0 + self.cfg.push_duration_s) for t0 in self.push_t]
            for a, b in windows:
                if b < t_from or a > t_end:
                    continue
                t = np.arange(max(a, t_from), min(b, t_end), _REST_SEARCH_STEP_S)
                go = self.push_force(t) * self.r0 - dv > limit
                if go.any():
                    return float(t[int(np.argmax(go))])
            return None
        T = self.cfg.push_duration_s
        candidates = [np.array([t_from])]
        candidates += [np.array([b]) for _, b in self.brakes if t_from < b < t_end]
        for t0 in self.push_t.tolist():
            if t0 + T >= t_from and t0 <= t_end:
                grid = np.arange(max(t0, t_from), min(t0 + T, t_end), _REST_SEARCH_STEP_S)
                candidates.append(grid)
        t = np.concatenate(candidates)
        go = self.push_force(t) * self.r0 - dv > limit + self.brake_limit(t)
        return float(t[go].min()) if go.any() else None


def _integrate(dyn: _Dynamics, q0: float, t_end: float, *, fast: bool = False) -> list[_Segment]:
    """Rest and rolling segments over [0, t_end].

    Rolling stretches are integrated piecewise between the right-hand side's jumps (brake
    edges). ``fast`` trades accuracy for speed (tolerance 1e-7 instead of 1e-10, long steps,
    also split at the push edges so that no step jumps over a push): for planning captures, where
    theta to milliradians is plenty; the simulation itself always runs the exact path.
    """
    from scipy.integrate import solve_ivp

    def stopped(t: float, y: np.ndarray, *args: object) -> float:
        return y[1]

    stopped.terminal = True  # type: ignore[attr-defined]
    stopped.direction = -1  # type: ignore[attr-defined]
    if fast:
        options = {"max_step": 0.25, "rtol": 1e-7, "atol": 1e-9}
    else:
        max_step = min(0.05, dyn.cfg.push_duration_s / 10.0)
        options = {"max_step": max_step, "rtol": 1e-10, "atol": 1e-12}
    edges = [b for b in dyn.breakpoints(pushes=fast) if 0.0 < b < t_end]
    segments: list[_Segment] = []
    t, q, w, t_go = 0.0, q0, 0.0, 0.0
    for _ in range(100_000):
        if w == 0.0:
            start = dyn.start_time(t, t_end, q)
            if start is None:
                segments.append(_Segment(t, t_end, None, q))
                return segments
            if start > t:
                segments.append(_Segment(t, start, None, q))
            t = t_go = start
        t_stop = next((b for b in edges if b > t), t_end)
        sol = solve_ivp(
            dyn.rhs,
            (t, t_stop),
            [q, w],
            method="DOP853",
            events=stopped,
            dense_output=True,
            args=(dyn.braking(0.5 * (t + t_stop)),),
            **options,
        )
        t1 = float(sol.t[-1])
        segments.append(_Segment(t, t1, sol.sol))
        if sol.status == 1:
            q, w = float(sol.y_events[0][0][0]), 0.0
            # A stop exactly at a push's threshold could ping-pong: move on by the search step.
            t = t1 if t1 - t_go > _REST_SEARCH_STEP_S else t1 + _REST_SEARCH_STEP_S
            if t >= t_end:
                segments.append(_Segment(t1, t_end, None, q))
                return segments
            continue
        if sol.status != 0 or t1 >= t_end:
            return segments
        t, q, w = t1, float(sol.y[0, -1]), max(float(sol.y[1, -1]), 0.0)
    raise RuntimeError("wheel dynamics did not settle (more than 100000 stop/start cycles)")


# ---------------------------------------------------------------------------------- motion


@dataclass(frozen=True, eq=False)
class WheelState:
    """The wheel and sensor at N instants (world frame)."""

    t_s: np.ndarray
    theta_world_rad: np.ndarray  # zenith's angle from the vertical about the axis
    theta_floor_rad: np.ndarray  # zenith's angle from the floor normal (= theta_world - tilt)
    rate_rad_s: np.ndarray  # d(theta_floor)/dt of the dynamics (slip not removed)
    rolled_rad: np.ndarray  # contact arc length / R0
    contact_xyz: np.ndarray  # (N, 3) where the wheel touches the floor
    centre_xyz: np.ndarray  # (N, 3)
    sensor_xyz: np.ndarray  # (N, 3)
    heading_rad: np.ndarray
    roll_rad: np.ndarray
    tilt_rad: np.ndarray

    def quat_xyzw(self) -> np.ndarray:
        """(N, 4) R_world_sensor = Rz(heading) Ry(roll) Rx(-theta_world), sign-continuous."""
        from scipy.spatial.transform import Rotation

        euler = np.column_stack([self.heading_rad, self.roll_rad, -self.theta_world_rad])
        q = Rotation.from_euler("ZYX", euler).as_quat()
        flip = np.concatenate([[False], np.einsum("ij,ij->i", q[1:], q[:-1]) < 0])
        sign = np.where(np.logical_xor.accumulate(flip), -1.0, 1.0)
        return q * sign[:, None]


def sensor_zenith_world(theta: np.ndarray, heading: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(..., 3) the sensor's Z axis in the world: Rz(heading) Ry(roll) (0, sin theta, cos theta)."""
    st, ct = np.sin(theta), np.cos(theta)
    sr, cr = np.sin(roll), np.cos(roll)
    vx, vy, vz = sr * ct, st, cr * ct
    ch, sh = np.cos(heading), np.sin(heading)
    return np.stack([ch * vx - sh * vy, sh * vx + ch * vy, vz], axis=-1)


@dataclass(frozen=True, eq=False)
class Motion:
    """theta(t) and the sensor pose at any instant in [0, duration_s]."""

    path: PathTable
    segments: tuple[_Segment, ...]
    slips: tuple[tuple[float, float, SlipKind], ...]
    duration_s: float
    rolling_radius_m: float  # R0
    sensor_offset_m: float  # R0 - R1

    def _q(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q, w = np.empty_like(t), np.zeros_like(t)
        starts = np.array([s.t0_s for s in self.segments])
        which = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        for k in np.unique(which):
            seg, sel = self.segments[k], which == k
            if seg.solution is None:
                q[sel] = seg.rest_q
            else:
                y = seg.solution(np.clip(t[sel], seg.t0_s, seg.t1_s))  # type: ignore[operator]
                q[sel], w[sel] = y[0], np.maximum(y[1], 0.0)
        return q, w

    def _slipped(self, t: np.ndarray, q: np.ndarray, kind: SlipKind) -> np.ndarray:
        lost = np.zeros_like(t)
        for t0, dur, k in self.slips:
            if k is not kind:
                continue
            q0, q1 = self._q(np.array([t0, t0 + dur]))[0]
            inside = (t > t0) & (t < t0 + dur)
            lost += np.where(t >= t0 + dur, q1 - q0, np.where(inside, q - q0, 0.0))
        return lost

    def state(self, t_s: np.ndarray) -> WheelState:
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        q, w = self._q(t)
        theta_floor = q - self._slipped(t, q, SlipKind.SKID)
        rolled = q - self._slipped(t, q, SlipKind.SPIN)
        p = self.path
        tilt = p.at(rolled, "tilt_rad")
        heading = p.at(rolled, "heading_rad")
        roll = p.at(rolled, "roll_rad")
        theta_world = theta_floor + tilt
        centre = p.at(rolled, "centre_xyz")
        sensor = centre + self.sensor_offset_m * sensor_zenith_world(theta_world, heading, roll)
        return WheelState(
            t_s=t,
            theta_world_rad=theta_world,
            theta_floor_rad=theta_floor,
            rate_rad_s=w,
            rolled_rad=rolled,
            contact_xyz=p.at(rolled, "contact_xyz"),
            centre_xyz=centre,
            sensor_xyz=sensor,
            heading_rad=heading,
            roll_rad=roll,
            tilt_rad=tilt,
        )

    def theta_series(self, t_s: np.ndarray, *, floor_relative: bool = False) -> ThetaSeries:
        s = self.state(t_s)
        return ThetaSeries(
            t_s=s.t_s, theta_rad=s.theta_floor_rad if floor_relative else s.theta_world_rad
        )

    def trajectory(self, t_s: np.ndarray) -> Trajectory:
        s = self.state(t_s)
        return Trajectory(t_s=s.t_s, positions_xyz=s.sensor_xyz, quat_xyzw=s.quat_xyzw())


def simulate_motion(
    floor: Floor,
    device: DeviceConfig,
    cfg: SimMotionConfig,
    *,
    duration_s: float,
    rng: np.random.Generator,
    fast: bool = False,
) -> Motion:
    """Integrate the wheel's motion over ``[0, duration_s]`` on ``floor`` (module docstring).

    ``fast`` integrates with a looser tolerance (see ``_integrate``): about ten times quicker,
    theta within a few milliradians of the exact run; for planning (scenarios, brakes).
    """
    q0 = math.radians(cfg.start_theta_deg)
    r0 = device.rolling_radius_m
    length = r0 * q0 + 10.0 + 2.0 * duration_s
    state = rng.bit_generator.state
    for _ in range(8):
        rng.bit_generator.state = state  # the same drift whatever the table length
        path = build_path(floor, device, cfg, rng, length)
        segments = _integrate(_Dynamics(path, device, cfg), q0, duration_s, fast=fast)
        motion = Motion(
            path=path,
            segments=tuple(segments),
            slips=tuple((s.start_s, s.duration_s, s.kind) for s in cfg.slips),
            duration_s=duration_s,
            rolling_radius_m=r0,
            sensor_offset_m=device.sensor_offset_m,
        )
        reached = float(motion._q(np.array([duration_s]))[0][0])
        if reached < 0.95 * path.rolled_rad[-1]:
            return motion
        length *= 2.0
    raise RuntimeError(f"the wheel rolled beyond {length:.0f} m; check the push impulses")


# ---------------------------------------------------------------------------------- brakes


def add_brake(cfg: SimMotionConfig, start_s: float, duration_s: float) -> SimMotionConfig:
    """``cfg`` with one more brake (kept in time order, durations one each)."""
    times = list(cfg.brake_times_s)
    durations = list(cfg.brake_durations_s)
    if len(durations) == 1:
        durations *= len(times)
    pairs = sorted([*zip(times, durations), (float(start_s), float(duration_s))])
    data = cfg.model_dump()
    data["brake_times_s"] = [t for t, _ in pairs]
    data["brake_durations_s"] = [d for _, d in pairs]
    return SimMotionConfig.model_validate(data)  # validated: times increasing, durations > 0


def _wrap(x: np.ndarray | float, modulo: float) -> np.ndarray | float:
    """x into [-modulo/2, modulo/2)."""
    return (x + modulo / 2) % modulo - modulo / 2


def brake_time_for_phase(
    floor: Floor,
    device: DeviceConfig,
    cfg: SimMotionConfig,
    *,
    phase_rad: float,
    duration_s: float,
    seed: int = 0,
    brake_duration_s: float = 1.0,
    earliest_s: float = 0.0,
    latest_s: float | None = None,
    modulo_rad: float = 2 * math.pi,
    tolerance_rad: float = 0.02,
    fast: bool = False,
) -> float | None:
    """A brake start in ``[earliest_s, latest_s]`` at which the wheel comes to rest near a phase.

    Returns the earliest start time found at which a brake of ``brake_duration_s`` (added to
    ``cfg``'s own brakes with :func:`add_brake`) stops the wheel and holds it with
    ``theta_floor`` within ``tolerance_rad`` of ``phase_rad`` modulo ``modulo_rad`` (``pi/2``
    modulo ``pi``: the scan plane parallel to the floor, the floor out of both channels' view),
    or None. The motion is that of :func:`vilma_opt.simulate.simulate` with
    ``simulate.seed = seed`` (the same path drift), so the result carries over to it.

    Searched numerically: the candidates are where the run without this brake, plus the
    predicted braking angle ``w^2 / (2 a)``, passes the phase; each is refined by secant steps
    on re-runs of the ODE (two or three; ``fast`` runs the planning integration).
    """
    latest = duration_s - brake_duration_s if latest_s is None else min(latest_s, duration_s)

    def run(c: SimMotionConfig) -> Motion:
        rng = np.random.default_rng([seed, 0])
        return simulate_motion(floor, device, c, duration_s=duration_s, rng=rng, fast=fast)

    if latest <= earliest_s:
        return None
    base = run(cfg)
    r0 = device.rolling_radius_m
    mt = cfg.wheel_mass_kg + cfg.imbalance_mass_kg
    j0 = (
        mt * r0**2
        + cfg.inertia_ratio * cfg.wheel_mass_kg * r0**2
        + cfg.imbalance_mass_kg * cfg.imbalance_radius_m**2
    )
    decel = (cfg.brake_force_N + cfg.rolling_resistance * mt * GRAVITY_M_S2) * r0 / j0
    t = np.arange(earliest_s, latest, 0.002)
    st = base.state(t)
    w = st.rate_rad_s
    miss = _wrap(st.theta_floor_rad + w * w / (2 * max(decel, 1e-9)) - phase_rad, modulo_rad)
    moving = w[:-1] > 0.02
    cross = np.flatnonzero(
        moving & (miss[:-1] <= 0) & (miss[1:] > 0) & (miss[1:] - miss[:-1] < modulo_rad / 4)
    )
    for i in cross[:4]:
        f = miss[i] / (miss[i] - miss[i + 1])
        t_b = float(t[i] + f * (t[i + 1] - t[i]))
        tried: list[tuple[float, float]] = []
        for _ in range(6):
            if not earliest_s <= t_b <= latest:
                break
            m = run(add_brake(cfg, t_b, brake_duration_s))
            hold = m.state(np.array([t_b + 0.999 * brake_duration_s]))
            if hold.rate_rad_s[0] != 0.0:
                break  # not at rest: a push overcame the brake
            err = float(_wrap(hold.theta_floor_rad[0] - phase_rad, modulo_rad))
            if abs(err) <= tolerance_rad:
                return t_b
            tried.append((t_b, err))
            if len(tried) >= 2 and tried[-1][1] != tried[-2][1]:
                (ta, ea), (tb, eb) = tried[-2:]
                slope = (eb - ea) / (tb - ta)
            else:
                slope = float(base.state(np.array([t_b])).rate_rad_s[0])
            if slope <= 1e-6:
                break
            t_b -= err / slope
    return None
