"""Step one of Sec. 3.3, the sin(theta) score.

"For each point sin(theta) is added into a cumulative score
S. If S >= 1, the point is accepted and S is set to zero, otherwise the point is rejected"; the
cloud is to keep "about 40 % of its original points, so that most filtered points reside near
PTF position". Read literally (``SinScore.SIGNED``), S falls by about 2/pi per point through every
half turn with sin(theta) < 0 and then climbs back only to about zero in the next: nearly all it
keeps lies in the first half turn (5.1 % of a four-turn capture, less the longer it runs;
measured in ``tests/filtering/test_filtering.py``). Clamped at zero (``CLAMPED``) it keeps 20.2 %, all in
the first half of each turn. With ``|sin(theta)|`` (``ABS``, the default; this is also the sine of
Eq. 7's theta, which lies in [0, pi]) it keeps 40.5 % (the mean of ``1 / ceil(1 / |sin theta|)``
over a turn is 0.4047): one point in two where the scan plane is within 60 deg of horizontal and
progressively fewer towards the vertical, the PTF position (and, symmetrically, zenith up).
"Filtered points" are read as the *removed* ones: they concentrate around the vertical scan
planes. Points are scored in time order with theta at each point's time. On the simulator's
captures, which start at rest, abs keeps 37 % (``tests/filtering/test_filtering.py``).
"""

from __future__ import annotations

import math

import numpy as np

from .._kernels import sin_score_keep
from ..config import SinScore
from ..errors import DataError
from ..model import Cloud, ThetaSeries


def sin_theta_filter(
    cloud: Cloud,
    theta: ThetaSeries,
    *,
    score: SinScore = SinScore.ABS,
    accept_score: float = 1.0,
) -> np.ndarray:
    """Step one (Sec. 3.3): the (N,) keep mask of the cumulative sin(theta) score."""
    score = SinScore(score)
    order = np.argsort(cloud.t_s, kind="stable")
    s = np.sin(theta.interpolate(cloud.t_s[order]))
    if score is SinScore.ABS:
        s = np.abs(s)
    # S after adding point i's value, before the reset the acceptance causes (compiled loop).
    accepted, _ = sin_score_keep(s, float(accept_score), clamped=score is SinScore.CLAMPED)
    keep = np.empty(cloud.points_xyz.shape[0], bool)
    keep[order] = accepted
    return keep


class SinThetaStream:
    """Step one over a cloud that arrives in chunks, in time order: the score S carries over
    from one chunk to the next, so the chunks' keep masks joined equal
    :func:`sin_theta_filter` of the whole cloud (tested)."""

    def __init__(
        self, theta: ThetaSeries, *, score: SinScore = SinScore.ABS, accept_score: float = 1.0
    ):
        self.theta = theta
        self.score = SinScore(score)
        self.limit = float(accept_score)
        self.total: float | None = None  # S after the last point seen
        self.last_t_s = -math.inf

    def keep(self, cloud: Cloud) -> np.ndarray:
        """The (N,) keep mask of this chunk; its points must follow the previous chunks' in time."""
        if len(cloud) == 0:
            return np.zeros(0, bool)
        order = np.argsort(cloud.t_s, kind="stable")
        t = cloud.t_s[order]
        if t[0] < self.last_t_s:
            raise DataError("sin(theta) filter: a chunk starts before the previous one ended")
        s = np.sin(self.theta.interpolate(t))
        if self.score is SinScore.ABS:
            s = np.abs(s)
        accepted, self.total = sin_score_keep(
            s, self.limit, clamped=self.score is SinScore.CLAMPED, total=self.total
        )
        self.last_t_s = float(t[-1])
        keep = np.empty(len(cloud), bool)
        keep[order] = accepted
        return keep
