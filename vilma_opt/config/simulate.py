"""The simulator: motion, sensor (with the imperfections real scanners make), TLS survey, scene."""

from __future__ import annotations

import math
from enum import Enum

from pydantic import Field, ValidationError, ValidationInfo, field_validator, model_validator

from ..errors import ConfigError
from .base import _Section
from .device import CloudFormat, DeviceConfig

# A simulated device error beyond these is no longer a calibration problem but a wrong config.
MAX_RADIUS_ERROR_MM = 20.0
MAX_ANGLE_ERROR_DEG = 5.0


class SlipKind(str, Enum):
    SKID = "skid"  # the contact slides: the wheel moves on while theta stands still
    SPIN = "spin"  # the wheel spins in place: theta advances while the wheel stays


class SlipEventConfig(_Section):
    """One interval during which the no-slip condition (paper Sec. 2) is broken."""

    start_s: float = Field(ge=0.0, description="When the slip starts, seconds.")
    duration_s: float = Field(gt=0.0, le=10.0, description="How long it lasts, seconds.")
    kind: SlipKind = Field(
        SlipKind.SKID, description="skid (moves, no turn) or spin (turns, no move)."
    )


class SimMotionConfig(_Section):
    """The simulated wheel's dynamics (pushes, friction, imbalance) and its path on the floor."""

    wheel_mass_kg: float = Field(12.0, description="Balanced mass of discs and scanner.")
    inertia_ratio: float = Field(
        0.45, description="I / (M R0^2) of the balanced part about the axis (0.5 = uniform disc)."
    )
    imbalance_mass_kg: float = Field(
        0.4, description="Off-centre mass (paper Fig. 6); 0 = balanced."
    )
    imbalance_radius_m: float = Field(0.15, description="Its distance from the axis.")
    imbalance_angle_deg: float = Field(
        40.0, description="Its direction from the scanner zenith, in the sense theta grows."
    )
    rolling_resistance: float = Field(
        0.01, description="Rolling resistance coefficient (force / normal force)."
    )
    viscous_drag_N_s_per_m: float = Field(0.2, description="Speed-proportional drag force per m/s.")
    start_theta_deg: float = Field(
        0.0,
        description="Phase at t = 0, from the floor normal; the wheel starts R0*theta along the path.",
    )
    push_times_s: tuple[float, ...] = Field(
        (0.5, 6.5, 12.5, 18.5, 24.5), description="Start of each manual push, seconds."
    )
    push_impulses_N_s: tuple[float, ...] = Field(
        (22.0, 8.0, 8.0, 8.0, 8.0),
        description="Impulse of each push (one value applies to all), newton seconds.",
    )
    push_duration_s: float = Field(0.4, description="Length of each push's force pulse.")
    heading_drift_m_per_10m: float = Field(
        0.1,
        description="Lateral drift of the rolling direction within 10 m (paper: 0.1 m); 0 = straight.",
    )
    cross_slope_steering_per_m: float = Field(
        0.1, description="Heading change per metre per radian of cross slope (turns downhill)."
    )
    slips: tuple[SlipEventConfig, ...] = Field((), description="Slip events; none by default.")
    brake_times_s: tuple[float, ...] = Field(
        (),
        description="Start of each brake (the wheel is stopped and held), seconds; none by default.",
    )
    brake_durations_s: tuple[float, ...] = Field(
        (1.0,), description="How long each brake acts (one value applies to all), seconds."
    )
    brake_force_N: float = Field(
        400.0, description="Largest Coulomb force of a brake at the contact, newtons."
    )

    @field_validator("wheel_mass_kg")
    @classmethod
    def _mass(cls, v: float) -> float:
        if not 0.1 <= v <= 1000.0:
            raise ValueError(f"wheel mass {v} kg is not plausible (0.1 .. 1000 kg)")
        return v

    @field_validator("inertia_ratio")
    @classmethod
    def _inertia(cls, v: float) -> float:
        if not 0.0 < v <= 1.0:
            raise ValueError(f"inertia_ratio {v} must lie in (0, 1] (a ring is 1, a disc 0.5)")
        return v

    @field_validator("imbalance_mass_kg", "viscous_drag_N_s_per_m", "heading_drift_m_per_10m")
    @classmethod
    def _non_negative(cls, v: float) -> float:
        if v < 0.0:
            raise ValueError(f"{v} must be >= 0")
        return v

    @field_validator("imbalance_radius_m")
    @classmethod
    def _imbalance_radius(cls, v: float) -> float:
        if not 0.0 <= v <= 5.0:
            hint = " (it looks like millimetres; give metres)" if v > 5 else ""
            raise ValueError(f"imbalance radius {v} m is not plausible{hint}")
        return v

    @field_validator("start_theta_deg")
    @classmethod
    def _start_phase(cls, v: float) -> float:
        if not 0.0 <= v < 360.0:
            raise ValueError(f"start_theta_deg {v} must lie in [0, 360) degrees")
        return v

    @field_validator("rolling_resistance")
    @classmethod
    def _crr(cls, v: float) -> float:
        if not 0.0 <= v <= 0.5:
            raise ValueError(
                f"rolling_resistance {v} must lie in [0, 0.5] (a coefficient, not newtons)"
            )
        return v

    @field_validator("push_duration_s")
    @classmethod
    def _push_duration(cls, v: float) -> float:
        if not 0.01 <= v <= 5.0:
            raise ValueError(f"push_duration_s {v} must lie in [0.01, 5] s")
        return v

    @model_validator(mode="after")
    def _pushes(self) -> SimMotionConfig:
        times, impulses = self.push_times_s, self.push_impulses_N_s
        if len(impulses) not in (1, len(times)) and times:
            raise ValueError(
                f"push_impulses_N_s has {len(impulses)} values for {len(times)} pushes; give one or one each"
            )
        if any(t < 0 for t in times) or any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("push_times_s must be >= 0 and increasing")
        if any(j < 0 or j > 1000 for j in impulses):
            raise ValueError("push impulses must lie in [0, 1000] N s")
        return self

    @model_validator(mode="after")
    def _brakes(self) -> SimMotionConfig:
        times, durations = self.brake_times_s, self.brake_durations_s
        if len(durations) not in (1, len(times)) and times:
            raise ValueError(
                f"brake_durations_s has {len(durations)} values for {len(times)} brakes; give one or one each"
            )
        if any(t < 0 for t in times) or any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("brake_times_s must be >= 0 and increasing")
        if not durations or any(not 0.0 < d <= 3600.0 for d in durations):
            raise ValueError("brake durations must lie in (0, 3600] s")
        if not 0.0 <= self.brake_force_N <= 100_000.0:
            raise ValueError(f"brake_force_N {self.brake_force_N} must lie in [0, 100000] N")
        return self


class SimSensorConfig(_Section):
    """The simulated scanner's measurement errors (Faro Focus 3D class by default)."""

    range_noise_m: float = Field(
        0.002, ge=0.0, le=1.0, description="Gaussian range noise, one sigma."
    )
    max_incidence_deg: float = Field(
        88.0, gt=0.0, le=90.0, description="Returns hitting more obliquely than this are lost."
    )
    beam_divergence_mrad: float = Field(
        0.19,
        ge=0.0,
        le=50.0,
        description="Beam divergence; spreads oblique returns along the beam.",
    )
    dropout_probability: float = Field(0.001, ge=0.0, le=1.0, description="Random lost returns.")
    mixed_pixel_probability: float = Field(
        0.3, ge=0.0, le=1.0, description="Chance that a beam at a depth edge returns a mixed range."
    )
    edge_jump_m: float = Field(
        0.1, gt=0.0, description="Range step between neighbours that is an edge."
    )
    intensity_noise: float = Field(
        0.02, ge=0.0, le=1.0, description="Gaussian intensity noise (0..1 scale)."
    )
    short_return_probability: float = Field(
        0.002,
        ge=0.0,
        le=0.2,
        description="Chance that a valid return comes back short (dust, mixed pixels).",
    )
    short_return_min_fraction: float = Field(
        0.3,
        ge=0.0,
        lt=1.0,
        description="A short return lies at a uniform fraction in [this, 1) of its range.",
    )
    long_return_probability: float = Field(
        0.001, ge=0.0, le=0.2, description="Chance that a valid return comes back long (multipath)."
    )
    long_return_max_factor: float = Field(
        3.0,
        gt=1.0,
        le=100.0,
        description="A long return is its range times a uniform factor in (1, this].",
    )
    dropout_burst_probability: float = Field(
        0.02,
        ge=0.0,
        le=1.0,
        description="Chance per profile that a burst of lost returns starts in it.",
    )
    dropout_burst_deg: float = Field(
        5.0,
        gt=0.0,
        le=360.0,
        description="Mean angular length of a burst (exponentially distributed).",
    )
    rim_return_probability: float = Field(
        0.05,
        ge=0.0,
        le=1.0,
        description="Chance that a beam next to the dead angle returns from the wheel's disc.",
    )
    rim_band_deg: float = Field(
        2.0,
        ge=0.0,
        le=180.0,
        description="Beams this close to either edge of the dead angle can see a disc.",
    )
    rim_half_width_m: float = Field(
        0.16,
        gt=0.0,
        le=5.0,
        description="Lateral distance of the discs from the scan plane's centre.",
    )
    profile_time_jitter_s: float = Field(
        2e-5,
        ge=0.0,
        le=1e-3,
        description="Gaussian error of each profile's real start against k / rate.",
    )


class SimTlsConfig(_Section):
    """The simulated terrestrial reference survey: tripod stations along the path, merged."""

    stations: int = Field(8, ge=1, le=100, description="Tripod stations (the paper used 8).")
    angular_step_deg: float = Field(0.25, description="Azimuth and elevation step of each scan.")
    height_m: float = Field(1.5, gt=0.0, le=10.0, description="Scanner height above the floor.")
    lateral_offset_m: float = Field(
        0.5, ge=0.0, le=20.0, description="Stations alternate this far left/right."
    )
    range_noise_m: float = Field(
        0.001, ge=0.0, le=1.0, description="Gaussian range noise, one sigma."
    )
    min_range_m: float = Field(0.6, ge=0.0, description="Shorter returns are dropped.")
    max_range_m: float = Field(
        120.0, gt=0.0, le=1000.0, description="Longer returns are dropped."
    )
    offset_xyz_m: tuple[float, float, float] = Field(
        (12.0, -5.0, 1.5), description="World origin in the TLS frame, metres."
    )
    yaw_deg: float = Field(35.0, description="Rotation of the TLS frame about z.")
    tilt_deg: float = Field(
        0.2, ge=-10.0, le=10.0, description="Small tilt about x (levelling error)."
    )

    @field_validator("angular_step_deg")
    @classmethod
    def _step(cls, v: float) -> float:
        if not 0.01 <= v <= 10.0:
            raise ValueError(f"angular_step_deg {v} must lie in [0.01, 10] deg")
        return v

    @model_validator(mode="after")
    def _ranges(self) -> SimTlsConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError("need tls.min_range_m < tls.max_range_m")
        return self


class SimDeviceErrorConfig(_Section):
    """How far the simulated wheel differs from the ``[device]`` it is configured as.

    The simulator traces every beam with the true device, ``[device]`` plus these errors
    (:func:`true_device`), while the capture reports the nominal beam angles and the written
    config keeps ``[device]``: the captures on which self-calibration must recover the truth.
    All 0 (the default) simulates exactly the configured device.
    """

    rolling_radius_mm: float = Field(
        0.0,
        description="True R0 minus the config's: the true distance per turn is 2 pi (R0 + this).",
    )
    ptf_floor_distance_mm: float = Field(0.0, description="True R1 minus the config's.")
    zenith_offset_deg: float = Field(
        0.0, description="True device.zenith_offset_deg minus the config's."
    )
    scan_plane_tilt_deg: float = Field(
        0.0, description="True device.scan_plane_tilt_deg minus the config's."
    )

    @field_validator("rolling_radius_mm", "ptf_floor_distance_mm")
    @classmethod
    def _radius_error(cls, v: float, info: ValidationInfo) -> float:
        if abs(v) > MAX_RADIUS_ERROR_MM:
            raise ValueError(
                f"{info.field_name} = {v} mm is beyond the {MAX_RADIUS_ERROR_MM:g} mm a wheel's "
                "padding or mount can be off (it is in millimetres)"
            )
        return v

    @field_validator("zenith_offset_deg", "scan_plane_tilt_deg")
    @classmethod
    def _angle_error(cls, v: float, info: ValidationInfo) -> float:
        if abs(v) > MAX_ANGLE_ERROR_DEG:
            raise ValueError(
                f"{info.field_name} = {v} deg is beyond the {MAX_ANGLE_ERROR_DEG:g} deg a "
                "scanner's mount can be off"
            )
        return v

    @property
    def is_zero(self) -> bool:
        return not any(
            (
                self.rolling_radius_mm,
                self.ptf_floor_distance_mm,
                self.zenith_offset_deg,
                self.scan_plane_tilt_deg,
            )
        )


def true_device(device: DeviceConfig, error: SimDeviceErrorConfig) -> DeviceConfig:
    """The device the simulator traces with: ``device`` plus ``error`` (R0, R1, both angles).

    The distance per turn grows by ``2 pi`` times the radius error (exact for a zero error: the
    same config comes back). R2 stays the config's: it is a measured figure the simulator never
    uses (the beams' geometry decides the down channel's minimum range). Raises
    :class:`~vilma_opt.errors.ConfigError` when the sum is not a possible wheel (R1 beyond R0, a
    mount more than 10 deg off).
    """
    if error.is_zero:
        return device
    changes = {
        "distance_per_turn_m": device.distance_per_turn_m
        + 2.0 * math.pi * error.rolling_radius_mm * 1e-3,
        "ptf_floor_distance_m": device.ptf_floor_distance_m + error.ptf_floor_distance_mm * 1e-3,
        "zenith_offset_deg": device.zenith_offset_deg + error.zenith_offset_deg,
        "scan_plane_tilt_deg": device.scan_plane_tilt_deg + error.scan_plane_tilt_deg,
    }
    try:
        return DeviceConfig.model_validate(device.model_dump() | changes)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "device"
        msg = first["msg"].removeprefix("Value error, ")
        raise ConfigError(
            f"simulate.device_error: the true device ([device] plus the error) is not a possible "
            f"wheel: {where}: {msg}"
        ) from None


class SimulateConfig(_Section):
    """``simulate``: a rolling-scanner capture with ground truth and a TLS reference."""

    scene: str = Field("carpark", description="Built-in scene name, or a scene .toml / mesh file.")
    duration_s: float = Field(30.0, description="Length of the capture, seconds.")
    seed: int = Field(0, ge=0, description="Seed of every random element.")
    floor_relief_scale: float = Field(
        1.0, ge=0.0, le=10.0, description="Scales the scene's floor slopes and drains; 0 = flat."
    )
    truth_rate_hz: float = Field(
        1000.0, description="Rate of the full-rate truth theta and trajectory."
    )
    cloud_formats: tuple[CloudFormat, ...] = Field(
        (CloudFormat.PLY,),
        description="Formats of truth_cloud and tls_reference (PLY writes fastest; add laz for a compact copy).",
    )
    motion: SimMotionConfig = SimMotionConfig()
    sensor: SimSensorConfig = SimSensorConfig()
    tls: SimTlsConfig = SimTlsConfig()
    device_error: SimDeviceErrorConfig = SimDeviceErrorConfig()

    @field_validator("duration_s")
    @classmethod
    def _duration(cls, v: float) -> float:
        if not 0.01 <= v <= 3600.0:
            raise ValueError(f"duration_s {v} must lie in [0.01, 3600] s")
        return v

    @field_validator("truth_rate_hz")
    @classmethod
    def _truth_rate(cls, v: float) -> float:
        if not 1.0 <= v <= 100_000.0:
            raise ValueError(f"truth_rate_hz {v} must lie in [1, 100000] Hz")
        return v

    @field_validator("scene")
    @classmethod
    def _scene(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("scene must name a built-in scene or a scene file")
        return v
