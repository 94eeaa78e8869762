"""The result of a slope-heading solve: theta and the slow states with their sigmas, what each
source contributed, and the JSON-ready report."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..model import ThetaSeries, Trajectory
from .kinematics import STATE_NAMES, SlopeHeadingModel, SlowStates
from .states_csv import write_states_csv

_STATE_UNITS = {"pitch": "rad", "roll": "rad", "heading": "rad", "lateral": "m", "elevation": "m"}


@dataclass(frozen=True, eq=False)
class SlopeHeadingResult:
    """The slope-heading solve: theta (with sigma), the slow states (with sigma) and its facts.

    ``model`` places any return (:meth:`SlopeHeadingModel.points`); ``states`` holds pitch(s),
    roll(s), heading(s), lateral(s), elevation(s) on the knots ``states.knots_m`` with their
    one-sigma ``states.sigma``. ``contributions[source][state]`` is the factor by which the
    median sigma of that state (or of theta) grows when the source is left out (inf: the state is
    then unobserved but for the priors); ``information_share`` the source's share of the
    Gauss-Newton information on each state; ``change_sigmas`` the one-sigma of the heading's and
    the lateral drift's change over 10 m. The sigmas are Laplace approximations at the assumed
    residual scales (floor and ceiling flat to 2-3 mm, pairs scattering 1.5-3 cm): on the
    simulator's exactly flat surfaces they are 3-10x the errors actually made.
    """

    model: SlopeHeadingModel
    levels_m: np.ndarray  # heights of the horizontal levels (ceiling, soffits) at the path's middle
    status: str
    iterations: int
    cost_by_source: dict[str, float]
    contributions: dict[str, dict[str, float]]
    information_share: dict[str, dict[str, float]]
    counts: dict[str, Any]
    seconds: dict[str, float]
    outer_history: list[dict[str, Any]] = field(default_factory=list)
    # heading / lateral change over 10 m
    change_sigmas: dict[str, float] = field(default_factory=dict)

    # -- the Placement protocol (vilma_opt.reconstruct): the cloud, the poses, the own outputs

    def place_fn(self, chunk=None):
        return self.model.place_fn(chunk)

    def trajectory(self) -> Trajectory:
        return self.model.trajectory()

    def extra_outputs(self) -> dict[str, Callable[[Path], None]]:
        return {"slope_states.csv": lambda path: write_states_csv(path, self.states)}

    def report_sections(self) -> dict[str, Any]:
        return {"slope_heading": self.report()}

    @property
    def theta(self) -> ThetaSeries:
        return self.model.theta

    @property
    def states(self) -> SlowStates:
        return self.model.states

    def state(self, name: str, s_m: np.ndarray | None = None) -> np.ndarray:
        """One state (``pitch``, ``roll``, ``heading``, ``lateral``, ``elevation``) at s
        (default: knots)."""
        j = STATE_NAMES.index(name)
        s = self.states.knots_m if s_m is None else np.asarray(s_m, float)
        return self.states.at(s)[:, j]

    def state_sigma(self, name: str, s_m: np.ndarray | None = None) -> np.ndarray:
        j = STATE_NAMES.index(name)
        sig = self.states.sigma
        if sig is None:
            return np.full(self.states.n_knots if s_m is None else np.size(s_m), np.nan)
        if s_m is None:
            return sig[:, j]
        return np.interp(s_m, self.states.knots_m, sig[:, j])

    def seen_range_m(self) -> tuple[float, float]:
        """The distance rolled covered by the capture."""
        s = self.model.r0_m * self.theta.theta_rad
        return float(s.min()), float(s.max())

    def report(self) -> dict[str, Any]:
        """JSON-ready facts: states along the path (summary), their uncertainty, the sources."""
        lo, hi = self.seen_range_m()
        knots = self.states.knots_m
        inside = (knots >= lo) & (knots <= hi)
        summary = {}
        for j, name in enumerate(STATE_NAMES):
            v = self.states.values[inside, j]
            sig = (
                self.states.sigma[inside, j]
                if self.states.sigma is not None
                else np.full(v.size, np.nan)
            )
            summary[name] = {
                "unit": _STATE_UNITS[name],
                "min": float(v.min()),
                "max": float(v.max()),
                "sigma_median": float(np.nanmedian(sig)),
                "sigma_max": float(np.nanmax(sig)),
            }
        sig_t = (
            self.theta.sigma_rad
            if self.theta.sigma_rad is not None
            else np.full(len(self.theta), np.nan)
        )
        return {
            "model": "slope-heading",
            "status": self.status,
            "iterations": self.iterations,
            "knot_step_m": self.states.step_m,
            "knots": self.states.n_knots,
            "distance_rolled_m": hi - lo,
            "states": summary,
            "theta_sigma_rad": {
                "median": float(np.nanmedian(sig_t)),
                "p95": float(np.nanpercentile(sig_t, 95)),
            },
            "change_10m_sigma": self.change_sigmas,
            "ceiling_levels_m": [float(v) for v in self.levels_m],
            "ceiling_level_tilts_mrad": self.outer_history[-1].get("level_tilts_mrad", [])
            if self.outer_history
            else [],
            "cost_by_source": self.cost_by_source,
            "contributions_sigma_growth_without_source": self.contributions,
            "information_share": self.information_share,
            "counts": self.counts,
            "seconds": self.seconds,
            "outer_iterations": self.outer_history,
        }
