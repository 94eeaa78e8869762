"""The device (the paper's VILMA: radii, channels, the scanner) and the input and output formats."""

from __future__ import annotations

import math
from enum import Enum
from typing import Any

from pydantic import Field, field_validator, model_validator

from .base import _Section


class DeviceConfig(_Section):
    """The wheel and its scanner (paper Sec. 3.1-3.2, Fig. 1a).

    The paper's symbols: R0 = ``rolling_radius_m``, R1 = ``ptf_floor_distance_m``,
    R2 = ``upright_down_channel_distance_m``; the sensor sits ``R0 - R1`` from the axis.
    """

    distance_per_turn_m: float = Field(
        1.572, description="Distance rolled in one turn, 2*pi*R0 (paper: 1572 mm with padding)."
    )
    ptf_floor_distance_m: float = Field(
        0.13, description="R1: range to the floor along the zenith when perpendicular to it."
    )
    upright_down_channel_distance_m: float = Field(
        0.42, description="R2: down-channel minimum floor range when the zenith points up."
    )
    zenith_offset_deg: float = Field(
        0.0,
        description=(
            "Mounting: the scanner's angle origin off the wheel's zenith, within the scan plane."
            " A beam the scanner reports at angle a points at a + offset (towards +X) in the"
            " wheel; applied to every beam as it is read. Estimated by `vilma-opt calibrate`."
        ),
    )
    scan_plane_tilt_deg: float = Field(
        0.0,
        description=(
            "Mounting: the scan plane turned about the scanner's zenith, so it no longer"
            " contains the axle. The scanner's X axis points cos(tilt) along the axle and"
            " sin(tilt) along the sensor-frame Y (the scan plane's normal). Estimated by"
            " `vilma-opt calibrate`."
        ),
    )
    profile_rate_hz: float = Field(95.0, description="Profiles per second.")
    field_of_view_deg: float = Field(300.0, description="Scan field of view; the rest is dead.")
    beams_per_profile: int = Field(
        8534, description="Beams per profile for the simulator; readers take it from the file."
    )
    up_channel_width_deg: float = Field(22.5, description="Up channel, centred on the zenith.")
    down_channel_width_deg: float = Field(
        12.25, description="Down channel width on each side of the dead angle."
    )
    min_range_m: float = Field(0.1, description="Shorter returns are invalid.")
    # A kilometre is beyond any wheel-borne scanner; the bound also keeps a profile's reach
    # within LAS's int32 steps at the finest scale (see OutputConfig.las_scale_m).
    max_range_m: float = Field(120.0, le=1000.0, description="Longer returns are invalid.")

    @property
    def rolling_radius_m(self) -> float:
        """R0, the radius of the contracted cycloid (Eq. 5)."""
        return self.distance_per_turn_m / (2.0 * math.pi)

    @property
    def sensor_offset_m(self) -> float:
        """R0 - R1: distance from the rotation axis to the scanner's optical centre."""
        return self.rolling_radius_m - self.ptf_floor_distance_m

    @property
    def dead_angle_deg(self) -> float:
        return 360.0 - self.field_of_view_deg

    @field_validator("distance_per_turn_m")
    @classmethod
    def _turn_in_metres(cls, v: float) -> float:
        if not 0.1 <= v <= 30.0:
            hint = " (it looks like millimetres; give metres)" if v > 30 else ""
            raise ValueError(f"{v} m per turn is not a plausible wheel{hint}")
        return v

    @field_validator("ptf_floor_distance_m", "upright_down_channel_distance_m")
    @classmethod
    def _distance_in_metres(cls, v: float) -> float:
        if not 0.0 < v <= 10.0:
            hint = " (it looks like millimetres or centimetres; give metres)" if v > 10 else ""
            raise ValueError(f"{v} m is not a plausible distance{hint}")
        return v

    @field_validator("zenith_offset_deg", "scan_plane_tilt_deg")
    @classmethod
    def _mounting_angle(cls, v: float) -> float:
        if not math.isfinite(v) or abs(v) > 10.0:
            raise ValueError(
                f"a mounting angle of {v} deg is beyond the 10 deg a wheel's mount can be off"
            )
        return v

    @field_validator("profile_rate_hz")
    @classmethod
    def _rate(cls, v: float) -> float:
        if not 0.1 <= v <= 10_000:
            raise ValueError(f"{v} Hz is not a plausible profile rate")
        return v

    @field_validator("field_of_view_deg")
    @classmethod
    def _fov(cls, v: float) -> float:
        if not 10.0 <= v <= 360.0:
            hint = " (it looks like radians; give degrees)" if v < 2 * math.pi + 1e-9 else ""
            raise ValueError(f"field of view {v} deg must lie in [10, 360]{hint}")
        return v

    @field_validator("up_channel_width_deg", "down_channel_width_deg")
    @classmethod
    def _channel_in_degrees(cls, v: float) -> float:
        if 0.0 < v < 1.0:
            raise ValueError(
                f"a channel of {v} deg is implausibly narrow (it looks like radians; give degrees)"
            )
        return v

    @field_validator("beams_per_profile")
    @classmethod
    def _beams(cls, v: int) -> int:
        if not 3 <= v <= 200_000:
            raise ValueError(f"{v} beams per profile is not plausible")
        return v

    @model_validator(mode="after")
    def _geometry(self) -> DeviceConfig:
        r0 = self.rolling_radius_m
        if self.ptf_floor_distance_m >= r0:
            raise ValueError(
                f"ptf_floor_distance_m (R1 = {self.ptf_floor_distance_m} m) must be smaller than the "
                f"rolling radius R0 = {r0:.4f} m: the sensor sits inside the wheel"
            )
        half = self.field_of_view_deg / 2.0
        if not 0.0 < self.up_channel_width_deg <= self.field_of_view_deg:
            raise ValueError("up_channel_width_deg must be positive and inside the field of view")
        if not 0.0 < self.down_channel_width_deg <= half:
            raise ValueError(
                "down_channel_width_deg must be positive and at most half the field of view"
            )
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ValueError("need 0 <= min_range_m < max_range_m")
        return self


class RollingDirection(str, Enum):
    FORWARD = "forward"
    BACKWARD = "backward"


class InputConfig(_Section):
    """How capture files are interpreted."""

    e57_scan_index: int = Field(0, ge=0, description="Which data3D scan of an E57 file to read.")
    e57_max_out_of_plane_m: float = Field(
        0.01,
        gt=0,
        description="Reject an E57 whose median |Y| exceeds this: the scan plane must be X-Z.",
    )
    bag_topic: str = Field("", description="LaserScan topic in a bag; empty picks the only one.")
    rolling_direction: RollingDirection = Field(
        RollingDirection.FORWARD,
        description=(
            "forward: theta grows (the zenith tilts towards +y); backward: the capture was pushed "
            "the other way. The scan data cannot tell: a whole capture rolled backwards gives "
            "exactly the data of a forward roll through the mirror image of the scene."
        ),
    )
    laser_to_sensor_rotation: tuple[
        tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]
    ] = Field(
        ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),
        description=(
            "Rotation (rows) taking a LaserScan frame vector to the sensor frame. The default sends "
            "the laser's x (angle 0) to the zenith Z and its y to the axis X, so beam angle = "
            "LaserScan angle."
        ),
    )

    @field_validator("laser_to_sensor_rotation")
    @classmethod
    def _rotation(cls, v: Any) -> Any:
        import numpy as np

        m = np.asarray(v, dtype=float)
        if not np.allclose(m @ m.T, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0:
            raise ValueError("laser_to_sensor_rotation must be a proper rotation matrix (3x3)")
        return v


class CloudFormat(str, Enum):
    LAS = "las"
    LAZ = "laz"
    PLY = "ply"
    E57 = "e57"


class PcdCoordinateType(str, Enum):
    """How PCD files store x, y, z."""

    FLOAT32 = "float32"  # PCL's convention: PCL's tools and Open3D's legacy reader read it
    FLOAT64 = "float64"  # exact, but PCL's typed tools and Open3D's legacy reader read zeros


class OutputConfig(_Section):
    """How results are written."""

    cloud_formats: tuple[CloudFormat, ...] = Field(
        (CloudFormat.LAZ, CloudFormat.PLY), description="Cloud files each run writes."
    )
    # LAS stores int32 steps of this from an offset max_range below the start pose (run/cloud.py
    # cloud_origin): with the floor of a micrometre and device.max_range_m <= 1000 m, a profile's
    # reach (2 * 1000 m / 1e-6 m = 2e9 < 2**31 steps) always fits; a finer scale, or a longer
    # range, would fail only at the write, after the whole computation.
    las_scale_m: float = Field(
        0.0001, ge=1e-6, le=0.01, description="LAS/LAZ coordinate resolution (0.1 mm)."
    )
    pcd_xyz_type: PcdCoordinateType = Field(
        PcdCoordinateType.FLOAT32,
        description=(
            "PCD x, y, z as float32 (what PCL and every PCD reader expect; a cloud it would round "
            "by more than 0.1 mm, beyond about 2 km from the origin, is refused) or float64."
        ),
    )
