"""Simulated VILMA captures with ground truth and a TLS reference.

:func:`simulate` runs the stages in order: load the scene (:mod:`.scene`), integrate the
wheel's motion on its floor (:mod:`.motion`), scan every profile with per-beam poses and the
sensor's errors (:mod:`.sensor`), and survey the scene from tripod stations (:mod:`.tls`).

Ground truth, on the capture's clock:

* ``theta_truth``: world-frame theta (the sensor zenith's angle from the vertical, about the
  wheel axis; Eq. 5's theta on a flat floor) at each profile's zenith instant
  (:meth:`~vilma_opt.model.Capture.zenith_t_s`);
* ``theta_floor_truth``: the floor-relative angle ``theta - tilt`` (zenith from the local floor
  normal) at the same instants; this is what the intrinsic estimate observes, and what rolled
  distance is tied to (``S = R0 * theta_floor`` without slip);
* ``theta_truth_full`` and ``trajectory`` (T_world_sensor) at ``truth_rate_hz``;
* ``true_device``: the device every beam was traced with, the config's ``device`` plus
  ``simulate.device_error`` (:func:`~vilma_opt.config.simulate.true_device`): the wheel rolls
  with its R0, the scanner sits its R0 - R1 from the axle and is mounted at its angles, while
  the capture reports the nominal beam angles. Without device errors it is ``device`` itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from ..config import DeviceConfig, SimulateConfig
from ..config.simulate import true_device
from ..errors import ConfigError
from ..model import Capture, Cloud, ThetaSeries, Trajectory
from .motion import Motion, simulate_motion
from .scene import Scene, builtin_scenes, load_scene
from .sensor import beam_layout, scan_capture
from .tls import simulate_tls

__all__ = [
    "Motion",
    "Scene",
    "Simulation",
    "beam_layout",
    "builtin_scenes",
    "load_scene",
    "simulate",
]


@dataclass(frozen=True, eq=False)
class Simulation:
    """Everything one simulated run produces (see the module docstring for the truth series)."""

    capture: Capture
    theta_truth: ThetaSeries
    theta_floor_truth: ThetaSeries
    theta_truth_full: ThetaSeries
    trajectory: Trajectory
    truth_cloud: Cloud  # world frame: measured ranges placed with the true per-beam poses
    tls_reference: Cloud  # TLS frame
    T_tls_world: np.ndarray  # (4, 4): p_tls = T_tls_world @ p_world
    tls_stations_xyz: np.ndarray  # (S, 3) world frame
    mixed_pixel: np.ndarray  # (P, B) bool, beams whose range is a mixed-pixel outlier
    spurious_return: np.ndarray  # (P, B) bool, valid short, long and rim returns (sensor.py)
    motion: Motion
    scene: Scene
    seed: int
    true_device: DeviceConfig  # what was traced: the config's device plus simulate.device_error
    timing_s: Mapping[str, float] = field(default_factory=dict)

    @property
    def distance_rolled_m(self) -> float:
        """Horizontal arc length of the contact point over the capture."""
        s = self.motion.state(np.array([0.0, self.motion.duration_s]))
        u = np.interp(s.rolled_rad, self.motion.path.rolled_rad, self.motion.path.u_m)
        return float(u[1] - u[0])


def simulate(
    config: SimulateConfig,
    device: DeviceConfig,
    *,
    scene: Scene | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> Simulation:
    """Simulate a capture of ``config.duration_s`` seconds in ``config.scene``.

    Parameters
    ----------
    config : the ``[simulate]`` section (motion, sensor errors, TLS survey, seed).
    device : the wheel and scanner as configured; ``beams_per_profile`` sets the simulated
        resolution. The beams are traced with it plus ``config.device_error``.
    scene : an already loaded scene (default: ``load_scene(config.scene)``).
    progress : called as ``progress(done, total)`` while profiles are scanned.

    Deterministic for a given ``config.seed``: motion, sensor and survey draw from separate
    streams, so changing the sensor model leaves the trajectory alone.
    """
    timing: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timing[name] = now - clock
        clock = now

    truth = true_device(device, config.device_error)
    if scene is None:
        scene = load_scene(config.scene, relief_scale=config.floor_relief_scale)
    lap("scene")
    motion = simulate_motion(
        scene.floor,
        truth,
        config.motion,
        duration_s=config.duration_s,
        rng=np.random.default_rng([config.seed, 0]),
    )
    _check_on_floor(scene, motion)
    lap("motion")
    scan = scan_capture(
        scene,
        motion,
        truth,
        config.sensor,
        n_beams=device.beams_per_profile,
        duration_s=config.duration_s,
        seed=config.seed,
        progress=progress,
        meta_device=device,
    )
    lap("scan")
    zenith_t = scan.capture.zenith_t_s()
    t_full = np.arange(0.0, config.duration_s, 1.0 / config.truth_rate_hz)
    theta_truth = motion.theta_series(zenith_t)
    theta_floor = motion.theta_series(zenith_t, floor_relative=True)
    theta_full = motion.theta_series(t_full)
    trajectory = motion.trajectory(t_full)
    lap("truth")
    tls, T, stations = simulate_tls(scene, motion, config.tls, seed=config.seed)
    lap("tls")
    return Simulation(
        capture=scan.capture,
        theta_truth=theta_truth,
        theta_floor_truth=theta_floor,
        theta_truth_full=theta_full,
        trajectory=trajectory,
        truth_cloud=scan.truth_cloud,
        tls_reference=tls,
        T_tls_world=T,
        tls_stations_xyz=stations,
        mixed_pixel=scan.mixed_pixel,
        spurious_return=scan.spurious_return,
        motion=motion,
        scene=scene,
        seed=config.seed,
        true_device=truth,
        timing_s=timing,
    )


def _check_on_floor(scene: Scene, motion: Motion) -> None:
    """The wheel must stay over the scene's floor; say where it leaves it."""
    t = np.linspace(0.0, motion.duration_s, 512)
    s = motion.state(t)
    (x0, x1), (y0, y1) = scene.floor_extent_xy
    c = s.centre_xyz
    off = (c[:, 0] < x0) | (c[:, 0] > x1) | (c[:, 1] < y0) | (c[:, 1] > y1)
    if off.any():
        k = int(np.argmax(off))
        raise ConfigError(
            f"simulate: the wheel leaves the floor of scene {scene.name!r} at t = {t[k]:.1f} s "
            f"(x = {c[k, 0]:.1f} m, y = {c[k, 1]:.1f} m); shorten duration_s or weaken the pushes"
        )
