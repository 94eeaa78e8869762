"""Compiled inner loops (numba) for the few steps that are sequential by nature.

The paper's sin(theta) score (Sec. 3.3) is a running sum that resets on every accepted point:
each decision depends on the one before, so it cannot be vectorised, and a Python loop runs at
~2-4 M points/s, which for an hour-long capture (2.9 billion points) is a quarter of an hour.
numba compiles the loop once (cached on disk) and runs it at ~300 M points/s.

No kernel of the package releases the GIL (``nogil``): with it released, the CLI's SIGTERM and
SIGINT handlers ran inside the compiled call and ended it in a SystemError or a segmentation
fault (found by tests/io/test_atomic.py); nothing here runs in threads.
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
    keep, end = _sin_score(
        values,
        float(limit),
        bool(clamped),
        0.0 if total is None else float(total),
        total is not None,
    )
    return keep, float(end)
