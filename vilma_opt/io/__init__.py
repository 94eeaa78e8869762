"""Scan formats in and out, chosen by file name.

Captures (2D profiles in the sensor frame): E57 (``.e57``), ROS1/ROS2 bags with
``sensor_msgs/LaserScan`` (``.bag``, ``.db3``, ``.mcap`` or a rosbag2 folder), and the native
format (``.npz``, see :mod:`vilma_opt.io.native`).
Clouds (world frame): LAS/LAZ, PLY, E57, PCD, XYZ. Trajectories: TUM. theta series: CSV.

Every reader raises :class:`~vilma_opt.errors.InputFileError` naming the file and the problem;
every writer writes atomically (see :mod:`vilma_opt.io.atomic`).
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path

from ..config import InputConfig, OutputConfig, VilmaConfig
from ..errors import InputFileError, OutputError
from ..model import Capture, Cloud, ThetaSeries, Trajectory

CAPTURE_SUFFIXES = {".e57", ".npz", ".bag", ".db3", ".mcap"}
CLOUD_SUFFIXES = {".las", ".laz", ".ply", ".e57", ".pcd", ".xyz", ".txt", ".pts"}


class FileKind(str, Enum):
    CAPTURE = "capture"
    CLOUD = "cloud"


def _is_rosbag2_dir(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").exists()


def guess_kind(path: str | Path) -> FileKind:
    """Capture or cloud, from the name (and, for E57, from what the file says it holds)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if _is_rosbag2_dir(path) or suffix in {".npz", ".bag", ".db3", ".mcap"}:
        return FileKind.CAPTURE
    if suffix == ".e57":
        from .e57 import e57_holds_cloud

        return FileKind.CLOUD if e57_holds_cloud(path) else FileKind.CAPTURE
    if suffix in CLOUD_SUFFIXES:
        return FileKind.CLOUD
    raise InputFileError(path, f"unknown file type {suffix or '(no suffix)'}")


def _must_exist(path: Path) -> None:
    if not path.exists():
        raise InputFileError(path, "file not found")


def read_capture(path: str | Path, config: VilmaConfig | None = None) -> Capture:
    """Read a capture in any supported format into the sensor-frame data model."""
    config = config or VilmaConfig()
    path = Path(path)
    _must_exist(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        from .native import read_native_capture

        return read_native_capture(path)
    if suffix == ".e57":
        from .e57 import read_e57_capture

        return read_e57_capture(path, config.device, config.input)
    if suffix in {".bag", ".db3", ".mcap"} or _is_rosbag2_dir(path):
        from .bag import read_bag_capture

        return read_bag_capture(path, config.device, config.input)
    raise InputFileError(
        path, f"not a capture format ({suffix or 'no suffix'}); use .e57, .npz, .bag, .db3, .mcap"
    )


def write_capture(path: str | Path, capture: Capture) -> None:
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        from .native import write_native_capture

        write_native_capture(path, capture)
    elif suffix == ".e57":
        from .e57 import write_e57_capture

        write_e57_capture(path, capture)
    elif suffix in {".bag", ".db3", ".mcap"} or (suffix == "" and not path.exists()):
        from .bag import write_bag_capture

        write_bag_capture(path, capture)
    else:
        raise OutputError(f"{path}: cannot write a capture as {suffix}; use .npz, .e57 or .bag")


def read_cloud(path: str | Path) -> Cloud:
    """Read a cloud (ours or a TLS reference) in any supported format."""
    path = Path(path)
    _must_exist(path)
    suffix = path.suffix.lower()
    if suffix in {".las", ".laz"}:
        from .las import read_las_cloud

        return read_las_cloud(path)
    if suffix == ".e57":
        from .e57 import read_e57_cloud

        return read_e57_cloud(path)
    if suffix in {".ply", ".pcd", ".xyz", ".txt", ".pts"}:
        from .ply import read_o3d_cloud

        return read_o3d_cloud(path)
    raise InputFileError(path, f"not a cloud format ({suffix}); use .las .laz .ply .e57 .pcd .xyz")


def write_cloud(path: str | Path, cloud: Cloud, options: OutputConfig | None = None) -> None:
    options = options or OutputConfig()
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in {".las", ".laz"}:
        from .las import write_las_cloud

        write_las_cloud(path, cloud, scale_m=options.las_scale_m)
    elif suffix == ".e57":
        from .e57 import write_e57_cloud

        write_e57_cloud(path, cloud)
    elif suffix in {".ply", ".pcd"}:
        from .ply import write_o3d_cloud

        write_o3d_cloud(path, cloud)
    else:
        raise OutputError(f"{path}: cannot write a cloud as {suffix}; use .las .laz .ply .pcd .e57")


def read_trajectory(path: str | Path) -> Trajectory:
    from .text import read_tum_trajectory

    return read_tum_trajectory(Path(path))


def write_trajectory(path: str | Path, trajectory: Trajectory) -> None:
    from .text import write_tum_trajectory

    write_tum_trajectory(Path(path), trajectory)


def read_theta(path: str | Path) -> ThetaSeries:
    from .text import read_theta_csv

    return read_theta_csv(Path(path))


def write_theta(path: str | Path, theta: ThetaSeries) -> None:
    from .text import write_theta_csv

    write_theta_csv(Path(path), theta)


__all__ = [
    "FileKind",
    "guess_kind",
    "read_capture",
    "write_capture",
    "read_cloud",
    "write_cloud",
    "read_trajectory",
    "write_trajectory",
    "read_theta",
    "write_theta",
    "InputConfig",
]
