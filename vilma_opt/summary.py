"""Human-readable facts about captures and clouds, as (label, value) rows for tables and reports."""

from __future__ import annotations

import numpy as np

from .model import Capture, Cloud


def describe_capture(capture: Capture) -> list[tuple[str, str]]:
    angles = capture.angle_rad[capture.valid]
    fov = float(np.degrees(np.ptp(angles))) if angles.size else float("nan")
    t0 = capture.profile_t_s[0]
    return [
        ("profiles", f"{capture.n_profiles:,}"),
        ("beams per profile", f"{capture.n_beams:,}"),
        ("points", f"{capture.valid.size:,} ({capture.n_valid:,} valid)"),
        ("duration", f"{capture.duration_s:.3f} s"),
        ("time span", f"{t0:.6f} .. {capture.profile_t_s[-1]:.6f} s"),
        ("profile rate", f"{capture.profile_rate_hz:.3f} Hz"),
        ("field of view (valid beams)", f"{fov:.2f} deg"),
        ("invalid share", f"{100 * capture.invalid_fraction:.2f} %"),
        ("source", capture.source),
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
        ("source profiles", f"{int(cloud.profile_index.max()) + 1:,}" if has_profiles else "unknown"),
    ]
