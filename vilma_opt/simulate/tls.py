"""A simulated terrestrial laser scanning (TLS) reference survey.

Tripod stations stand along the wheel's path, ``height_m`` above the floor, alternately
``lateral_offset_m`` to the left and right of it. Each makes a spherical scan on a regular
azimuth/elevation grid (``angular_step_deg``; elevation from -60 deg, where the tripod blocks
the view, to the zenith), with millimetre Gaussian range noise (plus the oblique footprint's spread, as in
:func:`~vilma_opt.simulate.sensor.range_sigma`); occlusions come from the ray
casting itself. The stations' clouds are merged and expressed in the survey's own frame, as a
registered TLS project would deliver them: ``p_tls = T_tls_world @ p_world`` with a known rigid
offset (``offset_xyz_m``, ``yaw_deg`` about z, a small ``tilt_deg`` about x).
"""

from __future__ import annotations

import math

import numpy as np

from ..config import SimTlsConfig
from ..model import Cloud
from .motion import Motion
from .scene import Scene
from .sensor import cast, intensity_model, range_sigma

_ELEVATION_MIN_DEG = -60.0
_CLEARANCE_M = 0.25
_TLS_MAX_INCIDENCE_DEG = 88.0
_TLS_DIVERGENCE_MRAD = 0.19  # a Faro Focus 3D on a tripod, like the paper's reference


def tls_transform(cfg: SimTlsConfig) -> np.ndarray:
    """(4, 4) T_tls_world = [Rz(yaw) Rx(tilt) | offset]."""
    yaw, tilt = math.radians(cfg.yaw_deg), math.radians(cfg.tilt_deg)
    rz = np.array(
        [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    )
    rx = np.array(
        [[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]]
    )
    T = np.eye(4)
    T[:3, :3] = rz @ rx
    T[:3, 3] = cfg.offset_xyz_m
    return T


def station_positions(scene: Scene, motion: Motion, cfg: SimTlsConfig) -> np.ndarray:
    """(S, 3) world positions of the tripod scanners, spread over the rolled stretch."""
    path = motion.path
    rolled = motion.state(np.array([0.0, motion.duration_s])).rolled_rad
    q0 = float(rolled[0])
    q1 = min(max(float(rolled[1]), q0 + 5.0 / motion.rolling_radius_m), float(path.rolled_rad[-1]))
    fractions = (np.arange(cfg.stations) + 0.5) / cfg.stations
    q = q0 + fractions * (q1 - q0)
    contact = path.at(q, "contact_xyz")
    heading = path.at(q, "heading_rad")
    side = np.column_stack([np.cos(heading), np.sin(heading)])  # horizontal axis direction
    out = []
    for k in range(cfg.stations):
        sign = 1.0 if k % 2 == 0 else -1.0
        for lateral in (sign * cfg.lateral_offset_m, 0.0):
            xy = contact[k, :2] + lateral * side[k]
            z = float(scene.floor.height_m(xy[0], xy[1])) + cfg.height_m
            p = np.array([xy[0], xy[1], z])
            if scene.distance_to_surface_m(p[None])[0] >= _CLEARANCE_M or lateral == 0.0:
                out.append(p)
                break
    return np.array(out)


def _directions(step_deg: float) -> np.ndarray:
    az = np.radians(np.arange(0.0, 360.0, step_deg))
    el = np.radians(np.arange(_ELEVATION_MIN_DEG, 90.0 + 1e-9, step_deg))
    a, e = np.meshgrid(az, el, indexing="ij")
    return np.column_stack(
        [(np.cos(e) * np.cos(a)).ravel(), (np.cos(e) * np.sin(a)).ravel(), np.sin(e).ravel()]
    )


def survey(
    scene: Scene, stations_xyz: np.ndarray, cfg: SimTlsConfig, *, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """The merged station scans in the world frame: (N, 3) points and (N,) float32 intensity."""
    directions = _directions(cfg.angular_step_deg).astype(np.float32)
    cos_max = math.cos(math.radians(_TLS_MAX_INCIDENCE_DEG))
    points, intensity = [], []
    rays = np.empty((len(directions), 6), np.float32)
    rays[:, 3:] = directions
    for k, station in enumerate(stations_xyz):
        rng = np.random.default_rng([seed, 2, k])
        rays[:, :3] = station
        t_hit, cos_inc, refl = cast(scene, rays)
        sigma = range_sigma(
            cfg.range_noise_m,
            _TLS_DIVERGENCE_MRAD,
            np.where(np.isfinite(t_hit), t_hit, 0.0),
            cos_inc,
        )
        r = t_hit + sigma * rng.standard_normal(t_hit.shape)
        with np.errstate(invalid="ignore"):
            ok = (r >= cfg.min_range_m) & (r <= cfg.max_range_m) & (cos_inc >= cos_max)
        r_ok = r[ok]
        points.append(station + r_ok[:, None] * directions[ok])
        noise = 0.01 * rng.standard_normal(r_ok.size).astype(np.float32)
        intensity.append(intensity_model(refl[ok], cos_inc[ok], r_ok.astype(np.float32), noise))
    return np.concatenate(points), np.concatenate(intensity)


def simulate_tls(
    scene: Scene, motion: Motion, cfg: SimTlsConfig, *, seed: int
) -> tuple[Cloud, np.ndarray, np.ndarray]:
    """(reference cloud in the TLS frame, T_tls_world, station positions in the world)."""
    stations = station_positions(scene, motion, cfg)
    points_world, intensity = survey(scene, stations, cfg, seed=seed)
    T = tls_transform(cfg)
    return Cloud.from_points(apply_transform(T, points_world), intensity=intensity), T, stations


def apply_transform(T: np.ndarray, points_xyz: np.ndarray) -> np.ndarray:
    """``T @ [p, 1]`` for (N, 3) points (column by column: numpy's (N,3)@(3,3) is slow)."""
    out = np.empty_like(points_xyz, dtype=np.float64)
    for k in range(3):
        out[:, k] = (
            T[k, 0] * points_xyz[:, 0]
            + T[k, 1] * points_xyz[:, 1]
            + T[k, 2] * points_xyz[:, 2]
            + T[k, 3]
        )
    return out
