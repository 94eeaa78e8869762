"""Human-readable facts about captures and clouds, as (label, value) rows for tables and reports."""

from __future__ import annotations

import numpy as np

from .model import Capture, CaptureSource, Cloud, as_source, iter_chunks


def describe_capture(
    capture: Capture | CaptureSource, chunk_profiles: int = 2048
) -> list[tuple[str, str]]:
    """Rows describing a capture, read chunk by chunk (a source of any length)."""
    src = as_source(capture)
    lo, hi, n_valid, last_dt = np.inf, -np.inf, 0, 0.0
    for _, chunk in iter_chunks(src, chunk_profiles):
        angles = chunk.angle_rad[chunk.valid]
        if angles.size:
            lo, hi = min(lo, float(angles.min())), max(hi, float(angles.max()))
        n_valid += chunk.n_valid
        last_dt = float(chunk.point_dt_s[-1].max())
    t = src.profile_t_s
    cells = src.n_profiles * src.n_beams
    fov = float(np.degrees(hi - lo)) if n_valid else float("nan")
    rate = float(1.0 / np.median(np.diff(t))) if t.size > 1 else float("nan")
    return [
        ("profiles", f"{src.n_profiles:,}"),
        ("beams per profile", f"{src.n_beams:,}"),
        ("points", f"{cells:,} ({n_valid:,} valid)"),
        ("duration", f"{t[-1] - t[0] + last_dt:.3f} s"),
        ("time span", f"{t[0]:.6f} .. {t[-1]:.6f} s"),
        ("profile rate", f"{rate:.3f} Hz"),
        ("field of view (valid beams)", f"{fov:.2f} deg"),
        ("invalid share", f"{100 * (1 - n_valid / cells):.2f} %"),
        ("source", src.source),
    ]


def describe_cloud(cloud: Cloud) -> list[tuple[str, str]]:
    n = len(cloud)
    if n == 0:
        return [("points", "0")]
    lo, hi = cloud.points_xyz.min(axis=0), cloud.points_xyz.max(axis=0)
    has_profiles = bool(np.any(cloud.profile_index >= 0))
    finite_i = cloud.intensity[np.isfinite(cloud.intensity)]
    return [
        ("points", f"{n:,}"),
        ("x range", f"{lo[0]:.3f} .. {hi[0]:.3f} m"),
        ("y range", f"{lo[1]:.3f} .. {hi[1]:.3f} m"),
        ("z range", f"{lo[2]:.3f} .. {hi[2]:.3f} m"),
        ("time span", f"{cloud.t_s.min():.6f} .. {cloud.t_s.max():.6f} s"),
        (
            "intensity",
            f"{finite_i.min():.4g} .. {finite_i.max():.4g}" if finite_i.size else "none",
        ),
        (
            "source profiles",
            f"{int(cloud.profile_index.max()) + 1:,}" if has_profiles else "unknown",
        ),
    ]
