"""A small synthetic car park for the comparison tests, sampled with numpy (no simulator).

Floor, ceiling, side and end walls, two rows of 0.6 m square pillars whose consecutive faces are
7.81 m apart along y, and a few parked boxes that break the symmetry. Points are drawn uniformly
at random on every surface, so two samplings (a "cloud" and a "reference") never share points.
"""

from __future__ import annotations

import math

import numpy as np

SPACING_M = 7.81
PILLAR_X_M = (-3.55, 3.55)
PILLAR_Y0_M = 3.0
N_PILLARS = 3
PILLAR_SIZE_M = 0.6
CEILING_M = 2.7
X_HALF_M = 7.0
Y_RANGE_M = (-2.0, 24.0)
BOXES = (  # (x, y, length x, width y, height): parked cars, asymmetric on purpose
    (5.6, 5.0, 2.4, 1.8, 1.5),
    (-5.4, 12.5, 2.6, 1.8, 1.4),
    (5.5, 15.0, 2.2, 1.8, 1.6),
    (-5.6, 20.0, 2.4, 1.9, 1.5),
)


def _rect(rng, density, origin, u, v):
    """Uniform points on the parallelogram origin + a u + b v, a, b in [0, 1]."""
    area = np.linalg.norm(np.cross(u, v))
    n = rng.poisson(area * density)
    a, b = rng.random((2, n))
    return origin + a[:, None] * u + b[:, None] * v


def _box(rng, density, lo, hi, *, bottom=True):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    dx, dy, dz = np.array([x1 - x0, 0, 0]), np.array([0, y1 - y0, 0]), np.array([0, 0, z1 - z0])
    faces = [
        _rect(rng, density, np.array([x0, y0, z0]), dy, dz),
        _rect(rng, density, np.array([x1, y0, z0]), dy, dz),
        _rect(rng, density, np.array([x0, y0, z0]), dx, dz),
        _rect(rng, density, np.array([x0, y1, z0]), dx, dz),
        _rect(rng, density, np.array([x0, y0, z1]), dx, dy),
    ]
    if bottom:
        faces.append(_rect(rng, density, np.array([x0, y0, z0]), dx, dy))
    return np.concatenate(faces)


def pillar_centres() -> list[tuple[float, float]]:
    return [(x, PILLAR_Y0_M + k * SPACING_M) for x in PILLAR_X_M for k in range(N_PILLARS)]


def carpark(
    seed: int,
    *,
    density_per_m2: float = 150.0,
    noise_m: float = 0.002,
    pillar_tilt_deg: float = 0.0,
) -> np.ndarray:
    """(N, 3) points of the scene; pillars sheared by ``pillar_tilt_deg`` (top moves +y)."""
    rng = np.random.default_rng(seed)
    d = density_per_m2
    y0, y1 = Y_RANGE_M
    w = 2 * X_HALF_M
    across, along, up = np.array([w, 0, 0]), np.array([0, y1 - y0, 0]), np.array([0, 0, CEILING_M])
    parts = [
        _rect(rng, d, np.array([-X_HALF_M, y0, 0.0]), across, along),
        _rect(rng, d, np.array([-X_HALF_M, y0, CEILING_M]), across, along),
        _rect(rng, d, np.array([-X_HALF_M, y0, 0.0]), along, up),
        _rect(rng, d, np.array([X_HALF_M, y0, 0.0]), along, up),
        _rect(rng, d, np.array([-X_HALF_M, y0, 0.0]), across, up),
        _rect(rng, d, np.array([-X_HALF_M, y1, 0.0]), across, up),
    ]
    h = PILLAR_SIZE_M / 2
    shear = math.tan(math.radians(pillar_tilt_deg))
    for cx, cy in pillar_centres():
        p = _box(rng, 2 * d, (cx - h, cy - h, 0.0), (cx + h, cy + h, CEILING_M), bottom=False)
        p = p[(p[:, 2] > 0.0) & (p[:, 2] < CEILING_M)]
        p[:, 1] += shear * p[:, 2]
        parts.append(p)
    for x, y, lx, ly, hz in BOXES:
        lo, hi = (x - lx / 2, y - ly / 2, 0.0), (x + lx / 2, y + ly / 2, hz)
        parts.append(_box(rng, d, lo, hi, bottom=False))
    pts = np.concatenate(parts)
    return pts + noise_m * rng.standard_normal(pts.shape)


def rigid(yaw_deg: float, tilt_deg: float, offset_xyz) -> np.ndarray:
    """T = [Rz(yaw) Rx(tilt) | offset], like the simulator's T_tls_world."""
    a, b = math.radians(yaw_deg), math.radians(tilt_deg)
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    T = np.eye(4)
    T[:3, :3] = rz @ rx
    T[:3, 3] = offset_xyz
    return T


def heading_drift(points: np.ndarray, *, start_y_m: float, rate_rad_per_m: float) -> np.ndarray:
    """Where points really are when the cloud assumed a straight path but the heading turned by
    ``rate_rad_per_m`` per metre rolled after ``start_y_m``: the slice at y is turned by psi(y)
    about its path point and carried to the curved path c(y) = integral of (sin psi, cos psi)."""
    y = points[:, 1]
    grid = np.linspace(min(y.min(), 0.0), y.max(), 20001)
    psi_g = rate_rad_per_m * np.clip(grid - start_y_m, 0.0, None)
    cx, cy = expected_path(grid, start_y_m=start_y_m, rate_rad_per_m=rate_rad_per_m)
    psi, px, py = np.interp(y, grid, psi_g), np.interp(y, grid, cx), np.interp(y, grid, cy)
    rel_x, rel_z = points[:, 0], points[:, 2]
    c, s = np.cos(psi), np.sin(psi)
    # The path turns towards -x for a positive rate (heading measured from +y towards -x).
    return np.column_stack([px + c * rel_x, py + s * rel_x, rel_z])


def expected_path(
    y: np.ndarray, *, start_y_m: float, rate_rad_per_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of the real path point that the cloud placed at (0, y)."""
    t = np.clip(y - start_y_m, 0.0, None)
    k = rate_rad_per_m
    if k == 0:
        return np.zeros_like(y), y.astype(float)
    x = -(1 - np.cos(k * t)) / k
    yy = np.minimum(y, start_y_m) + np.sin(k * t) / k
    return x, yy
