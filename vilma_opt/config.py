"""One typed, validated configuration for every command.

A TOML file (see ``configs/vilma.toml``) is read into :class:`VilmaConfig`; unknown keys are
rejected, values are checked for physical plausibility (a radius given in millimetres is caught),
and ``--set section.key=value`` overrides are applied before validation. The code's defaults are
the paper's device, and ``configs/vilma.toml`` spells out exactly these defaults.
"""

from __future__ import annotations

import math
import tomllib
from enum import Enum
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import ConfigError


class _Section(BaseModel):
    # NaN or infinity passes every bound check (gt=0 holds for inf, comparisons fail for NaN)
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)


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
    max_range_m: float = Field(120.0, description="Longer returns are invalid.")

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
            raise ValueError(f"a channel of {v} deg is implausibly narrow (it looks like radians; give degrees)")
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
            raise ValueError("down_channel_width_deg must be positive and at most half the field of view")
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


class OutputConfig(_Section):
    """How results are written."""

    cloud_formats: tuple[CloudFormat, ...] = Field(
        (CloudFormat.LAZ, CloudFormat.PLY), description="Cloud files each run writes."
    )
    las_scale_m: float = Field(
        0.0001, gt=0, le=0.01, description="LAS/LAZ coordinate resolution (0.1 mm)."
    )


class InitialPhase(str, Enum):
    """Where theta starts."""

    ZERO = "zero"  # the paper: theta(0) = 0, the zenith points up at the start
    DETECT = "detect"  # from the first floor observations; the capture may start in any orientation


class ChannelStatistic(str, Enum):
    """What d_m of a channel is (the paper's Eq. 6 input)."""

    MINIMUM = "minimum"  # the paper: the minimum range in the channel (one short return decides)
    PERCENTILE = "percentile"  # robust variant: an order statistic (estimate.channel_percentile)


class EstimateConfig(_Section):
    """The paper's intrinsic theta estimate (Sec. 3.2, Eq. 6-7) and its noise treatment.

    The channel widths and R1, R2 are properties of the device (``[device]``).
    """

    channel_statistic: ChannelStatistic = Field(
        ChannelStatistic.MINIMUM,
        description="minimum (the paper, literally) or percentile (robust to sporadic short returns).",
    )
    channel_percentile: float = Field(
        5.0, gt=0.0, lt=50.0, description="channel_statistic = percentile: which percentile of the channel's ranges."
    )

    no_floor_distance_m: float = Field(
        1.0,
        gt=0,
        le=20.0,
        description="Both channels' d_m above this: scanner parallel to the floor, a phase change.",
    )
    max_theta_accel_rad: float = Field(
        math.pi / 16,
        gt=0,
        le=math.pi,
        description=(
            "|theta''| threshold in rad per profile^2 (second difference of consecutive profiles); "
            "paper: pi/16."
        ),
    )
    stable_set_over_points: int = Field(
        10, ge=1, le=10_000, description="A stable set has over this many points under threshold."
    )
    initial_phase: InitialPhase = Field(
        InitialPhase.ZERO, description="zero: the paper's theta(0) = 0; detect: from the data."
    )


class StartMethod(str, Enum):
    """Where the refinement starts (``[start]``)."""

    AUTO = "auto"  # every candidate scored against the floor lines; the best one
    FLOOR_LINES = "floor-lines"  # the floor lines and the global branch resolution only
    PAPER = "paper"  # the paper's estimate (faithful: channel minima)


class StartConfig(_Section):
    """The refinement's start, found with no guess of theta (``vilma_opt.start``): the floor as
    a line of the scan plane per profile half, rests from repeating profiles, and the branch and
    turn count resolved globally (dynamic programming over a monotone, smooth motion)."""

    method: StartMethod = Field(
        StartMethod.AUTO,
        description="auto (floor lines and the paper's estimates, the best fit), floor-lines, or paper.",
    )
    floor_max_range_m: float = Field(5.0, gt=0.5, le=50.0, description="Floor lines: returns farther are not used.")
    floor_lateral_m: float = Field(2.5, gt=0.2, le=50.0, description="Floor lines: |X| of the returns used.")
    floor_window_m: float = Field(
        0.03, gt=0.001, le=0.5, description="Floor lines: width of the |height| windows that vote for a line."
    )
    floor_flatness_m: float = Field(
        0.003, gt=0.0, le=0.5, description="Floor lines: how far the floor under the wheel departs from the line."
    )
    branch_bins: int = Field(360, ge=90, le=4096, description="Global branch resolution: angle bins per turn.")
    branch_step_profiles: int = Field(4, ge=1, le=100, description="Global branch resolution: profiles per step.")
    max_speed_rad_s: float = Field(9.0, gt=0.5, le=100.0, description="Fastest turning the start considers.")
    rests: bool = Field(True, description="Hold theta where consecutive profiles repeat (rests), in the start and refine.")
    rest_sigma_rad: float = Field(
        1e-4, gt=0.0, le=0.1, description="Refine: theta change between two profiles of a rest, one sigma."
    )
    recovery_passes: int = Field(
        2, ge=0, le=10, description="Refine again from the start where the solution disagrees with the floor lines."
    )


class ReconstructMode(str, Enum):
    PAPER = "paper"  # one theta per profile, at its zenith beam's instant, for all of its points
    PER_POINT = "per-point"  # theta at each beam's own time: no skew from turning during a profile


class ReconstructConfig(_Section):
    """Eq. 8: sensor-frame profiles to a world-frame cloud."""

    mode: ReconstructMode = Field(ReconstructMode.PAPER, description="paper or per-point theta.")
    chunk_profiles: int = Field(
        2048, ge=1, le=1_000_000, description="Profiles per chunk; bounds the working memory."
    )


class SinScore(str, Enum):
    """How the Sec. 3.3 score accumulates sin(theta)."""

    ABS = "abs"  # |sin theta| (= sin of Eq. 7's theta in [0, pi]): keeps about 40 %
    SIGNED = "signed"  # the text read literally: signed sin theta
    CLAMPED = "clamped"  # signed, but the score never drops below zero


class OutlierMethod(str, Enum):
    PAPER_GRID = "paper-grid"  # the paper's rule, neighbours from the scan grid (approximate)
    PAPER_KDTREE = "paper-kdtree"  # the paper's rule, neighbours from a k-d tree (nanoflann)
    OPEN3D = "open3d"  # Open3D's remove_statistical_outlier (a different rule)


class FilterConfig(_Section):
    """Point cloud filtering (Sec. 3.3): the sin(theta) score, then statistical outlier removal."""

    enabled: bool = Field(
        True, description="Filter the reconstructed cloud (CLI: --filter/--no-filter)."
    )
    sin_theta: bool = Field(True, description="Step 1, the cumulative sin(theta) score.")
    sin_score: SinScore = Field(SinScore.ABS, description="abs, signed (literal) or clamped.")
    sin_accept_score: float = Field(
        1.0, gt=0, le=1000.0, description="Accept a point when the score reaches this (paper: 1)."
    )
    outlier: bool = Field(True, description="Step 2, statistical outlier removal.")
    outlier_method: OutlierMethod = Field(
        OutlierMethod.PAPER_KDTREE,
        description="paper-kdtree (exact), paper-grid (approximate, filtering/grid.py) or open3d.",
    )
    outlier_neighbors: int = Field(50, ge=1, le=1000, description="Nearest neighbours (paper: 50).")
    outlier_std_multiplier: float = Field(
        0.15, ge=0, le=100.0, description="m_sd (paper: 0.15); open3d's std_ratio."
    )
    grid_beam_window: int = Field(
        40, ge=1, le=10_000, description="paper-grid: candidate beams on each side, same profile."
    )
    grid_profile_window: int = Field(
        16, ge=0, le=1000, description="paper-grid: at most this many profiles on each side."
    )
    grid_cross_beams: int = Field(
        6, ge=0, le=10_000, description="paper-grid: candidate beams each side in those profiles."
    )
    tile_points: int = Field(
        4_000_000,
        ge=1000,
        le=200_000_000,
        description="Tiled (out-of-core) outlier removal: most points per tile; fuller ones split.",
    )
    tile_m: float = Field(
        0.0, ge=0, le=10_000.0, description="Tiled: XY tile side, metres; 0 = from the first chunk."
    )
    tile_margin_m: float = Field(
        0.0, ge=0, le=1000.0, description="Tiled: margin read around each tile, m; 0 = automatic."
    )

    @model_validator(mode="after")
    def _enough_candidates(self) -> FilterConfig:
        grid = self.outlier_method is OutlierMethod.PAPER_GRID
        if grid and 2 * self.grid_beam_window < self.outlier_neighbors:
            need = -(-self.outlier_neighbors // 2)
            raise ValueError(
                f"grid_beam_window = {self.grid_beam_window} gives fewer same-profile candidates "
                f"than outlier_neighbors = {self.outlier_neighbors}; use at least {need}"
            )
        return self


class SlipKind(str, Enum):
    SKID = "skid"  # the contact slides: the wheel moves on while theta stands still
    SPIN = "spin"  # the wheel spins in place: theta advances while the wheel stays


class SlipEventConfig(_Section):
    """One interval during which the no-slip condition (paper Sec. 2) is broken."""

    start_s: float = Field(ge=0.0, description="When the slip starts, seconds.")
    duration_s: float = Field(gt=0.0, le=10.0, description="How long it lasts, seconds.")
    kind: SlipKind = Field(SlipKind.SKID, description="skid (moves, no turn) or spin (turns, no move).")


class SimMotionConfig(_Section):
    """The simulated wheel's dynamics (pushes, friction, imbalance) and its path on the floor."""

    wheel_mass_kg: float = Field(12.0, description="Balanced mass of discs and scanner.")
    inertia_ratio: float = Field(
        0.45, description="I / (M R0^2) of the balanced part about the axis (0.5 = uniform disc)."
    )
    imbalance_mass_kg: float = Field(0.4, description="Off-centre mass (paper Fig. 6); 0 = balanced.")
    imbalance_radius_m: float = Field(0.15, description="Its distance from the axis.")
    imbalance_angle_deg: float = Field(
        40.0, description="Its direction from the scanner zenith, in the sense theta grows."
    )
    rolling_resistance: float = Field(
        0.01, description="Rolling resistance coefficient (force / normal force)."
    )
    viscous_drag_N_s_per_m: float = Field(0.2, description="Speed-proportional drag force per m/s.")
    start_theta_deg: float = Field(
        0.0, description="Phase at t = 0, from the floor normal; the wheel starts R0*theta along the path."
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
        0.1, description="Lateral drift of the rolling direction within 10 m (paper: 0.1 m); 0 = straight."
    )
    cross_slope_steering_per_m: float = Field(
        0.1, description="Heading change per metre per radian of cross slope (turns downhill)."
    )
    slips: tuple[SlipEventConfig, ...] = Field((), description="Slip events; none by default.")
    brake_times_s: tuple[float, ...] = Field(
        (), description="Start of each brake (the wheel is stopped and held), seconds; none by default."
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
            raise ValueError(f"rolling_resistance {v} must lie in [0, 0.5] (a coefficient, not newtons)")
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

    range_noise_m: float = Field(0.002, ge=0.0, le=1.0, description="Gaussian range noise, one sigma.")
    max_incidence_deg: float = Field(
        88.0, gt=0.0, le=90.0, description="Returns hitting more obliquely than this are lost."
    )
    beam_divergence_mrad: float = Field(
        0.19, ge=0.0, le=50.0, description="Beam divergence; spreads oblique returns along the beam."
    )
    dropout_probability: float = Field(0.001, ge=0.0, le=1.0, description="Random lost returns.")
    mixed_pixel_probability: float = Field(
        0.3, ge=0.0, le=1.0, description="Chance that a beam at a depth edge returns a mixed range."
    )
    edge_jump_m: float = Field(0.1, gt=0.0, description="Range step between neighbours that is an edge.")
    intensity_noise: float = Field(0.02, ge=0.0, le=1.0, description="Gaussian intensity noise (0..1 scale).")
    short_return_probability: float = Field(
        0.002, ge=0.0, le=0.2, description="Chance that a valid return comes back short (dust, mixed pixels)."
    )
    short_return_min_fraction: float = Field(
        0.3, ge=0.0, lt=1.0, description="A short return lies at a uniform fraction in [this, 1) of its range."
    )
    long_return_probability: float = Field(
        0.001, ge=0.0, le=0.2, description="Chance that a valid return comes back long (multipath)."
    )
    long_return_max_factor: float = Field(
        3.0, gt=1.0, le=100.0, description="A long return is its range times a uniform factor in (1, this]."
    )
    dropout_burst_probability: float = Field(
        0.02, ge=0.0, le=1.0, description="Chance per profile that a burst of lost returns starts in it."
    )
    dropout_burst_deg: float = Field(
        5.0, gt=0.0, le=360.0, description="Mean angular length of a burst (exponentially distributed)."
    )
    rim_return_probability: float = Field(
        0.05, ge=0.0, le=1.0, description="Chance that a beam next to the dead angle returns from the wheel's disc."
    )
    rim_band_deg: float = Field(
        2.0, ge=0.0, le=180.0, description="Beams this close to either edge of the dead angle can see a disc."
    )
    rim_half_width_m: float = Field(
        0.16, gt=0.0, le=5.0, description="Lateral distance of the discs from the scan plane's centre."
    )
    profile_time_jitter_s: float = Field(
        2e-5, ge=0.0, le=1e-3, description="Gaussian error of each profile's real start against k / rate."
    )


class SimTlsConfig(_Section):
    """The simulated terrestrial reference survey: tripod stations along the path, merged."""

    stations: int = Field(8, ge=1, le=100, description="Tripod stations (the paper used 8).")
    angular_step_deg: float = Field(0.25, description="Azimuth and elevation step of each scan.")
    height_m: float = Field(1.5, gt=0.0, le=10.0, description="Scanner height above the floor.")
    lateral_offset_m: float = Field(0.5, ge=0.0, le=20.0, description="Stations alternate this far left/right.")
    range_noise_m: float = Field(0.001, ge=0.0, le=1.0, description="Gaussian range noise, one sigma.")
    min_range_m: float = Field(0.6, ge=0.0, description="Shorter returns are dropped.")
    max_range_m: float = Field(120.0, gt=0.0, description="Longer returns are dropped.")
    offset_xyz_m: tuple[float, float, float] = Field(
        (12.0, -5.0, 1.5), description="World origin in the TLS frame, metres."
    )
    yaw_deg: float = Field(35.0, description="Rotation of the TLS frame about z.")
    tilt_deg: float = Field(0.2, ge=-10.0, le=10.0, description="Small tilt about x (levelling error).")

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


class SimulateConfig(_Section):
    """``simulate``: a rolling-scanner capture with ground truth and a TLS reference."""

    scene: str = Field("carpark", description="Built-in scene name, or a scene .toml / mesh file.")
    duration_s: float = Field(30.0, description="Length of the capture, seconds.")
    seed: int = Field(0, ge=0, description="Seed of every random element.")
    floor_relief_scale: float = Field(
        1.0, ge=0.0, le=10.0, description="Scales the scene's floor slopes and drains; 0 = flat."
    )
    truth_rate_hz: float = Field(1000.0, description="Rate of the full-rate truth theta and trajectory.")
    cloud_formats: tuple[CloudFormat, ...] = Field(
        (CloudFormat.PLY,),
        description="Formats of truth_cloud and tls_reference (PLY writes fastest; add laz for a compact copy).",
    )
    motion: SimMotionConfig = SimMotionConfig()
    sensor: SimSensorConfig = SimSensorConfig()
    tls: SimTlsConfig = SimTlsConfig()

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


class JerkLoss(str, Enum):
    QUADRATIC = "quadratic"
    HUBER = "huber"
    L1 = "l1"


class DataLoss(str, Enum):
    QUADRATIC = "quadratic"
    HUBER = "huber"
    CAUCHY = "cauchy"


class RefineSolver(str, Enum):
    GAUSS_NEWTON = "gauss-newton"  # robust Gauss-Newton, one sparse QP (CasADi piqp) per step
    IPOPT = "ipopt"  # the slow reference: IPOPT on the exact problem


class RefineModel(str, Enum):
    """The trajectory model ``vilma-opt refine`` fits (``--model``)."""

    THETA = "theta"  # the paper's: theta(t) on a flat floor, rolling straight (Eq. 5 and 8)
    SLOPE_HEADING = "slope-heading"  # theta plus floor pitch and roll, heading, drift, elevation ([slope])


class RefineConfig(_Section):
    """The CasADi refinement of theta(t) (``vilma-opt refine``)."""

    jerk_loss: JerkLoss = Field(
        JerkLoss.HUBER,
        description="Penalty on angular jerk (jumps in acceleration); l1 is solved by IPOPT.",
    )
    jerk_scale_rad_s3: float = Field(1000.0, gt=0, description="Jerk that costs one 'sigma'.")
    jerk_huber_delta: float = Field(3.0, gt=0, description="Huber corner, in jerk_scale units.")
    data_loss: DataLoss = Field(
        DataLoss.CAUCHY,
        description="Robust loss on floor residuals (Cauchy: a bonnet or drain loses its pull).",
    )
    data_robust_delta: float = Field(3.0, gt=0, description="Robust-loss corner, in residual sigmas.")
    floor_flatness_m: float = Field(0.001, gt=0, description="How far the floor departs from a plane.")
    range_noise_m: float = Field(0.002, gt=0, description="Range noise floor for the floor fits.")
    floor_gate_m: float = Field(0.10, gt=0, description="Floor candidates: |height| under the guess.")
    floor_gate_refined_m: float = Field(
        0.03, gt=0, description="The same gate once theta is refined (outer iterations 2+)."
    )
    max_floor_range_m: float = Field(
        1.5, gt=0, description="Floor returns farther are not used (curved floors: keep it local)."
    )
    min_floor_points: int = Field(8, ge=3, description="Fewest floor points for one observation.")
    outer_iterations: int = Field(2, ge=1, le=20, description="Floor re-extractions after solving.")
    max_iterations: int = Field(50, ge=1, description="Gauss-Newton steps per solve.")
    solver: RefineSolver = Field(RefineSolver.GAUSS_NEWTON, description="gauss-newton or ipopt.")
    allow_backwards: bool = Field(False, description="Drop the monotonic constraint.")
    min_turns: float = Field(
        1.0, ge=0, description="Fewer turns than this is an error (the phase is never tracked round)."
    )
    start_anchor_sigma_rad: float = Field(
        0.002,
        ge=0,
        description=(
            "With estimate.initial_phase = zero (the paper's theta(0) = 0), hold theta at the first "
            "profile to 0 within this; 0 turns the anchor off. At rest near theta = 0 the floor cannot "
            "tell the angle (its distance is flat there), so the start needs the paper's assumption."
        ),
    )
    window_profiles: int = Field(30000, ge=100, description="Profiles per solver window.")
    window_overlap_profiles: int = Field(1500, ge=10, description="Overlap on each side of a window.")
    weak_sigma_rad: float = Field(
        0.005,
        gt=0,
        description=(
            "Report stretches where theta's standard deviation exceeds this as weak (5 mrad moves a "
            "point 5 cm at 10 m range)."
        ),
    )
    model: RefineModel = Field(
        RefineModel.THETA,
        description="theta (flat floor, straight line) or slope-heading (the [slope] section).",
    )


class SlopeSource(str, Enum):
    """What the slope-heading model may observe (``vilma-opt refine --model slope-heading``)."""

    FLOOR = "floor"  # the floor line near the wheel: theta relative to the floor
    CEILING = "ceiling"  # horizontal surfaces above (a ceiling, beam soffits): world theta, roll, height
    VERTICALS = "verticals"  # planar vertical faces (pillars, walls) stay vertical: pitch and roll
    REGISTRATION = "registration"  # per-turn sweeps registered point-to-plane: heading, drift, all


class SlopeConfig(_Section):
    """The slope-heading trajectory model (``refine.model = "slope-heading"``): theta
    plus the floor's pitch and roll, the heading, and the contact's lateral drift and elevation
    along the distance rolled (see :mod:`vilma_opt.slope`)."""

    sources: tuple[SlopeSource, ...] = Field(
        (SlopeSource.FLOOR, SlopeSource.CEILING, SlopeSource.VERTICALS, SlopeSource.REGISTRATION),
        description="Observation sources used; the floor is always needed.",
    )
    knot_step_m: float = Field(0.25, gt=0.01, le=10.0, description="Knot spacing of the slow states along s.")
    outer_iterations: int = Field(4, ge=1, le=20, description="Re-associations (levels, pairs) and solves.")
    max_iterations: int = Field(30, ge=1, le=1000, description="Gauss-Newton steps per solve.")
    robust_delta: float = Field(3.0, gt=0, description="Cauchy corner of every data term, in sigmas.")
    range_noise_m: float = Field(0.002, gt=0, le=0.1, description="Range noise floor of the surface fits.")
    surface_beam_step_deg: float = Field(0.28, gt=0, le=10.0, description="Floor/ceiling candidates: one per this angle.")
    floor_gate_m: float = Field(0.05, gt=0, le=1.0, description="Floor returns: |height| under the 1-DoF theta.")
    floor_max_range_m: float = Field(1.5, gt=0, le=20.0, description="Floor returns farther are not used.")
    floor_max_lateral_m: float = Field(
        1.5, gt=0, le=20.0, description="Floor returns farther sideways are not used."
    )
    floor_flatness_m: float = Field(0.002, gt=0, le=0.1, description="Floor shape the model does not follow.")
    ceiling_min_height_m: float = Field(1.9, gt=0, le=50.0, description="Ceiling returns: this high above the contact.")
    ceiling_max_range_m: float = Field(6.0, gt=0, le=100.0, description="Ceiling returns farther are not used.")
    ceiling_clip_m: float = Field(0.2, gt=0, le=5.0, description="First clip of a ceiling line about its median.")
    ceiling_flatness_m: float = Field(0.003, gt=0, le=0.1, description="How far a ceiling level departs from a plane.")
    level_min_share: float = Field(
        0.05, gt=0, le=1.0, description="A horizontal level needs this share of the ceiling observations."
    )
    level_gate_m: float = Field(0.02, gt=0, le=1.0, description="Ceiling observations this close join a level.")
    level_tilt_sigma_rad: float = Field(
        1e-4, gt=0, le=1.0,
        description="Prior on a level's tilt: ~0 holds ceilings level; ~0.05 for ramps (vertical faces decide).",
    )
    min_surface_points: int = Field(15, ge=3, le=10_000, description="Fewest returns of one surface line.")
    max_line_spread_m: float = Field(
        0.006, gt=0, le=1.0, description="Surface lines whose returns scatter more are left out (two levels)."
    )
    sweep_turns: float = Field(1.0, gt=0.1, le=10.0, description="Turns of the wheel per sweep.")
    sweep_beam_step_deg: float = Field(0.5, gt=0, le=10.0, description="Sweep samples: one beam per this angle.")
    sweep_min_range_m: float = Field(0.6, ge=0, le=100.0, description="Sweep returns nearer are not used.")
    sweep_max_range_m: float = Field(15.0, gt=0, le=500.0, description="Sweep returns farther are not used.")
    sweep_voxel_m: float = Field(0.15, gt=0.01, le=5.0, description="Sweep subsample: one return per voxel.")
    sweep_max_points: int = Field(8000, ge=100, le=1_000_000, description="Most samples kept per sweep.")
    registration_lags: tuple[int, ...] = Field((1, 2), description="Register sweep k with sweeps k + lag.")
    registration_gates_m: tuple[float, ...] = Field(
        (0.3, 0.15, 0.08, 0.05), description="Pair distance gate per outer iteration (last one repeats)."
    )
    registration_max_pairs: int = Field(1500, ge=10, le=1_000_000, description="Point pairs per sweep pair.")
    registration_sigma_m: float = Field(
        0.03, gt=0, le=1.0, description="Point-to-plane residual scale (pairs of one surface err together)."
    )
    max_incidence_deg: float = Field(
        70.0, gt=0, le=90.0, description="Pairs: returns hitting their surface more obliquely are left out."
    )
    vertical_max_tilt_deg: float = Field(4.0, gt=0, le=45.0, description="Faces this near vertical are priors.")
    vertical_min_height_m: float = Field(0.3, gt=0, le=10.0, description="Paired face points differ this in height.")
    vertical_max_dtheta_rad: float = Field(
        0.5, gt=0, le=7.0, description="Face pairs: both returns seen within this turn (tilt, not drift)."
    )
    vertical_max_pairs: int = Field(1500, ge=10, le=1_000_000, description="Face pairs per sweep.")
    vertical_sigma_m: float = Field(0.015, gt=0, le=1.0, description="Face-pair residual scale.")
    pitch_curvature_sigma: float = Field(0.05, gt=0, description="Prior: pitch's second derivative, rad/m^2.")
    roll_curvature_sigma: float = Field(0.05, gt=0, description="Prior: roll's second derivative, rad/m^2.")
    heading_curvature_sigma: float = Field(0.01, gt=0, description="Prior: heading's second derivative, rad/m^2.")
    absolute_sigma_rad: float = Field(0.2, gt=0, description="Weak prior on pitch and roll where nothing sees them.")
    kinematic_sigma_m: float = Field(1e-5, gt=0, le=0.01, description="Tie of lateral and elevation to the angles.")
    window_m: float = Field(
        30.0, ge=5.0, le=100_000.0, description="Longer paths are solved in windows this long (bounded memory)."
    )
    window_overlap_m: float = Field(8.0, ge=1.0, le=1000.0, description="Overlap on each side of a window.")

    @field_validator("registration_lags")
    @classmethod
    def _lags(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(k < 1 or k > 50 for k in v):
            raise ValueError("registration lags must lie in [1, 50]")
        return v

    @field_validator("registration_gates_m")
    @classmethod
    def _gates(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or any(not 0.001 <= g <= 10.0 for g in v):
            raise ValueError("registration_gates_m needs one or more gates in [0.001, 10] m")
        return v

    @model_validator(mode="after")
    def _floor_needed(self) -> SlopeConfig:
        if SlopeSource.FLOOR not in self.sources:
            raise ValueError("slope.sources must include 'floor' (theta is relative to the floor)")
        if self.sweep_min_range_m >= self.sweep_max_range_m:
            raise ValueError("need sweep_min_range_m < sweep_max_range_m")
        if self.window_overlap_m >= self.window_m:
            raise ValueError("need window_overlap_m < window_m")
        return self


class RegistrationBackend(str, Enum):
    """Fine registration of a cloud to its reference (``vilma-opt compare``)."""

    OPEN3D = "open3d"  # Open3D point-to-plane ICP, multi-scale, robust (Tukey) kernel
    KISS_ICP = "kiss-icp"  # KISS-ICP: voxel hash map, point-to-point ICP, adaptive threshold
    BOTH = "both"  # run both, report both and whether they agree; open3d's result is used


class CoarseAlignment(str, Enum):
    FPFH_RANSAC = "fpfh-ransac"  # Open3D FPFH features + RANSAC: no hint needed
    NONE = "none"  # start fine registration from the identity (or --initial-transform)


class CompareConfig(_Section):
    """``vilma-opt compare``: a cloud against a TLS reference (registration, metrics, drift)."""

    backend: RegistrationBackend = Field(RegistrationBackend.OPEN3D, description="open3d, kiss-icp or both.")
    coarse: CoarseAlignment = Field(
        CoarseAlignment.FPFH_RANSAC, description="Coarse alignment when no initial transform is given."
    )
    coarse_voxel_m: float = Field(0.3, gt=0.01, le=5.0, description="Voxel for FPFH + RANSAC.")
    ransac_max_iterations: int = Field(100_000, ge=100, le=100_000_000, description="RANSAC trials.")
    ransac_confidence: float = Field(0.999, gt=0.0, lt=1.0, description="RANSAC stops at this confidence.")
    seed: int = Field(0, ge=0, description="Seed of RANSAC and of every random subset.")
    icp_voxels_m: tuple[float, ...] = Field(
        (0.25, 0.1, 0.05), description="Open3D ICP scales, coarse to fine; correspondences within 3 voxels."
    )
    icp_max_iterations: int = Field(50, ge=1, le=10_000, description="Open3D ICP iterations per scale.")
    icp_max_points: int = Field(
        400_000, ge=1000, description="Source points per ICP scale (a seeded random subset beyond)."
    )
    kiss_voxels_m: tuple[float, ...] = Field(
        (0.25, 0.1), description="KISS-ICP voxel hash map sizes, coarse to fine (its search reaches ~1 voxel)."
    )
    kiss_max_points_per_voxel: int = Field(20, ge=1, le=1000, description="KISS-ICP map points per voxel.")
    kiss_initial_threshold_m: float = Field(
        0.5, gt=0, le=50.0, description="KISS-ICP adaptive threshold before any model deviation is seen."
    )
    kiss_min_motion_m: float = Field(
        0.0005, gt=0, le=1.0, description="Rounds stop when a round moves the cloud less than this."
    )
    kiss_max_rounds: int = Field(30, ge=1, le=1000, description="KISS-ICP registration rounds at most.")
    align_first_m: float = Field(
        0.0, ge=0.0, le=10_000.0, description="Align on cloud points with 0 <= y <= this only; 0 = all."
    )
    evaluation_distance_m: float = Field(
        0.1, gt=0, le=10.0, description="Fitness and residuals of every backend: pairs closer than this."
    )
    disagree_translation_m: float = Field(
        0.005, gt=0, description="Backends disagree when their results differ more (at the cloud centre)."
    )
    disagree_rotation_deg: float = Field(0.01, gt=0, le=180.0, description="... or differ more in rotation.")
    overlap_distance_m: float = Field(
        0.5, gt=0, le=100.0, description="Cloud distances above this count as outside the overlap."
    )
    m3c2: bool = Field(True, description="M3C2 distances with py4dgeo (skipped with a note if missing).")
    m3c2_core_spacing_m: float = Field(0.5, gt=0.01, le=100.0, description="Core points: one per voxel.")
    m3c2_cylinder_radius_m: float = Field(0.1, gt=0, le=10.0, description="M3C2 projection cylinder radius.")
    m3c2_normal_radii_m: tuple[float, ...] = Field(
        (0.2, 0.4, 0.8), description="M3C2 multi-scale normal radii (from the reference)."
    )
    m3c2_max_distance_m: float = Field(0.5, gt=0, le=100.0, description="M3C2 cylinder half length.")
    pillar_slice_bottom_m: float = Field(0.05, ge=0.0, le=5.0, description="Slice bottom above the floor.")
    pillar_slice_height_m: float = Field(0.25, gt=0.01, le=5.0, description="Slice height (paper: 25 cm).")
    pillar_min_size_m: float = Field(0.25, gt=0.0, description="Pillar cross-section sides at least this.")
    pillar_max_size_m: float = Field(2.0, gt=0.0, description="... and at most this.")
    pillar_min_height_m: float = Field(
        1.8, gt=0.0, le=50.0, description="A pillar's faces reach this height above the floor (cars do not)."
    )
    pillar_match_m: float = Field(
        1.0, gt=0.0, le=20.0, description="Cloud and reference pillars closer than this are the same."
    )
    tilt_top_m: float = Field(2.0, gt=0.1, le=50.0, description="Faces fitted for tilt up to this height.")
    drift_slice_m: float = Field(2.0, gt=0.1, le=100.0, description="Length of a drift slice along y.")
    drift_step_m: float = Field(1.0, gt=0.05, le=100.0, description="Step between drift slices.")
    drift_corridor_m: float = Field(
        8.0, gt=0.1, le=1000.0, description="Drift slices use points with |x| under this."
    )
    trajectory_delta_m: float = Field(
        10.0, gt=0.0, le=10_000.0, description="Drift per this many metres (evo --delta_unit m)."
    )

    @field_validator("icp_voxels_m", "kiss_voxels_m")
    @classmethod
    def _scales(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or any(not 0.005 <= s <= 10.0 for s in v):
            raise ValueError("needs one or more voxel sizes in [0.005, 10] m")
        if any(b > a for a, b in zip(v, v[1:])):
            raise ValueError("voxel sizes must run from coarse to fine (non-increasing)")
        return v

    @field_validator("m3c2_normal_radii_m")
    @classmethod
    def _radii(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or any(not 0.0 < r <= 100.0 for r in v):
            raise ValueError("m3c2_normal_radii_m needs one or more radii in (0, 100] m")
        return v

    @model_validator(mode="after")
    def _sizes(self) -> CompareConfig:
        if self.pillar_min_size_m >= self.pillar_max_size_m:
            raise ValueError("need pillar_min_size_m < pillar_max_size_m")
        if self.tilt_top_m <= self.pillar_slice_bottom_m + self.pillar_slice_height_m:
            raise ValueError("tilt_top_m must lie above the pillar slice")
        if self.drift_step_m > self.drift_slice_m:
            raise ValueError("drift_step_m must not exceed drift_slice_m (slices would leave gaps)")
        return self


class VilmaConfig(_Section):
    """The whole configuration; one section per pipeline stage."""

    device: DeviceConfig = DeviceConfig()
    input: InputConfig = InputConfig()
    output: OutputConfig = OutputConfig()
    simulate: SimulateConfig = SimulateConfig()
    estimate: EstimateConfig = EstimateConfig()
    start: StartConfig = StartConfig()
    reconstruct: ReconstructConfig = ReconstructConfig()
    filter: FilterConfig = FilterConfig()
    refine: RefineConfig = RefineConfig()
    slope: SlopeConfig = SlopeConfig()
    compare: CompareConfig = CompareConfig()


def parse_override(text: str) -> tuple[list[str], Any]:
    """``section.key=value`` -> (["section", "key"], value); value parsed as a TOML literal."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def _apply(data: dict[str, Any], path: list[str], value: Any) -> None:
    node = data
    for part in path[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {'.'.join(path)}: {part} is not a section")
    node[path[-1]] = value


def _one_line(err: ValidationError) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "config"
    msg = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        msg = "unknown key (check its spelling and section)"
    more = f" (and {err.error_count() - 1} more problems)" if err.error_count() > 1 else ""
    return f"{loc}: {msg}{more}"


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> VilmaConfig:
    """Read a TOML config (or the defaults when ``path`` is None) and apply ``--set`` overrides."""
    data: dict[str, Any] = {}
    where = "defaults"
    if path is not None:
        where = str(path)
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
        except OSError as exc:  # a folder, no permission, ...
            raise ConfigError(f"{path}: cannot read the config file ({exc.strerror or exc})") from None
    for text in overrides:
        keys, value = parse_override(text)
        _apply(data, keys, value)
    try:
        return VilmaConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{where}: {_one_line(exc)}") from None


def config_to_toml(config: VilmaConfig) -> str:
    """The resolved configuration as TOML, as written beside every run's outputs."""
    import tomli_w

    return tomli_w.dumps(config.model_dump(mode="json"))
