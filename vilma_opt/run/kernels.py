"""Every compiled (numba) kernel of the package loaded before a command's signal handlers are set.

The kernels live with their stages (:mod:`vilma_opt._kernels` for the sin(theta) score and
Eq. 8 per point, :mod:`vilma_opt.start.floorline` and :mod:`vilma_opt.start.branch`, the outlier
filter's :mod:`vilma_opt.filtering.octree` and :mod:`vilma_opt.filtering.moments`); this is the
one place that knows them all, so it sits above the stages.
"""

from __future__ import annotations

import numpy as np

from .._kernels import eq8_per_point, sin_score_keep
from ..config import DeviceConfig, StartConfig
from ..filtering.moments import ExactMoments
from ..filtering.octree import OctreeIndex, knn_self_stats
from ..model import Capture, ThetaSeries
from ..start import StartScanner
from ..start.branch import BranchObservations, solve_branch


def warm_up() -> None:
    """Load every compiled kernel of the package (from numba's disk cache, or compile it).

    The CLI calls this before it installs its SIGTERM/SIGINT handlers: a signal that lands
    while numba loads a kernel on its first call leaves the dispatcher half-built, and the call
    then ends in a segmentation fault (found by tests/io/test_atomic.py). Each kernel runs once
    on a few values of the types the pipeline passes.
    """

    sin_score_keep(np.zeros(2), 1.0, clamped=False)
    # Every octree kernel: the block search, the best-first walk (compiled though called with no
    # point to walk) and the walks for any query points.
    few = np.concatenate([np.zeros((3, 3)), np.full((1, 3), 1e3)])
    knn_self_stats(few, 2)
    OctreeIndex(few).query(few[:1], 2)
    ExactMoments().add(np.ones(2))
    sin_score_keep(np.zeros(2), 1.0, clamped=True, total=0.0)
    device = DeviceConfig()
    n, b = 3, 16
    angle = np.linspace(-2.5, 2.5, b)
    chunk = Capture(
        profile_t_s=np.arange(n) / 95.0,
        angle_rad=np.broadcast_to(angle, (n, b)),
        range_m=np.ones((n, b)),
        intensity=np.zeros((n, b), np.float32),
        valid=np.ones((n, b), bool),
        point_dt_s=np.zeros((n, b), np.float32),
    )
    eq8_per_point(chunk, slice(0, n), ThetaSeries(np.arange(2.0), np.arange(2.0)), 0.5, 0.1, 0.0)
    scanner = StartScanner(b, device, StartConfig())
    scanner.add(chunk)
    t = np.array([0.0, 0.01])
    obs = BranchObservations(
        t,
        np.array([[1.0], [0.5]]),
        np.full((2, 1), 0.1),
        np.zeros((2, 1)),
        np.array([0, 1], np.int8),
    )
    solve_branch(
        obs,
        0.0,
        0.05,
        95.0,
        rest=np.array([True]),
        moving=np.array([False]),
        rest_t_s=np.array([0.005]),
    )
