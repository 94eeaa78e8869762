"""report.json's refine section (RefineResult.report): every fact it states, from a result built
by hand so that each value is known."""

from __future__ import annotations

import math

import numpy as np

from vilma_opt.model import ThetaSeries
from vilma_opt.refine.api import RefineResult
from vilma_opt.refine.observe import FloorObservations
from vilma_opt.refine.solvers import Solution

T = np.round(np.arange(12) * 0.1, 10)


def _result() -> RefineResult:
    """12 profiles over 2 turns; profiles 4-7 without floor (and weak, with profile 10), two
    observations down-weighted, one push, one brake."""
    sigma = np.full(12, 0.001)
    sigma[[4, 5, 6, 7, 10]] = 0.05
    seen = np.array([0, 0, 1, 2, 3, 8, 9, 10, 11])
    obs = FloorObservations(
        t_s=T[seen] + 0.001,
        a_m=np.full(seen.size, -0.3),
        b_m=np.zeros(seen.size),
        sigma_m=np.full(seen.size, 1e-4),
        n_points=np.full(seen.size, 20),
        profile=seen,
        spread_m=np.full(seen.size, 0.002),
    )
    solution = Solution(
        theta_rad=np.linspace(0, 4 * math.pi, 12),
        status="converged",
        iterations=7,
        cost=12.5,
        cost_data=10.0,
        cost_jerk=2.5,
        solver="gauss-newton",
        seconds=0.25,
    )
    return RefineResult(
        theta=ThetaSeries(T, np.linspace(0, 4 * math.pi, 12), sigma),
        solution=solution,
        observations=obs,
        data_weight=np.array([1.0, 0.2, 1.0, 1.0, 0.49, 1.0, 0.5, 1.0, 1.0]),
        push_t_s=np.array([0.12345]),
        seconds={"solve": 0.25},
        windows=1,
        outer_history=[{"pass": 1}],
        brake_t_s=np.array([0.56789]),
        floor_misfit=0.75,
    )


def test_report_states_each_fact():
    report = _result().report(weak_sigma_rad=0.02)
    assert report == {
        "solver": "gauss-newton",
        "status": "converged",
        "iterations": 7,
        "windows": 1,
        "cost": 12.5,
        "cost_terms": {"data": 10.0, "jerk": 2.5},
        "floor_misfit": 0.75,
        "profiles": 12,
        "observations": 9,
        "profiles_without_floor": 4,
        "no_floor_intervals_s": [[0.4, 0.7]],  # runs of >= 3 profiles
        "pushes": 1,
        "push_times_s": [0.123],
        "brakes": 1,
        "brake_times_s": [0.568],
        "downweighted_observations": 2,  # weights below 0.5
        "downweighted_times_s": [0.001, 0.301],
        "weak_sigma_rad": 0.02,
        "weak_profiles": 5,
        "weak_intervals_s": [[0.4, 0.7], [1.0, 1.0]],  # runs of >= 1 profile
        "theta_sigma_rad": {"median": 0.001, "p95": 0.05, "max": 0.05},
        "turns": 2.0,
        "seconds": {"solve": 0.25},
        "outer_iterations": [{"pass": 1}],
    }


def test_report_without_sigma_and_a_short_gap():
    """No sigma: nothing is weak and the sigma summary is NaN; a gap of 2 profiles without floor
    is counted but not listed as an interval (fewer than 3)."""
    r = _result()
    keep = (r.observations.profile < 5) | (r.observations.profile > 6)
    short = RefineResult(
        theta=ThetaSeries(T, r.theta.theta_rad),
        solution=r.solution,
        observations=FloorObservations(
            **{
                k: np.r_[getattr(r.observations, k)[keep], v]
                for k, v in zip(
                    FloorObservations.__dataclass_fields__,
                    ([0.401, 0.701], [-0.3] * 2, [0.0] * 2, [1e-4] * 2, [20] * 2, [4, 7], [0.002] * 2),
                )
            }
        ),
        data_weight=np.ones(11),
        push_t_s=np.zeros(0),
        seconds={},
        windows=3,
    )
    report = short.report()
    assert report["profiles_without_floor"] == 2 and report["no_floor_intervals_s"] == []
    assert report["weak_profiles"] == 0 and report["weak_intervals_s"] == []
    assert all(math.isnan(v) for v in report["theta_sigma_rad"].values())
    assert report["pushes"] == 0 and report["brakes"] == 0 and report["windows"] == 3
    assert report["downweighted_observations"] == 0 and report["outer_iterations"] == []
