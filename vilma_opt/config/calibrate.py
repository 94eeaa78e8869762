"""``calibrate``: the device's geometry from the capture itself (``vilma-opt calibrate``,
``refine --calibrate``; :mod:`vilma_opt.calibrate`)."""

from __future__ import annotations

from enum import Enum

from pydantic import Field

from .base import _Section


class CalibrationParameter(str, Enum):
    ROLLING_RADIUS = "rolling_radius"  # R0 (device.distance_per_turn_m = 2 pi R0)
    PTF_FLOOR_DISTANCE = "ptf_floor_distance"  # R1
    ZENITH_OFFSET = "zenith_offset"  # device.zenith_offset_deg
    SCAN_PLANE_TILT = "scan_plane_tilt"  # device.scan_plane_tilt_deg
    FLOOR_CROSS_SLOPE = "floor_cross_slope"  # the floor's, a nuisance (never written)


class CalibrateConfig(_Section):
    """Self-calibration: R0, R1 and the mounting angles jointly with theta, from the floor."""

    hold: tuple[CalibrationParameter, ...] = Field(
        (), description="Parameters kept at their [device] values (e.g. [\"scan_plane_tilt\"])."
    )
    max_iterations: int = Field(
        8, ge=1, le=20, description="Refine-calibrate rounds at most (each refines theta once)."
    )
    tolerance_sigmas: float = Field(
        0.25, gt=0, description="Stop once no parameter moves more than this many of its sigmas."
    )
    floor_gate_m: float = Field(0.05, gt=0, description="Floor returns: |height| under theta.")
    max_floor_range_m: float = Field(
        0.8,
        gt=0,
        description="Floor returns used: the floor's range along the beam at most this (near, "
        "steep, free of floor clutter).",
    )
    points_per_profile: int = Field(96, ge=8, description="Floor returns kept per profile.")
    max_sigma_radius_mm: float = Field(
        0.2, gt=0, description="R0 and R1 are estimated only if their sigma is below this."
    )
    max_sigma_angle_deg: float = Field(
        0.02, gt=0, description="Mounting angles are estimated only if their sigma is below this."
    )
    min_turns: float = Field(
        2.0, ge=1.0, description="Fewer turns than this: nothing is calibrated (said why)."
    )
    turn_registration: bool = Field(
        True,
        description="Also measure R0 by the distance rolled per turn (sweep-to-sweep "
        "registration), reported beside the floor's R0 (a slipping wheel shows there).",
    )
