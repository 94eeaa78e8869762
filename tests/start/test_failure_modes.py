"""Issue 14's failure modes, each reproduced on a simulated capture and shown handled.

On captures with the sporadic short returns real scanners make, the paper's channel minima go
radians wrong for whole stretches, and a refinement started there lost those stretches. These
tests run ``vilma-opt refine``'s stages (:func:`vilma_opt.run.refine_source`, the default
config) on captures with the simulator's default imperfections (short and long returns,
dropout bursts, rim returns, timing jitter: vilma_opt.simulate.sensor) and check theta against
the simulator's floor-relative truth. Targets (the issue's): on flat floors RMS <= 2 mrad and
p95 <= 5 mrad; the faithful paper estimate is shown to fail on the same capture, so each test
exercises the failure it guards against.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vilma_opt.config import load_config
from vilma_opt.model import ThetaSeries
from vilma_opt.run import refine_source
from vilma_opt.simulate import simulate
from vilma_opt.testing.theta import up_to_whole_turns

CARPARK = (
    "simulate.scene='carpark'",
    "simulate.floor_relief_scale=0",
    "simulate.tls.stations=1",
    "simulate.tls.angular_step_deg=5.0",
)


def _sim(*sets: str, duration_s: float = 12.0, beams: int = 1500, seed: int = 0):
    cfg = load_config(
        None,
        [
            *CARPARK,
            f"simulate.duration_s={duration_s}",
            f"device.beams_per_profile={beams}",
            f"simulate.seed={seed}",
            *sets,
        ],
    )
    return cfg, simulate(cfg.simulate, cfg.device)


def _err(theta: np.ndarray, sim) -> np.ndarray:
    """theta minus the floor-relative truth, up to whole turns (a start off upright has none)."""
    return up_to_whole_turns(np.asarray(theta) - sim.theta_floor_truth.theta_rad)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


def _p95(e: np.ndarray) -> float:
    return float(np.percentile(np.abs(e), 95))


@pytest.fixture(scope="module", params=[0.002, 0.01], ids=["0.2% short", "1% short"])
def short_returns(request):
    return _sim(f"simulate.sensor.short_return_probability={request.param}")


def test_short_returns_do_not_break_refine(short_returns):
    """0.2 % and 1 % short returns (30-100 % of the range): the paper's estimate (faithful:
    channel minima) fails by far more than 100 mrad RMS on the capture, refine does not
    refuse it ("rolls backwards" was the independent simulator's symptom), starts from the
    floor lines and meets the targets."""
    cfg, sim = short_returns
    run = refine_source(sim.capture, cfg)
    assert run.estimate is None or _rms(_err(run.estimate.theta.theta_rad, sim)) > 0.1
    assert run.start.method == "floor lines"
    e = _err(run.theta.theta_rad, sim)
    assert _rms(e) <= 2e-3 and _p95(e) <= 5e-3, (_rms(e), _p95(e))
    assert np.all(np.diff(run.theta.theta_rad) >= -1e-9)


def test_a_grossly_wrong_start_is_recovered(short_returns):
    """Started (--initial) from theta 1.5 rad off over 3 s, as the paper's estimate goes with
    short returns: the recovery finds the stretch lost against the floor lines, restarts it
    from the start's global solution and meets the targets; the report says what it did."""
    cfg, sim = short_returns
    zenith = sim.capture.zenith_t_s()
    truth = sim.theta_floor_truth.interpolate(zenith)
    bad = ThetaSeries(t_s=zenith, theta_rad=truth + np.where((zenith > 4) & (zenith < 7), 1.5, 0.0))
    run = refine_source(sim.capture, cfg, initial=bad)
    assert run.start.method == "given"
    assert any(r["kind"] == "lost floor lines" and r["kept"] for r in run.recovery), run.recovery
    e = _err(run.theta.theta_rad, sim)
    assert _rms(e) <= 2e-3 and _p95(e) <= 5e-3, (_rms(e), _p95(e))


def test_recovery_off_keeps_the_wrong_start():
    """The same wrong start with start.recovery_passes = 0 stays wrong where it was: the
    recovery is what the test above measures (a guard against a test that passes either way)."""
    cfg, sim = _sim(
        "simulate.sensor.short_return_probability=0.002", "start.recovery_passes=0", duration_s=8.0
    )
    zenith = sim.capture.zenith_t_s()
    truth = sim.theta_floor_truth.interpolate(zenith)
    bad = ThetaSeries(t_s=zenith, theta_rad=truth + np.where((zenith > 3) & (zenith < 5), 1.5, 0.0))
    try:
        run = refine_source(sim.capture, cfg, initial=bad)
    except Exception:  # noqa: BLE001 - refusing it is also "not recovered"
        return
    assert np.max(np.abs(_err(run.theta.theta_rad, sim))) > 0.1


def _brake_at_horizontal(cfg, duration_s: float):
    from vilma_opt.simulate.motion import add_brake, brake_time_for_phase
    from vilma_opt.simulate.scene import load_floor

    floor, _ = load_floor("carpark", relief_scale=0.0)
    t = brake_time_for_phase(
        floor,
        cfg.device,
        cfg.simulate.motion,
        phase_rad=math.pi / 2,
        duration_s=duration_s,
        brake_duration_s=2.0,
        earliest_s=3.0,
        modulo_rad=math.pi,
        seed=cfg.simulate.seed,
    )
    assert t is not None
    return add_brake(cfg.simulate.motion, t, 2.0), t


def test_a_rest_with_no_floor_in_view():
    """The wheel braked to rest with the scan plane parallel to the floor (until the next push,
    3.5 s): no floor in view, so the data bound theta to the band |cos theta| <= cos_max;
    refine holds it still (the rest from repeating profiles), keeps it inside the band,
    reports the stretch as ambiguous in report.json, and meets the targets away from it."""
    cfg, _ = _sim(duration_s=12.0)
    motion, t_brake = _brake_at_horizontal(cfg, 12.0)
    cfg = cfg.model_copy(update={"simulate": cfg.simulate.model_copy(update={"motion": motion})})
    sim = simulate(cfg.simulate, cfg.device)
    truth = sim.theta_floor_truth.theta_rad
    t = sim.theta_floor_truth.t_s
    # the rest: from the brake until the next push (the wheel stays where the brake left it)
    from vilma_opt.numerics import true_runs

    still = np.r_[np.abs(np.diff(truth)) < 1e-9, False]
    a, b = next((a, b) for a, b in true_runs(still) if t[a] <= t_brake + 0.3 < t[b - 1])
    rest_t0, rest_t1 = float(t[a]), float(t[b - 1])
    at_rest = (t > rest_t0 + 0.2) & (t < rest_t1 - 0.2)
    assert rest_t1 - rest_t0 > 1.5 and abs(math.cos(truth[a])) < 0.05  # the scenario
    run = refine_source(sim.capture, cfg)
    e = _err(run.theta.theta_rad, sim)
    theta = run.theta.theta_rad
    assert np.ptp(theta[at_rest]) < 2e-3  # held still
    half = math.asin(run.start.cos_max)
    assert np.max(np.abs(e[at_rest])) <= half + 2e-3  # inside the band
    kinds = [amb.kind for amb in run.ambiguous if amb.t0_s <= 0.5 * (rest_t0 + rest_t1) <= amb.t1_s]
    assert kinds == ["rest with no floor in view"], run.ambiguous
    away = (t < rest_t0 - 0.5) | (t > rest_t1 + 0.5)
    assert _rms(e[away]) <= 2e-3 and _p95(e[away]) <= 5e-3, (_rms(e[away]), _p95(e[away]))


def test_sloped_floor_with_short_returns_starts_right():
    """A sloped car park (the paper's drains, 5 cm) with 0.2 % short returns: the start and the
    1-DoF refine are never grossly wrong (no branch or turn lost: max error under 0.1 rad; the
    1-DoF model's own limit on a sloped floor is a few mrad RMS)."""
    cfg, sim = _sim(
        "simulate.sensor.short_return_probability=0.002", "simulate.floor_relief_scale=1.0"
    )
    run = refine_source(sim.capture, cfg)
    assert np.max(np.abs(_err(run.start.theta.theta_rad, sim))) < 0.1
    assert np.max(np.abs(_err(run.theta.theta_rad, sim))) < 0.1


@pytest.mark.slow
def test_forty_seconds_past_three_pillar_rows():
    """40 s through the car park (2000 beams, 0.2 % short returns): the issue's capture that
    lost whole stretches (249 mrad RMS) so that compare matched no pillar pair. theta meets the
    targets, and rolled straight (no heading drift, which the 1-DoF model cannot see and which
    would move pillars by centimetres) the cloud's pillar distances match the truth cloud's
    within 1 cm."""
    from vilma_opt.compare.pillars import compare_pillars
    from vilma_opt.config import CompareConfig, ReconstructMode
    from vilma_opt.reconstruct import reconstruct

    cfg, sim = _sim(
        "simulate.sensor.short_return_probability=0.002",
        "simulate.motion.heading_drift_m_per_10m=0",
        duration_s=40.0,
        beams=2000,
        seed=3,
    )
    run = refine_source(sim.capture, cfg)
    e = _err(run.theta.theta_rad, sim)
    assert _rms(e) <= 2e-3 and _p95(e) <= 5e-3, (_rms(e), _p95(e))
    cloud = reconstruct(sim.capture, run.theta, cfg.device, ReconstructMode.PER_POINT)
    rng = np.random.default_rng(0)
    pick = rng.random(len(cloud)) < 0.3
    xyz = cloud.points_xyz[pick]
    truth = sim.truth_cloud.points_xyz[rng.random(len(sim.truth_cloud)) < 0.3]
    summary = compare_pillars(
        xyz[np.abs(xyz[:, 0]) < 5.0], truth[np.abs(truth[:, 0]) < 5.0], CompareConfig()
    ).summary
    assert summary.n_pairs >= 3 and summary.rms_error_m < 0.01, summary


def _regressions() -> list[dict]:
    import json
    from pathlib import Path

    path = Path(__file__).parents[1] / "data" / "stress_regressions.json"
    return json.loads(path.read_text())["cases"]


@pytest.mark.slow
@pytest.mark.parametrize("case", _regressions(), ids=lambda c: f"seed{c['seed']}")
def test_stress_regressions(case):
    """Every stress-benchmark capture that ever failed (tests/data/stress_regressions.json):
    never refused, never a branch or a turn lost, and the targets where no physical limit
    stands in the way (the file names the limit of the others)."""
    from vilma_opt.simulate.scenarios import random_scenario

    cfg = random_scenario(case["seed"]).config()
    sim = simulate(cfg.simulate, cfg.device)
    run = refine_source(sim.capture, cfg)
    e = _err(run.theta.theta_rad, sim)
    assert np.max(np.abs(e)) < 0.3, (case, np.max(np.abs(e)))
    if case["expect"] == "targets":
        assert _rms(e) <= 2e-3 and _p95(e) <= 5e-3, (case, _rms(e), _p95(e))


@pytest.mark.slow
def test_slope_heading_result_that_loses_the_floor_is_not_used():
    """A sloped random capture (scenario seed 1011, sloped floor) on which the slope-heading
    model lost its way (145 mrad RMS against the 1-DoF start's 13): its theta no longer
    explains the floor lines over seconds, so its result is rejected, the 1-DoF result is
    written, and the report says why (a stage that can only work if the one before was right
    checks it)."""
    from vilma_opt.config import RefineModel
    from vilma_opt.reconstruct import Eq8Placement
    from vilma_opt.simulate.scenarios import random_scenario

    cfg = random_scenario(1011, floor="sloped").config()
    cfg = cfg.model_copy(
        update={"refine": cfg.refine.model_copy(update={"model": RefineModel.SLOPE_HEADING})}
    )
    sim = simulate(cfg.simulate, cfg.device)
    run = refine_source(sim.capture, cfg)
    assert isinstance(run.placement, Eq8Placement) and "lost the floor lines" in run.model_note
    assert np.array_equal(run.theta.theta_rad, run.refined.theta.theta_rad)
    assert _rms(_err(run.theta.theta_rad, sim)) < 0.02
