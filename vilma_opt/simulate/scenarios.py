"""Random simulation scenarios: many different captures from one integer each.

:func:`random_scenario` draws, reproducibly per seed, everything a capture can vary in: the
scene and its floor, the length and resolution, the sensor's noise and imperfections, the start
phase, the wheel's imbalance and rolling resistance, the pushes, stops (brakes, some of them at
the phase where the floor leaves the channels' view) and the heading drift. The result is a
:class:`Scenario`: ``--set``-style overrides for :func:`vilma_opt.config.load_config`, a label
and the drawn parameters::

    s = random_scenario(7)
    cfg = load_config(None, s.overrides)
    sim = simulate(cfg.simulate, cfg.device)

The pushes are checked with the motion model only (cheap: no scanning; the planning integration
of :func:`~vilma_opt.simulate.motion.simulate_motion`): impulses are redrawn until the wheel's
mean rolling speed lies in 0.3..4 rad/s, it turns at least 1.5 times and it stays on the
scene's floor (1 m inside its edge), so :func:`~vilma_opt.simulate.simulate` never refuses a
scenario. The TLS survey is kept cheap (one station, 5 degree steps).

Ranges drawn (uniform unless said otherwise):

* scene: hallway, carpark, carpark-empty, yard; floor relief scale 0 (flat) or 0.5..1.5
  (sloped), half each with ``floor="any"``;
* duration 20..40 s; beams per profile log-uniform in 500..8534, capped so that a capture holds
  at most 8e6 beams (``beams * profiles <= 8e6``);
* range noise 1..5 mm, short returns 0..1 %, long returns 0..0.3 %, dropout bursts 0..0.05 per
  profile, rim returns 0..0.1;
* start phase 0..360 deg, a third of the captures at 0 (the paper's assumption);
* imbalance mass 0..1 kg at 0..360 deg; rolling resistance 0.005..0.03;
* 1..6 pushes, the first within 3 s, the others at random times; push duration 0.2..0.8 s;
  impulses for a mean rolling speed drawn log-uniform in 0.3..4 rad/s;
* with probability 0.4 one or two brakes of 0.5..3 s while the wheel rolls (never over a push),
  half of them placed by :func:`~vilma_opt.simulate.motion.brake_time_for_phase` so that the wheel
  rests with ``theta_floor`` at pi/2 (mod pi): the scan plane parallel to the floor;
* heading drift 0..0.15 m per 10 m.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import DeviceConfig, SimMotionConfig, VilmaConfig, load_config
from ..config.simulate import true_device
from .motion import Motion, brake_time_for_phase, simulate_motion
from .scene import Floor, load_floor

SCENES = ("hallway", "carpark", "carpark-empty", "yard")
FLOORS = ("any", "flat", "sloped")
MAX_CAPTURE_BEAMS = 8_000_000
SPEED_RANGE_RAD_S = (0.3, 4.0)
MIN_TURNS = 1.5
FLOOR_MARGIN_M = 1.0
# The planning integration differs from the exact one by milliradians: plan with margins.
_PLAN_SPEED = (0.33, 3.8)
_PLAN_TURNS = 1.6
_BRAKE_PROBABILITY = 0.4
_BRAKE_CLEARANCE_S = 0.2  # a brake ends this long before the next push starts
_PHASE_TOLERANCE_RAD = 0.03


@dataclass(frozen=True)
class Scenario:
    """One random capture: config overrides, a short label, and what was drawn."""

    seed: int
    overrides: tuple[str, ...]  # "section.key=value" for load_config(None, overrides)
    label: str
    params: dict[str, Any] = field(hash=False)

    def config(self) -> VilmaConfig:
        return load_config(None, self.overrides)


@dataclass(frozen=True)
class MotionCheck:
    """What :func:`check_motion` measured of a motion over its capture."""

    on_floor: bool  # the wheel centre stays ``margin_m`` inside the floor's extent
    turns: float  # theta_floor turned, in turns
    mean_speed_rad_s: float  # theta_floor turned / time spent rolling
    rolling_share: float  # share of the capture spent rolling

    def ok(
        self, speed: tuple[float, float] = SPEED_RANGE_RAD_S, min_turns: float = MIN_TURNS
    ) -> bool:
        return (
            self.on_floor
            and self.turns >= min_turns
            and speed[0] <= self.mean_speed_rad_s <= speed[1]
        )


def check_motion(
    motion: Motion,
    floor_extent_xy: tuple[tuple[float, float], tuple[float, float]],  # Scene.floor_extent_xy
    *,
    margin_m: float = FLOOR_MARGIN_M,
) -> MotionCheck:
    """Turns, mean rolling speed and whether the wheel stays on the floor (``margin_m`` inside)."""
    t = np.linspace(0.0, motion.duration_s, max(512, int(motion.duration_s * 100)))
    s = motion.state(t)
    (x0, x1), (y0, y1) = floor_extent_xy
    c = s.centre_xyz
    inside = (
        (c[:, 0] >= x0 + margin_m)
        & (c[:, 0] <= x1 - margin_m)
        & (c[:, 1] >= y0 + margin_m)
        & (c[:, 1] <= y1 - margin_m)
    )
    turned = float(s.theta_floor_rad[-1] - s.theta_floor_rad[0])
    share = float(np.mean(s.rate_rad_s > 0.0))
    rolling_s = share * motion.duration_s
    return MotionCheck(
        on_floor=bool(inside.all()),
        turns=turned / (2 * math.pi),
        mean_speed_rad_s=turned / rolling_s if rolling_s > 0 else 0.0,
        rolling_share=share,
    )


Extent = tuple[tuple[float, float], tuple[float, float]]


@functools.lru_cache(maxsize=64)
def _floor(scene: str, relief: float) -> tuple[Floor, Extent]:
    return load_floor(scene, relief_scale=relief)


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def _toml(value: Any) -> str:
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def _rolling_device(cfg: VilmaConfig) -> DeviceConfig:
    """The device the simulator rolls (config + simulate.device_error): plans use its R0."""
    return true_device(cfg.device, cfg.simulate.device_error)


def effective_inertia(device: DeviceConfig, cfg: SimMotionConfig) -> float:
    """J(q) without the imbalance's cos term (kg m^2): impulse j gives speed j R0 / J."""
    r0 = device.rolling_radius_m
    m = cfg.imbalance_mass_kg
    return (
        (cfg.wheel_mass_kg + m) * r0**2
        + cfg.inertia_ratio * cfg.wheel_mass_kg * r0**2
        + m * cfg.imbalance_radius_m**2
    )


def _push_times(rng: np.random.Generator, n: int, duration: float, push_s: float) -> list[float]:
    """The first push within 3 s, the others at random later times, at least a push apart."""
    gap = push_s + 0.3
    first = rng.uniform(0.2, 3.0)
    for _ in range(100):
        rest = np.sort(rng.uniform(first + gap, 0.85 * duration, n - 1))
        times = np.concatenate([[first], rest])
        if n == 1 or np.all(np.diff(times) >= gap):
            return [round(float(x), 3) for x in times]
    return [round(first + k * gap, 3) for k in range(n)]  # pragma: no cover - 6 pushes fit easily


def random_scenario(seed: int, *, floor: str = "any") -> Scenario:
    """A random capture scenario, reproducible per seed (module docstring for the ranges).

    ``floor``: ``"flat"`` (relief scale 0), ``"sloped"`` (0.5..1.5) or ``"any"`` (half each);
    for the same seed the switch changes the floor only (and what follows from it: the pushes
    are re-checked on that floor).
    """
    if floor not in FLOORS:
        raise ValueError(f"floor must be one of {', '.join(FLOORS)}, not {floor!r}")
    rng = np.random.default_rng(seed)
    p: dict[str, Any] = {}
    p["scene"] = SCENES[int(rng.integers(len(SCENES)))]
    sloped_draw, relief_draw = rng.random(), round(float(rng.uniform(0.5, 1.5)), 3)
    sloped = floor == "sloped" or (floor == "any" and sloped_draw < 0.5)
    p["floor"] = "sloped" if sloped else "flat"
    p["floor_relief_scale"] = relief_draw if sloped else 0.0
    duration = round(float(rng.uniform(20.0, 40.0)), 2)
    p["duration_s"] = duration
    device = DeviceConfig()
    profiles = math.ceil(duration * device.profile_rate_hz - 1e-9)
    top = min(8534, MAX_CAPTURE_BEAMS // profiles)
    p["beams_per_profile"] = int(min(top, max(500, round(_log_uniform(rng, 500, top)))))
    p["range_noise_m"] = round(float(rng.uniform(0.001, 0.005)), 6)
    p["short_return_probability"] = round(float(rng.uniform(0.0, 0.01)), 6)
    p["long_return_probability"] = round(float(rng.uniform(0.0, 0.003)), 6)
    p["dropout_burst_probability"] = round(float(rng.uniform(0.0, 0.05)), 5)
    p["rim_return_probability"] = round(float(rng.uniform(0.0, 0.1)), 5)
    at_zero, phase = rng.random() < 1.0 / 3.0, float(rng.uniform(0.0, 360.0))
    p["start_theta_deg"] = 0.0 if at_zero else min(round(phase, 2), 359.99)
    p["imbalance_mass_kg"] = round(float(rng.uniform(0.0, 1.0)), 4)
    p["imbalance_angle_deg"] = min(round(float(rng.uniform(0.0, 360.0)), 2), 359.99)
    p["rolling_resistance"] = round(float(rng.uniform(0.005, 0.03)), 5)
    p["push_duration_s"] = round(float(rng.uniform(0.2, 0.8)), 3)
    p["heading_drift_m_per_10m"] = round(float(rng.uniform(0.0, 0.15)), 4)
    brake_draw = rng.random()

    scene_floor, extent = _floor(p["scene"], p["floor_relief_scale"])

    def overrides(q: dict[str, Any]) -> list[str]:
        out = [
            f"simulate.scene={_toml(q['scene'])}",
            f"simulate.seed={seed}",
            f"simulate.duration_s={_toml(q['duration_s'])}",
            f"simulate.floor_relief_scale={_toml(q['floor_relief_scale'])}",
            f"device.beams_per_profile={q['beams_per_profile']}",
        ]
        for key in (
            "range_noise_m",
            "short_return_probability",
            "long_return_probability",
            "dropout_burst_probability",
            "rim_return_probability",
        ):
            out.append(f"simulate.sensor.{key}={_toml(q[key])}")
        for key in (
            "start_theta_deg",
            "imbalance_mass_kg",
            "imbalance_angle_deg",
            "rolling_resistance",
            "push_times_s",
            "push_impulses_N_s",
            "push_duration_s",
            "brake_times_s",
            "brake_durations_s",
            "heading_drift_m_per_10m",
        ):
            out.append(f"simulate.motion.{key}={_toml(q[key])}")
        return [*out, "simulate.tls.stations=1", "simulate.tls.angular_step_deg=5.0"]

    def plan(q: dict[str, Any]) -> tuple[VilmaConfig, Motion, MotionCheck]:
        cfg = load_config(None, overrides(q))
        motion = simulate_motion(
            scene_floor,
            _rolling_device(cfg),
            cfg.simulate.motion,
            duration_s=duration,
            rng=np.random.default_rng([seed, 0]),  # the path drift simulate() draws
            fast=True,
        )
        return cfg, motion, check_motion(motion, extent)

    # Pushes: redraw until the motion is valid (a scale step first, then fresh draws).
    p["brake_times_s"], p["brake_durations_s"] = [], [1.0]
    accepted = None
    for attempt in range(40):
        low, high = SPEED_RANGE_RAD_S if attempt < 20 else (0.8, 2.5)
        target = _log_uniform(rng, low, high)
        n = int(rng.integers(1, 7))
        times = _push_times(rng, n, duration, p["push_duration_s"])
        share = np.concatenate([[1.0], rng.uniform(0.3, 1.0, n - 1)])
        base = load_config(None, overrides({**p, "push_times_s": [], "push_impulses_N_s": [1.0]}))
        rolling = _rolling_device(base)
        scale = 1.6 * target * effective_inertia(rolling, base.simulate.motion)
        scale /= rolling.rolling_radius_m
        for _ in range(4):
            impulses = [round(float(min(max(scale * f, 0.5), 200.0)), 3) for f in share]
            q = {**p, "push_times_s": times, "push_impulses_N_s": impulses}
            cfg, motion, check = plan(q)
            if check.ok(_PLAN_SPEED, _PLAN_TURNS):
                accepted = (q, cfg, motion, check, target, attempt)
                break
            if check.mean_speed_rad_s <= 0:
                break
            slow_enough = check.mean_speed_rad_s <= _PLAN_SPEED[1]
            if check.turns < _PLAN_TURNS and slow_enough and len(times) < 6:
                n = int(rng.integers(len(times) + 1, 7))  # keep the speed, push more often
                times = _push_times(rng, n, duration, p["push_duration_s"])
                share = np.concatenate([[1.0], rng.uniform(0.6, 1.0, n - 1)])
                continue
            scale *= min(3.0, max(0.3, target / check.mean_speed_rad_s))
        if accepted is not None:
            break
    if accepted is None:  # pragma: no cover - never met over thousands of seeds
        raise RuntimeError(f"random_scenario({seed}): no valid pushes found")
    p, cfg, motion, check, target, attempt = accepted
    p["target_speed_rad_s"] = round(target, 4)
    p["push_attempts"] = attempt + 1

    # Stops: brakes while the wheel rolls, some at the phase where the floor is out of view.
    brakes: list[dict[str, Any]] = []
    if brake_draw < _BRAKE_PROBABILITY:
        brakes, cfg, motion, check = _add_brakes(
            rng, p, cfg, motion, check, plan, scene_floor, seed
        )
    p["brakes"] = brakes
    p["brake_times_s"] = [b["time_s"] for b in brakes]
    p["brake_durations_s"] = [b["duration_s"] for b in brakes] or [1.0]
    p["planned_turns"] = round(check.turns, 3)
    p["planned_mean_speed_rad_s"] = round(check.mean_speed_rad_s, 3)
    p["planned_rolling_share"] = round(check.rolling_share, 3)
    return Scenario(seed=seed, overrides=tuple(overrides(p)), label=_label(p), params=p)


_Plan = Callable[[dict[str, Any]], tuple[VilmaConfig, Motion, MotionCheck]]


def _add_brakes(
    rng: np.random.Generator,
    p: dict[str, Any],
    cfg: VilmaConfig,
    motion: Motion,
    check: MotionCheck,
    plan: _Plan,
    scene_floor: Floor,
    seed: int,
) -> tuple[list[dict[str, Any]], VilmaConfig, Motion, MotionCheck]:
    """One or two brakes while the wheel rolls; each is kept only if the motion stays valid."""
    n = 1 + int(rng.random() < 0.5)
    drawn = [
        (rng.random() < 0.5, round(float(rng.uniform(0.5, 3.0)), 3), rng.random()) for _ in range(n)
    ]
    duration = p["duration_s"]
    push_t, push_s = p["push_times_s"], p["push_duration_s"]
    brakes: list[dict[str, Any]] = []
    for phase_placed, length, pick in drawn:
        t = np.arange(0.0, duration, 0.01)
        w = motion.state(t).rate_rad_s
        free = np.ones(t.size, bool)
        for t0 in push_t:  # the brake window must end before the next push starts
            free &= ~((t + length > t0 - _BRAKE_CLEARANCE_S) & (t < t0 + push_s))
        for b in brakes:
            free &= ~((t + length > b["time_s"] - 0.1) & (t < b["time_s"] + b["duration_s"] + 0.1))
        free &= (t + length < duration - 0.5) & (w > 0.3)
        where = np.flatnonzero(free)
        if where.size == 0:
            continue
        k = where[min(int(pick * where.size), where.size - 1)]
        t_b, kind = float(t[k]), "random"
        if phase_placed:  # the stretch of free rolling from t_b first, then the others
            gaps = np.flatnonzero(np.diff(where) > 1)
            firsts, lasts = np.r_[where[0], where[gaps + 1]], np.r_[where[gaps], where[-1]]
            runs = sorted(zip(firsts, lasts), key=lambda ab: (not ab[0] <= k <= ab[1], ab[0]))
            for a, b in runs[:3]:
                found = brake_time_for_phase(
                    scene_floor,
                    _rolling_device(cfg),
                    cfg.simulate.motion,
                    phase_rad=math.pi / 2,
                    modulo_rad=math.pi,
                    duration_s=duration,
                    seed=seed,
                    brake_duration_s=length,
                    earliest_s=float(t[max(a, k)]) if a <= k <= b else float(t[a]),
                    latest_s=float(t[b]),
                    tolerance_rad=_PHASE_TOLERANCE_RAD,
                    fast=True,
                )
                if found is not None:
                    t_b, kind = found, "floor-out-of-view"
                    break
        entry = {"time_s": round(t_b, 4), "duration_s": length, "placed": kind}
        entry["aimed_floor_out_of_view"] = phase_placed
        trial = sorted([*brakes, entry], key=lambda b: b["time_s"])
        q = {
            **p,
            "brake_times_s": [b["time_s"] for b in trial],
            "brake_durations_s": [b["duration_s"] for b in trial],
        }
        cfg_b, motion_b, check_b = plan(q)
        if not check_b.ok(_PLAN_SPEED, _PLAN_TURNS):
            continue
        rest = motion_b.state(np.array([entry["time_s"] + 0.999 * length]))
        entry["rest_theta_floor_rad"] = round(float(rest.theta_floor_rad[0]), 4)
        brakes, cfg, motion, check = trial, cfg_b, motion_b, check_b
    return brakes, cfg, motion, check


def _label(p: dict[str, Any]) -> str:
    relief = f"sloped x{p['floor_relief_scale']:.2f}" if p["floor"] == "sloped" else "flat"
    pushes = len(p["push_times_s"])
    stops = ""
    if p["brakes"]:
        out = sum(b["placed"] == "floor-out-of-view" for b in p["brakes"])
        stops = f", {len(p['brakes'])} stop{'s' * (len(p['brakes']) > 1)}"
        stops += f" ({out} floor out of view)" if out else ""
    start = f"start {p['start_theta_deg']:.0f} deg"
    return (
        f"{p['scene']} {relief}, {p['duration_s']:.0f} s x {p['beams_per_profile']} beams, "
        f"{pushes} push{'es' * (pushes > 1)} ~{p['planned_mean_speed_rad_s']:.1f} rad/s{stops}, "
        f"{start}"
    )
