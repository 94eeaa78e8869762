"""theta's stated sigma tested as a calibration over random captures (issue 20): the share of
profiles whose error lies within 2 sigma, and sigma against the RMS error where the floor is
seen. The cases are :func:`benchmarks.sigma.run_case`'s (its module docstring: analytic
corridors and the simulator with the real scanner's imperfections, 0.3..3 turns/s, pushes,
stops, 1..5 mm noise), refined as ``vilma-opt refine`` does; benchmarks/results/sigma.md has
the full run.

The bounds are the issue's targets: pooled 2-sigma coverage within 90..99 % (a calibrated
Gaussian sigma gives 95.4 %; a dozen of the benchmark's captures, drawn at random from its
full run, pool to within about 1 point of 96 % (one standard deviation; the 1st..99th
percentile of such draws lies inside the band), so the band fails a scale error, not a draw),
and the median over captures of RMS(sigma) / RMS(error) where the floor is seen at most 3.
Each fails with sigma scaled by 0.3 (coverage near 70 %) or by 4 (coverage near 100 %, ratio
near 6)"""

from __future__ import annotations

import pytest

from benchmarks.sigma import TARGET_COVERAGE_2, TARGET_RATIO, run_case, summary

# Twelve of the benchmark's cases that track (no slipped turn, benchmarks.sigma.LOST_RAD),
# among its quick ones (at most 5 s of capture): six analytic (one with a stop), six simulated
# (two with floor relief and a brake), 0.5..2.3 turns/s, five starting upright.
FAST_SEEDS = (8, 12, 19, 26, 33, 34, 38, 41, 49, 63, 69, 70)


def _check(rows: list[dict], *, ratio_bounded: bool = True) -> dict:
    failed = [r["seed"] for r in rows if "tally" not in r or r["lost"]]
    assert not failed, f"cases refused, crashed or lost track: {failed}"
    s = summary(rows)
    cov = s["classes"]["all"]["coverage_2"]
    ratio = s["per_capture"]["ratio_floor_seen_median"]
    lo, hi = TARGET_COVERAGE_2
    assert lo <= cov <= hi, f"{cov:.1f} % of the profiles within 2 sigma (want {lo:g}..{hi:g} %)"
    assert not ratio_bounded or ratio <= TARGET_RATIO, (
        f"sigma is {ratio:.2f}x the RMS error where the floor is seen (median over captures)"
    )
    return s


def test_sigma_is_calibrated_on_a_dozen_random_captures():
    """Pooled 2-sigma coverage in 90..99 % and sigma at most 3x the RMS error where the floor is
    seen, over FAST_SEEDS (module docstring for the bounds)."""
    _check([run_case(seed) for seed in FAST_SEEDS])


def test_sigma_counts_the_correlated_error_of_a_floor_with_relief():
    """A floor that is not flat biases neighbouring floor observations alike; counted as
    independent they overstate what the data know (refine.api._correlation_factor). Over four
    of the benchmark's quick captures with floor relief (seeds 45, 63, 113, 117, the simulator's
    car parks) the pooled 2-sigma coverage must lie in the same 90..99 % band: without the
    factor their coverage was 66..89 % each, the pooled value near 80 %. (sigma / RMS error is
    not bounded here: on these floors the error is itself the floor's, benchmarks/results/sigma.md
    has the relief floors' own row.)"""
    _check([run_case(seed) for seed in (45, 63, 113, 117)], ratio_bounded=False)


@pytest.mark.slow
def test_sigma_is_calibrated_on_sixty_random_captures():
    """The same over the benchmark's first 60 cases that track (the others slipped a turn under
    a fast push: a failure of theta, not of its stated size, listed in sigma.md; at least 40
    must track, or the population the claim is tested on has shrunk), and no capture's coverage
    collapses: the 5th percentile of the per-capture 2-sigma coverage stays over 85 %."""
    rows = [run_case(seed) for seed in range(60)]
    tracked = [r for r in rows if "tally" in r and not r["lost"]]
    assert len(tracked) >= 40, f"only {len(tracked)} of 60 cases tracked"
    s = _check(tracked)
    assert s["per_capture"]["coverage_2_p5"] >= 85.0, s["per_capture"]
