"""Beyond the paper: sloped floors and rolling-direction drift (``--model slope-heading``).

The paper's Sec. 4 names the two distortions its flat-floor, straight-line model leaves: a
sloped floor is reconstructed flat (pillars and walls lean), and the hand-kept rolling direction
drifts (0.5 m in 30 m in its car park). This package extends the 1-DoF trajectory (theta) by the
quantities that model ignores, as slow functions of the distance rolled s (knots every
``slope.knot_step_m``): the floor's pitch and roll, the heading, and the contact's lateral
drift and elevation (:mod:`.kinematics`). They are observable from the scan data alone:

* **floor** (:mod:`.observe`): the floor line near the wheel gives theta relative to the floor,
  as in the 1-DoF refinement, and, seen ahead of the wheel, where the floor has gone;
* **ceiling**: horizontal surfaces above that are flat in the world while the floor is not
  give theta + pitch, the roll (a ceiling line spans metres sideways) and the elevation;
* **verticals** (:mod:`.associate`): planar near-vertical faces (pillars, walls, doors) must
  stay vertical: pitch and roll;
* **registration**: the sweeps of successive turns see the same structures; point-to-plane
  pairs between them tie the relative poses: heading and lateral drift above all.

:func:`refine_slope_heading` (:mod:`.api`) solves them jointly with theta (the cost in
:mod:`.problem`, the steps in :mod:`.solvers`: robust Gauss-Newton, banded Schur-preconditioned
steps, an active set and CasADi ``piqp`` for the monotone constraint), re-associating levels
and pairs in a few outer iterations (the first with floor and ceiling only, so that pairs are
found in a nearly right world), and reports the uncertainty of every state (Laplace
approximation) and what each source contributed (how much each state's uncertainty grows
without it). Paths longer than ``slope.window_m`` are solved in overlapping windows along s,
each tied to the previous one's heading, drift and elevation over their overlap, so memory and
time grow linearly. The result is a :class:`~vilma_opt.reconstruct.Placement`, as Eq. 8 is: it
places the cloud (chunk by chunk) and gives the TUM poses; :mod:`.states_csv` writes and reads
the states; ``--model slope-heading`` of ``vilma-opt refine`` runs all of it
(:func:`vilma_opt.run.refine_source`).

Assumptions (and where they break): the wheel does not slip; horizontal levels (a ceiling, beam
soffits) are level in the world (``slope.level_tilt_sigma_rad``; raise it on ramps, where the
ceiling follows the floor, and the vertical faces then set the pitch); faces taken as vertical
are vertical; the scene is static; the rolling direction is forward.
"""

from .api import refine_slope_heading
from .kinematics import SlopeHeadingModel, SlowStates
from .observe import collect
from .result import SlopeHeadingResult
from .states_csv import read_states_csv, write_states_csv

__all__ = [
    "SlopeHeadingModel",
    "SlopeHeadingResult",
    "SlowStates",
    "collect",
    "read_states_csv",
    "refine_slope_heading",
    "write_states_csv",
]
