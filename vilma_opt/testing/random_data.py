"""Random captures and clouds on the documented beam layout and timing model, for tests of the
data model and the file formats (values are random; only shapes, layout and timing are known)."""

from __future__ import annotations

import math

import numpy as np

from vilma_opt.model import Capture, Cloud


def make_grid_capture(
    n_profiles: int = 40,
    n_beams: int = 64,
    *,
    rate_hz: float = 95.0,
    fov_deg: float = 300.0,
    invalid_share: float = 0.1,
    seed: int = 0,
    t0_s: float = 0.0,
) -> Capture:
    """A capture with random ranges on the documented beam layout and timing model."""
    rng = np.random.default_rng(seed)
    half = math.radians(fov_deg) / 2
    angles = -half + (np.arange(n_beams) + 0.5) * (2 * half / n_beams)
    share = fov_deg / 360.0
    dt = np.arange(n_beams) * share / (rate_hz * n_beams)
    valid = rng.random((n_profiles, n_beams)) >= invalid_share
    ranges = np.where(valid, rng.uniform(0.2, 30.0, (n_profiles, n_beams)), np.nan)
    return Capture(
        profile_t_s=t0_s + np.arange(n_profiles) / rate_hz,
        angle_rad=np.broadcast_to(angles, (n_profiles, n_beams)),
        range_m=ranges,
        intensity=rng.uniform(0, 1, (n_profiles, n_beams)).astype(np.float32),
        valid=valid,
        point_dt_s=np.broadcast_to(dt, (n_profiles, n_beams)),
        source="synthetic",
    )


def make_cloud(n: int = 5000, seed: int = 0) -> Cloud:
    rng = np.random.default_rng(seed)
    return Cloud(
        points_xyz=rng.uniform(-20, 20, (n, 3)),
        t_s=np.sort(rng.uniform(0, 30, n)),
        intensity=rng.uniform(0, 1, n).astype(np.float32),
        profile_index=rng.integers(0, 3000, n),
        beam_index=rng.integers(0, 8534, n).astype(np.int32),
    )
