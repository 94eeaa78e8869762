"""Clouds as LAS 1.4 / LAZ (point format 6: per-point GPS time and intensity).

Per-point time goes to ``gps_time`` (seconds on the capture's clock, as a double, exact).
LAS intensity is a 16-bit integer: intensities in [0, 1] are scaled by 65535, others are
clipped to [0, 65535]. The exact float intensity, the source profile and the beam index travel
as standard LAS 1.4 extra-bytes dimensions (``vilma_intensity``, ``profile_index``,
``beam_index``) that other tools (CloudCompare, PDAL) show as scalar fields. LAZ compression
uses the ``lazrs`` backend (laspy alone cannot write .laz). Writing is chunked, so the whole
cloud is never copied into LAS records at once.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError, InputFileError, OutputError
from ..model import Cloud
from .atomic import atomic_path

_CHUNK = 2_000_000
_EXTRA = (
    ("vilma_intensity", np.float32, "recorded intensity (float)"),
    ("profile_index", np.int64, "source profile (-1 unknown)"),
    ("beam_index", np.int32, "beam in profile (-1 unknown)"),
)


def _las_intensity(intensity: np.ndarray) -> np.ndarray:
    finite = np.isfinite(intensity)
    vals = np.where(finite, intensity, 0.0).astype(np.float64)
    if vals.size and vals.min() >= 0.0 and vals.max() <= 1.0:
        vals = vals * 65535.0
    return np.clip(np.rint(vals), 0, 65535).astype(np.uint16)


def write_las_cloud(path: Path, cloud: Cloud, *, scale_m: float = 1e-4) -> None:
    """Write ``cloud`` to ``path`` (.las or .laz, chosen by suffix), atomically."""
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    if len(cloud):
        lo = np.floor(cloud.points_xyz.min(axis=0))
        span = cloud.points_xyz.max(axis=0) - lo
        if np.any(span / scale_m >= 2**31 - 1):
            raise OutputError(f"{path}: cloud spans {span.max():.0f} m, too large for scale {scale_m} m")
    else:
        lo = np.zeros(3)
    header.offsets = lo
    header.scales = np.full(3, scale_m)
    header.add_extra_dims(
        [laspy.ExtraBytesParams(name=n, type=t, description=d) for n, t, d in _EXTRA]
    )
    header.generating_software = "vilma-opt"
    compress = path.suffix.lower() == ".laz"
    with atomic_path(path) as tmp:
        kwargs = {"laz_backend": laspy.LazBackend.Lazrs} if compress else {}
        with laspy.open(tmp, mode="w", header=header, do_compress=compress, **kwargs) as writer:
            for start in range(0, len(cloud), _CHUNK):
                part = slice(start, start + _CHUNK)
                record = laspy.ScaleAwarePointRecord.zeros(
                    cloud.points_xyz[part].shape[0], header=header
                )
                record.x = cloud.points_xyz[part, 0]
                record.y = cloud.points_xyz[part, 1]
                record.z = cloud.points_xyz[part, 2]
                record.gps_time = cloud.t_s[part]
                record.intensity = _las_intensity(cloud.intensity[part])
                record.vilma_intensity = cloud.intensity[part]
                record.profile_index = cloud.profile_index[part]
                record.beam_index = cloud.beam_index[part]
                writer.write_points(record)


def read_las_cloud(path: Path) -> Cloud:
    """Read a LAS/LAZ cloud (ours, or any other tool's: missing fields become unknown)."""
    import laspy

    try:
        las = laspy.read(path)
    except Exception as exc:  # laspy raises many types for truncated/corrupt files
        raise InputFileError(path, f"not a readable LAS/LAZ file (truncated or corrupt?): {exc}") from None
    n = len(las.points)
    if n == 0:
        raise InputFileError(path, "the cloud holds no points")
    names = set(las.point_format.dimension_names)
    try:
        xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
        t = np.asarray(las.gps_time, dtype=np.float64) if "gps_time" in names else np.zeros(n)
        if "vilma_intensity" in names:
            intensity = np.asarray(las.vilma_intensity, dtype=np.float32)
        else:
            intensity = np.asarray(las.intensity, dtype=np.float32)

        def extra(name: str, dtype: type) -> np.ndarray:
            return np.asarray(las[name], dtype=dtype) if name in names else np.full(n, -1, dtype)

        return Cloud(
            points_xyz=xyz,
            t_s=t,
            intensity=intensity,
            profile_index=extra("profile_index", np.int64),
            beam_index=extra("beam_index", np.int32),
        )
    except DataError as exc:
        raise InputFileError(path, str(exc)) from None
    except (ValueError, EOFError) as exc:
        raise InputFileError(path, f"point data is truncated or corrupt: {exc}") from None
