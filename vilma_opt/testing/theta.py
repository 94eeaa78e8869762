"""theta against a truth, for the tests and the benchmarks."""

from __future__ import annotations

import math

import numpy as np


def up_to_whole_turns(error_rad: np.ndarray, median_of: np.ndarray | None = None) -> np.ndarray:
    """``error_rad`` (theta - truth) less the whole turns of its median (of ``median_of``, a
    subset of it, when given): a capture that does not start upright has no preferred turn count
    (the simulator counts its start phase in [0, 2 pi), the pipeline in [-pi, pi)), and a whole
    turn only shifts the cloud by 2 pi R0."""
    d = np.asarray(error_rad)
    ref = d if median_of is None else np.asarray(median_of)
    return d - 2 * math.pi * np.round(np.median(ref) / (2 * math.pi))
