"""What several slope-heading test files share: the analytic corridor, the path inside the
states' seen range, theta's RMS error."""

from __future__ import annotations

import numpy as np

from vilma_opt.testing.analytic import Corridor, analytic_capture, pushed_motion, small_device


def corridor_capture():
    dev = small_device(beams=601)
    corridor = Corridor(ceiling_m=2.5)
    return analytic_capture(pushed_motion(), 7.0, device=dev, corridor=corridor), dev


def inside(res, margin: float = 0.5) -> np.ndarray:
    lo, hi = res.seen_range_m()
    return np.linspace(lo + margin, hi - margin, 300)


def theta_rms(theta, truth) -> float:
    return float(np.sqrt(np.mean((theta.theta_rad - truth.interpolate(theta.t_s)) ** 2)))
