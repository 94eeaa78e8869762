"""Clouds as PLY / PCD through Open3D's tensor I/O, and plain-text XYZ.

PLY files carry per-point ``t`` (double seconds: the field name KISS-ICP's loaders look for),
``intensity`` (float), ``profile_index`` and ``beam_index`` (int32), with double x, y, z.
Readers accept other tools' PLY/PCD files: the time field may be called ``t``, ``timestamp``,
``time`` or ``gps_time``, intensity ``intensity`` or ``scalar_intensity``; missing ones become
unknown. ``.xyz``/``.txt`` are whitespace columns ``x y z [intensity]``; ``.pts`` (Leica/FARO
text with a point count first) goes through Open3D.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._deps import import_open3d
from ..errors import DataError, InputFileError
from ..model import Cloud
from .atomic import atomic_path

_TIME_FIELDS = ("t", "timestamp", "timestamps", "time", "gps_time")
_INTENSITY_FIELDS = ("intensity", "scalar_intensity", "intensities")


def _o3d_quiet():
    o3d = import_open3d()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def write_o3d_cloud(path: Path, cloud: Cloud) -> None:
    """Write a .ply or .pcd with every per-point field, atomically."""
    o3d = _o3d_quiet()
    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(np.ascontiguousarray(cloud.points_xyz))
    pcd.point["t"] = o3d.core.Tensor(cloud.t_s.reshape(-1, 1).copy())
    pcd.point["intensity"] = o3d.core.Tensor(cloud.intensity.reshape(-1, 1).copy())
    pcd.point["profile_index"] = o3d.core.Tensor(
        cloud.profile_index.astype(np.int32).reshape(-1, 1)
    )
    pcd.point["beam_index"] = o3d.core.Tensor(cloud.beam_index.reshape(-1, 1).copy())
    with atomic_path(path) as tmp:
        if not o3d.t.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
            from ..errors import OutputError

            raise OutputError(f"{path}: Open3D could not write the cloud")


def read_o3d_cloud(path: Path) -> Cloud:
    suffix = path.suffix.lower()
    if suffix in {".xyz", ".txt"}:
        return _read_xyz(path)
    o3d = _o3d_quiet()
    pcd = o3d.t.io.read_point_cloud(str(path))
    if pcd.is_empty() or "positions" not in pcd.point:
        raise InputFileError(path, "not a readable point cloud, or it holds no points")
    fields = {name: pcd.point[name].numpy() for name in pcd.point}
    xyz = fields["positions"].astype(np.float64)
    n = xyz.shape[0]

    def first(names: tuple[str, ...], dtype: type, fill: float) -> np.ndarray:
        for name in names:
            if name in fields:
                return fields[name].reshape(n, -1)[:, 0].astype(dtype)
        return np.full(n, fill, dtype)

    try:
        return Cloud(
            points_xyz=xyz,
            t_s=first(_TIME_FIELDS, np.float64, 0.0),
            intensity=first(_INTENSITY_FIELDS, np.float32, np.nan),
            profile_index=first(("profile_index",), np.int64, -1),
            beam_index=first(("beam_index",), np.int32, -1),
        )
    except DataError as exc:
        raise InputFileError(path, str(exc)) from None


def _read_xyz(path: Path) -> Cloud:
    try:
        data = np.loadtxt(path, ndmin=2, comments=("#", "//"))
    except (ValueError, OSError) as exc:
        raise InputFileError(path, f"not a whitespace-separated x y z [intensity] file: {exc}") from None
    if data.size == 0:
        raise InputFileError(path, "the cloud holds no points")
    if data.shape[1] < 3:
        raise InputFileError(path, f"needs at least 3 columns (x y z), found {data.shape[1]}")
    intensity = data[:, 3].astype(np.float32) if data.shape[1] > 3 else None
    try:
        return Cloud.from_points(data[:, :3], intensity=intensity)
    except DataError as exc:
        raise InputFileError(path, str(exc)) from None
