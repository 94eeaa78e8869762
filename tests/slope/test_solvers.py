"""The slope-heading solver: the active-set step against the CasADi QP, and what carries the
pitch on a ramp (vertical faces, floor) when the ceiling may tilt or is missing."""

from __future__ import annotations

import functools

import numpy as np
import scipy.sparse as sp

from vilma_opt.config import SlopeConfig, VilmaConfig
from vilma_opt.slope import refine_slope_heading
from vilma_opt.slope.problem import Layout
from vilma_opt.slope.solvers import _MonotoneQP, _StepSolver
from vilma_opt.testing.analytic import Corridor, analytic_capture, pushed_motion, small_device

from .helpers import inside, theta_rms

# ---------------------------------------------------------------------------------- solver


def test_active_set_step_equals_the_casadi_qp():
    """Where the free step would turn theta backwards, the active-set step is the monotone QP's
    minimiser (CasADi piqp)."""
    rng = np.random.default_rng(4)
    P, K = 60, 6
    L = Layout(P, K, 1)
    n = L.size
    # theta block: banded (jerk-like) + diagonal data; slow block dense; a sparse coupling
    D3 = sp.diags([-1.0, 3.0, -3.0, 1.0], [0, 1, 2, 3], shape=(P - 3, P))
    Htt = (D3.T @ D3) * 50.0 + sp.diags(rng.uniform(0.5, 2.0, P))
    A = rng.normal(size=(n - P, n - P))
    Hss = A @ A.T + np.eye(n - P)
    Hts = sp.random(P, n - P, density=0.05, random_state=5) * 0.3
    H = sp.bmat([[Htt, Hts], [Hts.T, sp.csr_matrix(Hss)]]).tocsr()
    theta = np.r_[np.zeros(20), np.linspace(0.0, 4.0, 40)]  # at rest, then rolling
    g = rng.normal(size=n) * 5.0
    g[:20] = np.linspace(-3, 3, 20)  # pushes the rest period backwards in places
    stepper = _StepSolver(L, allow_backwards=False)
    step, used = stepper.step(H, H, g, theta)
    assert used == "active"
    qp = _MonotoneQP(abs(H) + sp.eye(n, format="csr"), L)
    ref, ok = qp.solve(H, g, theta, np.full(n, 1e3))
    assert ok

    def model(d):
        return g @ d + 0.5 * d @ (H @ d)

    assert np.min(np.diff(theta + step[:P])) > -1e-6  # held at zero by a stiff penalty: ~1e-8 rad
    assert model(step) <= model(ref) + 1e-6 * abs(model(ref))
    np.testing.assert_allclose(step, ref, atol=1e-5)


@functools.cache
def _ramp(slope_rad: float, tilt_sigma: float):
    """The analytic corridor (vilma_opt/testing/analytic.py, independent of the simulator) tilted by
    ``slope_rad``: its ceiling is parallel to the floor, only the end walls stand vertical."""
    from vilma_opt.run import refine_source
    from vilma_opt.testing.analytic import Motion

    dev = small_device(beams=1067)
    motion = Motion(
        knots=((0.0, 0.0), (0.3, 0.0), (0.8, 5.0), (6.0, 3.0), (6.5, 5.0), (11.0, 2.0)),
        mass_wobble=0.2,
    )
    corridor = Corridor(
        slope_rad=slope_rad, start_wall_y_m=-3.0, end_wall_y_m=16.0, half_width_m=1.5
    )
    ac = analytic_capture(motion, 11.0, device=dev, corridor=corridor, noise_m=0.002)
    run = refine_source(ac.capture, VilmaConfig(device=dev))
    res = refine_slope_heading(
        ac.capture,
        run.theta,
        dev,
        SlopeConfig(level_tilt_sigma_rad=tilt_sigma),
        start_upright=run.start_upright,
    )
    return ac, run, res


def test_ramp_pitch_from_vertical_faces_when_the_ceiling_may_tilt():
    """A ramp whose ceiling follows the floor: with the levels free to tilt, the vertical end
    walls give the slope (and theta stays as good as the 1-DoF model's); with the default
    (ceilings held level, the issue's premise) the parallel ceiling hides it."""
    ac, run, res = _ramp(0.02, 0.05)
    s = inside(res, 0.3)
    pitch = res.state("pitch", s)
    assert (
        abs(np.mean(pitch) - (-0.02)) < 0.001 and np.std(pitch) < 0.001
    )  # floor frame rises: p = -slope
    truth = ac.truth()
    assert theta_rms(res.theta, truth) < 1.5 * theta_rms(run.theta, truth) + 2e-4
    _, _, held = _ramp(0.02, 1e-4)
    assert abs(np.mean(held.state("pitch", s))) < 0.002  # the documented limit of a level ceiling


def test_without_a_ceiling_the_floor_and_faces_carry_it():
    """Outdoors (no ceiling in range): the floor sets theta and the walls and sweeps the rest. The
    states of the flat analytic corridor stay near zero, and theta stays within 2x the 1-DoF
    model's error (the documented cost: one quadratic fit across the track per profile, which
    ignores cross curvature, is noisier than the 1-DoF model's two half-profile means)."""
    from vilma_opt.run import refine_source

    dev = small_device(beams=601)
    ac = analytic_capture(
        pushed_motion(), 7.0, device=dev, corridor=Corridor(ceiling_m=60.0), noise_m=0.002
    )
    run = refine_source(ac.capture, VilmaConfig(device=dev))
    res = refine_slope_heading(
        ac.capture, run.theta, dev, SlopeConfig(), start_upright=run.start_upright
    )
    assert res.status == "converged" and len(res.levels_m) == 0
    s = inside(res, 0.3)
    assert (
        np.max(np.abs(res.state("pitch", s))) < 0.003
        and np.max(np.abs(res.state("roll", s))) < 0.002
    )
    assert np.max(np.abs(res.state("elevation", s))) < 0.003
    truth = ac.truth()
    assert theta_rms(res.theta, truth) < 2.0 * theta_rms(run.theta, truth)
