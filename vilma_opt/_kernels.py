"""Compiled inner loops (numba) for the few steps that are sequential by nature.

The paper's sin(theta) score (Sec. 3.3) is a running sum that resets on every accepted point:
each decision depends on the one before, so it cannot be vectorised, and a Python loop runs at
~2-4 M points/s, which for an hour-long capture (2.9 billion points) is a quarter of an hour.
numba compiles the loop once (cached on disk) and runs it at ~300 M points/s.

No kernel of the package releases the GIL (``nogil``): with it released, the CLI's SIGTERM and
SIGINT handlers ran inside the compiled call and ended it in a SystemError or a segmentation
fault (found by tests/test_interrupt.py); nothing here runs in threads.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _sin_score(s: np.ndarray, limit: float, clamped: bool, total: float, started: bool):
    keep = np.empty(s.size, np.bool_)
    for i in range(s.size):
        if started:
            total = (total if total < limit else 0.0) + s[i]
            if clamped and total < 0.0:
                total = 0.0
        else:  # the first point: S = its own value (itertools.accumulate's first element)
            total = s[i]
            started = True
        keep[i] = total >= limit
    return keep, total


def sin_score_keep(
    s: np.ndarray, limit: float, *, clamped: bool, total: float | None = None
) -> tuple[np.ndarray, float]:
    """Keep mask of the cumulative score over ``s`` (in time order) and S after the last point.

    S_i = (S_{i-1} if S_{i-1} < limit else 0) + s_i (clamped at 0 when ``clamped``); point i is
    kept when S_i >= limit. ``total``: S before the first value (None: the first value starts S).
    """
    values = np.ascontiguousarray(s, dtype=np.float64)
    keep, end = _sin_score(values, float(limit), bool(clamped), 0.0 if total is None else float(total),
                           total is not None)
    return keep, float(end)


def warm_up() -> None:
    """Load every compiled kernel of the package (from numba's disk cache, or compile it).

    The CLI calls this before it installs its SIGTERM/SIGINT handlers: a signal that lands
    while numba loads a kernel on its first call leaves the dispatcher half-built, and the call
    then ends in a segmentation fault (found by tests/test_interrupt.py). Each kernel runs once
    on a few values of the types the pipeline passes.
    """
    from .model import Capture
    from .config import DeviceConfig, StartConfig
    from .start import StartScanner
    from .start.branch import BranchObservations, solve_branch

    sin_score_keep(np.zeros(2), 1.0, clamped=False)
    sin_score_keep(np.zeros(2), 1.0, clamped=True, total=0.0)
    device = DeviceConfig()
    n, b = 3, 16
    angle = np.linspace(-2.5, 2.5, b)
    chunk = Capture(
        profile_t_s=np.arange(n) / 95.0, angle_rad=np.broadcast_to(angle, (n, b)), range_m=np.ones((n, b)),
        intensity=np.zeros((n, b), np.float32), valid=np.ones((n, b), bool),
        point_dt_s=np.zeros((n, b), np.float32),
    )
    scanner = StartScanner(b, device, StartConfig())
    scanner.add(chunk)
    t = np.array([0.0, 0.01])
    obs = BranchObservations(t, np.array([[1.0], [0.5]]), np.full((2, 1), 0.1), np.zeros((2, 1)),
                             np.array([0, 1], np.int8))
    solve_branch(obs, 0.0, 0.05, 95.0, rest=np.array([True]), moving=np.array([False]), rest_t_s=np.array([0.005]))
