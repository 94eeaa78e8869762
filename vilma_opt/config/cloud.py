"""The cloud stages: reconstruction (Eq. 8), the Sec. 3.3 filters and the comparison against a reference."""

from __future__ import annotations

from enum import Enum

from pydantic import Field, field_validator, model_validator

from .base import _Section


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

    backend: RegistrationBackend = Field(
        RegistrationBackend.OPEN3D, description="open3d, kiss-icp or both."
    )
    coarse: CoarseAlignment = Field(
        CoarseAlignment.FPFH_RANSAC,
        description="Coarse alignment when no initial transform is given.",
    )
    coarse_voxel_m: float = Field(0.3, gt=0.01, le=5.0, description="Voxel for FPFH + RANSAC.")
    ransac_max_iterations: int = Field(
        100_000, ge=100, le=100_000_000, description="RANSAC trials."
    )
    ransac_confidence: float = Field(
        0.999, gt=0.0, lt=1.0, description="RANSAC stops at this confidence."
    )
    seed: int = Field(0, ge=0, description="Seed of RANSAC and of every random subset.")
    icp_voxels_m: tuple[float, ...] = Field(
        (0.25, 0.1, 0.05),
        description="Open3D ICP scales, coarse to fine; correspondences within 3 voxels.",
    )
    icp_max_iterations: int = Field(
        50, ge=1, le=10_000, description="Open3D ICP iterations per scale."
    )
    icp_max_points: int = Field(
        400_000, ge=1000, description="Source points per ICP scale (a seeded random subset beyond)."
    )
    kiss_voxels_m: tuple[float, ...] = Field(
        (0.25, 0.1),
        description="KISS-ICP voxel hash map sizes, coarse to fine (its search reaches ~1 voxel).",
    )
    kiss_max_points_per_voxel: int = Field(
        20, ge=1, le=1000, description="KISS-ICP map points per voxel."
    )
    kiss_initial_threshold_m: float = Field(
        0.5,
        gt=0,
        le=50.0,
        description="KISS-ICP adaptive threshold before any model deviation is seen.",
    )
    kiss_min_motion_m: float = Field(
        0.0005, gt=0, le=1.0, description="Rounds stop when a round moves the cloud less than this."
    )
    kiss_max_rounds: int = Field(
        30, ge=1, le=1000, description="KISS-ICP registration rounds at most."
    )
    align_first_m: float = Field(
        0.0,
        ge=0.0,
        le=10_000.0,
        description="Align on cloud points with 0 <= y <= this only; 0 = all.",
    )
    evaluation_distance_m: float = Field(
        0.1,
        gt=0,
        le=10.0,
        description="Fitness and residuals of every backend: pairs closer than this.",
    )
    disagree_translation_m: float = Field(
        0.005,
        gt=0,
        description="Backends disagree when their results differ more (at the cloud centre).",
    )
    disagree_rotation_deg: float = Field(
        0.01, gt=0, le=180.0, description="... or differ more in rotation."
    )
    overlap_distance_m: float = Field(
        0.5, gt=0, le=100.0, description="Cloud distances above this count as outside the overlap."
    )
    m3c2: bool = Field(
        True, description="M3C2 distances with py4dgeo (skipped with a note if missing)."
    )
    m3c2_core_spacing_m: float = Field(
        0.5, gt=0.01, le=100.0, description="Core points: one per voxel."
    )
    m3c2_cylinder_radius_m: float = Field(
        0.1, gt=0, le=10.0, description="M3C2 projection cylinder radius."
    )
    m3c2_normal_radii_m: tuple[float, ...] = Field(
        (0.2, 0.4, 0.8), description="M3C2 multi-scale normal radii (from the reference)."
    )
    m3c2_max_distance_m: float = Field(
        0.5, gt=0, le=100.0, description="M3C2 cylinder half length."
    )
    pillar_slice_bottom_m: float = Field(
        0.05, ge=0.0, le=5.0, description="Slice bottom above the floor."
    )
    pillar_slice_height_m: float = Field(
        0.25, gt=0.01, le=5.0, description="Slice height (paper: 25 cm)."
    )
    pillar_min_size_m: float = Field(
        0.25, gt=0.0, description="Pillar cross-section sides at least this."
    )
    pillar_max_size_m: float = Field(2.0, gt=0.0, description="... and at most this.")
    pillar_min_height_m: float = Field(
        1.8,
        gt=0.0,
        le=50.0,
        description="A pillar's faces reach this height above the floor (cars do not).",
    )
    pillar_match_m: float = Field(
        1.0,
        gt=0.0,
        le=20.0,
        description="Cloud and reference pillars closer than this are the same.",
    )
    tilt_top_m: float = Field(
        2.0, gt=0.1, le=50.0, description="Faces fitted for tilt up to this height."
    )
    drift_slice_m: float = Field(
        2.0, gt=0.1, le=100.0, description="Length of a drift slice along y."
    )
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
