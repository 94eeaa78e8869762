"""Small geometric helpers every comparison stage shares: rigid transforms, subsets, voxels.

Transforms are (4, 4) homogeneous matrices named after the frames they connect:
``T_reference_cloud`` takes a point from the cloud's frame to the reference's,
``p_reference = T_reference_cloud @ [p_cloud, 1]``.
"""

from __future__ import annotations

import math

import numpy as np

from .._deps import import_open3d


def apply_transform(T: np.ndarray, points_xyz: np.ndarray) -> np.ndarray:
    """``T @ [p, 1]`` for (N, 3) points, column by column (numpy's (N,3)@(3,3) is slow)."""
    p = np.asarray(points_xyz, dtype=np.float64)
    out = np.empty_like(p)
    for k in range(3):
        out[:, k] = T[k, 0] * p[:, 0] + T[k, 1] * p[:, 1] + T[k, 2] * p[:, 2] + T[k, 3]
    return out


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, exact (no general matrix inversion)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees; accurate near 0 (from the skew part, not the trace)."""
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return math.degrees(math.atan2(0.5 * np.linalg.norm(skew), 0.5 * (np.trace(R) - 1.0)))


def rigid_difference(T_a: np.ndarray, T_b: np.ndarray, at_xyz: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two transforms: how far they move ``at_xyz`` apart, and the
    angle of ``R_a^T R_b``."""
    pa = T_a[:3, :3] @ at_xyz + T_a[:3, 3]
    pb = T_b[:3, :3] @ at_xyz + T_b[:3, 3]
    return float(np.linalg.norm(pa - pb)), rotation_angle_deg(T_a[:3, :3].T @ T_b[:3, :3])


def o3d_cloud(points_xyz: np.ndarray, normals_xyz: np.ndarray | None = None):
    """An open3d PointCloud holding a copy of the points (open3d needs writable float64)."""
    o3d = import_open3d()
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.array(points_xyz, dtype=np.float64))
    if normals_xyz is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.array(normals_xyz, dtype=np.float64))
    return pcd


def voxel_down(points_xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M, 3) centroids of the points in each occupied voxel (open3d's voxel_down_sample)."""
    if len(points_xyz) == 0:
        return np.empty((0, 3))
    return np.asarray(o3d_cloud(points_xyz).voxel_down_sample(voxel_m).points)


def voxel_subsample(points_xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first in input order), sorted.

    Much faster than :func:`voxel_down` at small voxels on big clouds (a sort, no hash map),
    and it keeps real points.
    """
    if len(points_xyz) == 0:
        return np.empty(0, np.int64)
    ijk = np.floor((points_xyz - points_xyz.min(axis=0)) / voxel_m).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def estimate_normals(points_xyz: np.ndarray, radius_m: float, max_nn: int = 30) -> np.ndarray:
    """(N, 3) unit normals from local PCA (open3d hybrid search); orientation arbitrary."""
    o3d = import_open3d()
    pcd = o3d_cloud(points_xyz)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    return np.asarray(pcd.normals)


def random_subset(n: int, k: int, seed: int) -> np.ndarray:
    """Sorted indices of ``min(n, k)`` of ``n`` items, the same for the same seed."""
    if n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=k, replace=False))


def crop_box(points_xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Boolean mask of the points inside the axis-aligned box [lo, hi]."""
    p = points_xyz
    return (
        (p[:, 0] >= lo[0])
        & (p[:, 0] <= hi[0])
        & (p[:, 1] >= lo[1])
        & (p[:, 1] <= hi[1])
        & (p[:, 2] >= lo[2])
        & (p[:, 2] <= hi[2])
    )
