"""report.json's refine section (RefineResult.report): every fact it states, from a result built
by hand so that each value is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vilma_opt.model import ThetaSeries
from vilma_opt.refine.api import RefineResult
from vilma_opt.refine.observe import FloorObservations
from vilma_opt.refine.solvers import Solution

T = np.arange(12) * 0.1 + 4e-5  # the report rounds times to 0.1 ms


def _result() -> RefineResult:
    """12 profiles over 2 turns; profiles 4-6 without floor; 4-7 and 10 weak (sigma above
    0.02 rad; profile 2 at exactly 0.02 is not); two observations down-weighted; one push, one
    brake."""
    sigma = np.full(12, 0.001)
    sigma[[4, 5, 6, 7, 10]] = [0.05, 0.06, 0.07, 0.08, 0.09]
    sigma[2] = 0.02
    seen = np.array([0, 0, 1, 2, 3, 7, 8, 9, 10, 11])
    obs = FloorObservations(
        t_s=T[seen] + 0.00102,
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
        theta=ThetaSeries(T, 1.0 + np.linspace(0, 4 * math.pi, 12), sigma),
        solution=solution,
        observations=obs,
        data_weight=np.array([1.0, 0.2, 1.0, 1.0, 0.49, 1.0, 0.5, 1.0, 1.0, 1.0]),
        push_t_s=np.array([0.12345]),
        seconds={"solve": 0.25},
        windows=1,
        outer_history=[{"pass": 1}],
        brake_t_s=np.array([0.56789]),
        floor_misfit=0.75,
    )


def test_report_states_each_fact():
    result = _result()
    report = result.report()
    assert report == result.report(weak_sigma_rad=0.02)  # the default
    assert report == {
        "solver": "gauss-newton",
        "status": "converged",
        "iterations": 7,
        "windows": 1,
        "cost": 12.5,
        "cost_terms": {"data": 10.0, "jerk": 2.5},
        "floor_misfit": 0.75,
        "profiles": 12,
        "observations": 10,
        "profiles_without_floor": 3,
        "no_floor_intervals_s": [[0.4, 0.6]],  # runs of >= 3 profiles
        "pushes": 1,
        "push_times_s": [0.123],
        "brakes": 1,
        "brake_times_s": [0.568],
        "downweighted_observations": 2,  # weights below 0.5
        "downweighted_times_s": [0.0011, 0.3011],
        "weak_sigma_rad": 0.02,
        "weak_profiles": 5,
        "weak_intervals_s": [[0.4, 0.7], [1.0, 1.0]],  # runs of >= 1 profile
        # 12 sigmas: six of 1 mrad, 20 mrad, 50..90 mrad
        "theta_sigma_rad": {"median": 0.0105, "p95": pytest.approx(0.0845), "max": 0.09},
        "turns": pytest.approx(2.0),
        "seconds": {"solve": 0.25},
        "outer_iterations": [{"pass": 1}],
    }


def test_long_lists_are_cut_to_their_limits():
    """report.json stays small: at most 200 push, brake and down-weighted times and 500
    intervals, while the counts stay whole."""
    n = 1200
    t = np.arange(n) * 0.01
    sigma = np.where(np.arange(n) % 2 == 0, 0.05, 0.001)  # 600 weak runs
    obs = FloorObservations(
        t_s=t,
        a_m=np.full(n, -0.3),
        b_m=np.zeros(n),
        sigma_m=np.full(n, 1e-4),
        n_points=np.full(n, 20),
        profile=np.arange(n),
        spread_m=np.zeros(n),
    )
    r = _result()
    many = RefineResult(
        theta=ThetaSeries(t, np.linspace(0, 10, n), sigma),
        solution=r.solution,
        observations=obs,
        data_weight=np.zeros(n),
        push_t_s=t[:300],
        seconds={},
        windows=1,
        brake_t_s=t[:300],
    )
    report = many.report()
    assert report["pushes"] == report["brakes"] == 300
    assert len(report["push_times_s"]) == len(report["brake_times_s"]) == 200
    assert report["downweighted_observations"] == n and len(report["downweighted_times_s"]) == 200
    assert report["weak_profiles"] == 600 and len(report["weak_intervals_s"]) == 500


def test_report_without_sigma_and_a_short_gap():
    """No sigma: nothing is weak and the sigma summary is NaN; a gap of 2 profiles without floor
    is counted but not listed as an interval (fewer than 3)."""
    r = _result()
    keep = (r.observations.profile < 4) | (r.observations.profile > 5)
    short = RefineResult(
        theta=ThetaSeries(T, r.theta.theta_rad),
        solution=r.solution,
        observations=FloorObservations(
            **{
                k: np.r_[getattr(r.observations, k)[keep], v]
                for k, v in zip(
                    FloorObservations.__dataclass_fields__,
                    ([0.401, 0.601], [-0.3] * 2, [0.0] * 2, [1e-4] * 2, [20] * 2, [6, 6],
                     [0.002] * 2),
                )
            }
        ),
        data_weight=np.ones(keep.sum() + 2),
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
