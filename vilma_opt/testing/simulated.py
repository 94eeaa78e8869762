"""Simulated captures for tests: small configurations and scenes, and the simulator's scenes with
the real scanner's imperfections off (the paper's estimate on the data it was designed for)."""

from __future__ import annotations

import functools
import math

import numpy as np

from vilma_opt.config import DeviceConfig, VilmaConfig, load_config
from vilma_opt.config.simulate import true_device
from vilma_opt.simulate import Simulation, simulate
from vilma_opt.simulate.motion import Motion, simulate_motion
from vilma_opt.simulate.scene import AnalyticFloor, HeightField, Scene, load_scene

# The real scanner's imperfections (sensor.py's docstring) off: the basic error model only.
CLEAN = (
    "simulate.sensor.short_return_probability=0",
    "simulate.sensor.long_return_probability=0",
    "simulate.sensor.dropout_burst_probability=0",
    "simulate.sensor.rim_return_probability=0",
    "simulate.sensor.profile_time_jitter_s=0",
)
# No measurement errors: geometry tests compare against exact values.
QUIET = (
    "simulate.sensor.range_noise_m=0",
    "simulate.sensor.beam_divergence_mrad=0",
    "simulate.sensor.dropout_probability=0",
    "simulate.sensor.mixed_pixel_probability=0",
    "simulate.sensor.intensity_noise=0",
    *CLEAN,
)
# The wheel stands still at its start phase.
STILL = ("simulate.motion.push_times_s=[]", "simulate.motion.imbalance_mass_kg=0")
SMALL_TLS = ("simulate.tls.stations=1", "simulate.tls.angular_step_deg=3")
STRAIGHT = ("simulate.motion.heading_drift_m_per_10m=0",)


def config(*overrides: str) -> VilmaConfig:
    return load_config(None, list(overrides))


@functools.cache
def hallway() -> Scene:
    return load_scene("hallway")


@functools.cache
def carpark() -> Scene:
    return load_scene("carpark")


def flat_floor() -> AnalyticFloor:
    return AnalyticFloor(HeightField())


def run(*overrides: str, scene: Scene | None = None) -> Simulation:
    cfg = config(*SMALL_TLS, *overrides)
    return simulate(cfg.simulate, cfg.device, scene=scene or hallway())


def motion_on(
    floor, *overrides: str, duration_s: float = 10.0, seed: int = 0
) -> tuple[Motion, VilmaConfig]:
    cfg = config(*overrides)
    m = simulate_motion(
        floor,
        true_device(cfg.device, cfg.simulate.device_error),  # the device simulate() rolls
        cfg.simulate.motion,
        duration_s=duration_s,
        rng=np.random.default_rng([seed, 0]),
    )
    return m, cfg


def simulate_scene(
    scene: str, duration_s: float, beams: int, seed: int = 0, *, clean: bool = True, sets=()
) -> tuple[Simulation, DeviceConfig]:
    """A simulated capture of a packaged scene and the device that made it.

    ``clean`` turns the real scanner's imperfections off (:mod:`vilma_opt.simulate.sensor`): the
    paper's estimate on the data it was designed for; tests with them on show what they do to it.
    """
    cfg = load_config(
        None,
        [
            f'simulate.scene="{scene}"',
            f"simulate.duration_s={duration_s}",
            f"simulate.seed={seed}",
            f"device.beams_per_profile={beams}",
            *(CLEAN if clean else ()),
            *sets,
        ],
    )
    return simulate(cfg.simulate, cfg.device), cfg.device


def with_geometric_r2(device: DeviceConfig, geometry: DeviceConfig | None = None) -> DeviceConfig:
    """``device`` with R2 (the upright down-channel distance) matched to a beam geometry.

    ``geometry`` is the device whose beams decide R2, the one R2 would be measured on: the
    simulator's ``Simulation.true_device`` for a capture made with ``simulate.device_error``
    (R2 as measured on the real wheel, R0 and R1 as the config believes); default ``device``.
    Its R0 and R1 only: a mount off its nominal moves the edge beams' floor ranges too.
    """
    g = geometry or device
    edge = math.radians(g.field_of_view_deg / 2 * (1 - 1 / g.beams_per_profile))
    r2 = (2 * g.rolling_radius_m - g.ptf_floor_distance_m) / abs(math.cos(edge))
    return device.model_copy(update={"upright_down_channel_distance_m": r2})
