"""theta(t) refined by optimisation (``vilma-opt refine``), starting from the paper's estimate.

The pipeline of this stage:

1. extract floor observations from every profile with the current theta
   (:mod:`~vilma_opt.refine.observe`), from the full field of view;
2. build the robust, monotone, jerk-regularised problem (:mod:`~vilma_opt.refine.problem`) and
   solve it (:mod:`~vilma_opt.refine.solvers`), in overlapping windows for long captures
   (:mod:`~vilma_opt.refine.api`);
3. repeat 1-2 ``outer_iterations`` times, so the floor selection and the intra-profile
   correction use the refined theta;
4. estimate each theta's standard deviation from the final curvature (Laplace approximation)
   and report where the result is weak (no floor seen, down-weighted observations, pushes).
"""

from .api import (
    Blind,
    RefineResult,
    Rests,
    backwards_error,
    backwards_intervals,
    build_problem,
    collect_candidates,
    observe_options,
    refine_from_candidates,
    refine_theta,
)

__all__ = [
    "Blind",
    "RefineResult",
    "Rests",
    "backwards_error",
    "backwards_intervals",
    "build_problem",
    "collect_candidates",
    "observe_options",
    "refine_from_candidates",
    "refine_theta",
]
