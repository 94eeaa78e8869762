"""The rolling 2D scanner: per-beam poses, ray casting and the measurement errors.

Beam layout and timing (the project's documented model, the same the readers assume for files
without timestamps): beam ``i`` of ``n`` sits at angle ``-fov/2 + (i + 0.5) fov / n`` (the
mirror sweeps from one edge of the dead angle to the other, through the zenith) and is fired
``i * (fov / 360) / (rate * n)`` after its profile's first beam: the mirror turns at the profile
rate, so the field of view takes ``fov/360`` of the profile period and the dead angle the rest.
Profile ``k`` starts at ``k / rate``. While the mirror sweeps, the wheel keeps turning (about 3
degrees per profile at 1 turn/s), so every beam gets the pose at its own instant: the motion is
evaluated at the start, middle and end of each sweep and interpolated quadratically in between
(error far below a micrometre for the accelerations of a push).

Errors (Faro Focus 3D class by default, :class:`~vilma_opt.config.SimSensorConfig`):

* range noise: Gaussian along the beam, one sigma ``sqrt(range_noise_m^2 + (d r tan(i) / 2)^2)``
  for beam divergence ``d``, range ``r`` and incidence ``i``: an oblique footprint spreads the
  return over a stretch of depth (millimetres at 3 m and 85 deg, centimetres at 10 m and 88 deg);
* dropouts: no surface hit, range outside ``[min_range_m, max_range_m]`` of the device,
  incidence beyond ``max_incidence_deg`` (grazing), and random losses (``dropout_probability``);
* mixed pixels: where neighbouring beams' ranges jump by more than ``edge_jump_m`` (and by
  three times the neighbouring steps: a discontinuity, not an oblique surface), the farther
  beam of the pair returns, with ``mixed_pixel_probability``, a range uniformly between the two
  surfaces (the footprint straddles the edge), with the blend of both surfaces' intensities,
  halved;
* intensity: ``reflectivity * sqrt(cos(incidence)) / (1 + range / 50 m)`` (rough surfaces seen
  in backscatter fall off slower than Lambert's law; the scanner's own range compensation leaves
  a weak fall-off) plus Gaussian noise, clipped to [0, 1].
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._deps import import_open3d
from ..config import DeviceConfig, SimSensorConfig
from ..model import Capture, Cloud
from .motion import Motion
from .scene import Scene

_RAYS_PER_CHUNK = 600_000
_FALLOFF_M = 50.0
_EDGE_ISOLATION = 3.0


@dataclass(frozen=True, eq=False)
class ScanResult:
    """The simulated capture, the truth cloud and which beams are mixed pixels.

    ``truth_cloud`` holds every valid beam's *measured* range placed with the *true* per-beam
    pose: the cloud a perfect theta estimate reconstructs (mixed pixels included; they are
    flagged in ``mixed_pixel``).
    """

    capture: Capture
    truth_cloud: Cloud
    mixed_pixel: np.ndarray  # (P, B) bool


def beam_layout(device: DeviceConfig, n_beams: int) -> tuple[np.ndarray, np.ndarray]:
    """(B,) beam angles (rad) and (B,) float32 beam times after the profile start (s)."""
    fov = math.radians(device.field_of_view_deg)
    angle = -fov / 2 + (np.arange(n_beams) + 0.5) * fov / n_beams
    share = device.field_of_view_deg / 360.0
    dt = (np.arange(n_beams) * share / (device.profile_rate_hz * n_beams)).astype(np.float32)
    return angle, dt


def intensity_model(
    reflectivity: np.ndarray, cos_incidence: np.ndarray, range_m: np.ndarray, noise: np.ndarray
) -> np.ndarray:
    """Return intensity in [0, 1] (see the module docstring); ``noise`` is already scaled."""
    signal = reflectivity * np.sqrt(np.clip(cos_incidence, 0.0, 1.0)) / (1.0 + range_m / _FALLOFF_M)
    return np.clip(signal + noise, 0.0, 1.0).astype(np.float32)


def range_sigma(
    sigma_m: float, divergence_mrad: float, range_m: np.ndarray, cos_incidence: np.ndarray
) -> np.ndarray:
    """One-sigma range noise: the ranging noise and the oblique footprint's depth spread."""
    c = np.clip(cos_incidence, 1e-3, 1.0)
    spread = (0.5e-3 * divergence_mrad) * range_m * np.sqrt(1.0 - c * c) / c
    return np.sqrt(np.float32(sigma_m) ** 2 + spread * spread)


def cast(scene: Scene, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast (N, 6) float32 rays (origin, unit direction).

    Returns float32 range (inf where nothing is hit), float32 cosine of the incidence angle and
    float32 reflectivity of the hit triangle (0 where nothing is hit).
    """
    o3d = import_open3d()
    hit = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy()
    normals = hit["primitive_normals"].numpy()
    ids = hit["primitive_ids"].numpy()
    cos_inc = np.abs(np.einsum("ij,ij->i", normals, rays[:, 3:]))
    ok = np.isfinite(t_hit)
    refl = np.where(ok, scene.reflectivity[np.where(ok, ids, 0)], np.float32(0.0))
    return t_hit, cos_inc, refl


def _quadratic_weights(dt: np.ndarray, sweep_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(B,) Lagrange weights of the first and last node for nodes at 0, sweep/2 and sweep.

    A value at beam time dt is ``f_mid + (f_0 - f_mid) w0 + (f_end - f_mid) w2``.
    """
    if sweep_s <= 0:
        return np.ones_like(dt, np.float32), np.zeros_like(dt, np.float32)
    x = dt / sweep_s
    return (2 * (x - 0.5) * (x - 1)).astype(np.float32), (2 * x * (x - 0.5)).astype(np.float32)


def beam_rays(motion: Motion, t0_s: np.ndarray, dt: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(C*B, 6) float32 world rays (origin, unit direction) of every beam of the profiles at t0.

    The arithmetic runs in float32 relative to each profile's mid-sweep pose (theta offsets of a
    few degrees, centre offsets of centimetres), so nothing loses precision that the float32
    rays keep.
    """
    c, b = t0_s.size, dt.size
    sweep = float(dt[-1])
    st = motion.state((t0_s[:, None] + np.array([0.0, sweep / 2, sweep])).ravel())
    w0, w2 = _quadratic_weights(dt, sweep)

    def along(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = values.reshape(c, 3)
        mid = v[:, 1:2]
        offset = (v[:, 0:1] - mid).astype(np.float32) * w0 + (v[:, 2:3] - mid).astype(
            np.float32
        ) * w2
        return mid, offset

    theta_mid, dtheta = along(st.theta_world_rad)
    s_m, c_m = np.sin(theta_mid).astype(np.float32), np.cos(theta_mid).astype(np.float32)
    s_d, c_d = np.sin(dtheta), np.cos(dtheta)
    s_t = s_m * c_d + c_m * s_d
    c_t = c_m * c_d - s_m * s_d
    heading = st.heading_rad.reshape(c, 3)[:, 1:2]  # changes by microradians within a sweep
    roll = st.roll_rad.reshape(c, 3)[:, 1:2]
    s_h, c_h = np.sin(heading).astype(np.float32), np.cos(heading).astype(np.float32)
    s_r, c_r = np.sin(roll).astype(np.float32), np.cos(roll).astype(np.float32)
    s_a, c_a = np.sin(angle).astype(np.float32), np.cos(angle).astype(np.float32)
    rays = np.empty((c, b, 6), np.float32)
    # Sensor direction (sin a, 0, cos a) -> Rx(-theta) -> Ry(roll) -> Rz(heading).
    dy = s_t * c_a
    dz0 = c_t * c_a
    dx1 = c_r * s_a + s_r * dz0
    rays[:, :, 3] = c_h * dx1 - s_h * dy
    rays[:, :, 4] = s_h * dx1 + c_h * dy
    rays[:, :, 5] = c_r * dz0 - s_r * s_a
    # Sensor zenith (0, 0, 1) through the same rotations, then Eq. 5's offset from the centre.
    off = np.float32(motion.sensor_offset_m)
    zx1 = s_r * c_t
    for k, zenith in enumerate((c_h * zx1 - s_h * s_t, s_h * zx1 + c_h * s_t, c_r * c_t)):
        mid, offset = along(st.centre_xyz[:, k])
        rays[:, :, k] = (offset + off * zenith) + mid
    return rays.reshape(c * b, 6)


@dataclass(frozen=True)
class _Mixed:
    """Mixed-pixel beams of a chunk: row, beam, its near neighbour, and the mix (0 = near range)."""

    rows: np.ndarray
    beams: np.ndarray
    near: np.ndarray
    weight: np.ndarray


def _mixed_pixels(r: np.ndarray, cfg: SimSensorConfig, rng: np.random.Generator) -> _Mixed:
    """Turn some far beams at depth edges into mixed returns, in place (module docstring)."""
    empty = np.zeros(0, np.int64)
    if cfg.mixed_pixel_probability == 0.0:
        return _Mixed(empty, empty, empty, np.zeros(0))
    # A depth edge is an isolated jump: on a smooth (even oblique) surface the range steps of
    # neighbouring beam pairs are alike, at an edge one step stands out.
    with np.errstate(invalid="ignore"):
        step = np.abs(np.diff(r, axis=1))
        step[~np.isfinite(step)] = np.nan
        pad = np.pad(step, ((0, 0), (1, 1)), constant_values=0.0)
        around = np.fmax(pad[:, :-2], pad[:, 2:])
        jump = (step > cfg.edge_jump_m) & (step > _EDGE_ISOLATION * np.nan_to_num(around))
    rows, cols = np.nonzero(jump)
    keep = rng.random(rows.size) < cfg.mixed_pixel_probability
    rows, cols = rows[keep], cols[keep]
    left, right = r[rows, cols], r[rows, cols + 1]
    far_right = right > left
    target = cols + far_right
    near = cols + ~far_right
    weight = rng.random(rows.size)
    r[rows, target] = r[rows, near] + weight * np.abs(right - left)
    return _Mixed(rows, target, near, weight)


@dataclass(frozen=True, eq=False)
class _Returns:
    """What the scanner reports for one chunk of profiles (C, B)."""

    range_m: np.ndarray
    valid: np.ndarray
    intensity: np.ndarray
    mixed: _Mixed


def _measure(
    t_hit: np.ndarray,
    cos_inc: np.ndarray,
    refl: np.ndarray,
    device: DeviceConfig,
    cfg: SimSensorConfig,
    rng: np.random.Generator,
) -> _Returns:
    """True ranges to reported ones: mixed pixels, noise, dropouts, intensity (module docstring)."""
    shape = t_hit.shape
    r = t_hit.astype(np.float64)
    mix = _mixed_pixels(r, cfg, rng)
    finite_r = np.nan_to_num(r, posinf=0.0).astype(np.float32)
    sigma = range_sigma(cfg.range_noise_m, cfg.beam_divergence_mrad, finite_r, cos_inc)
    r += sigma * rng.standard_normal(shape, dtype=np.float32)
    cos_max = np.float32(math.cos(math.radians(cfg.max_incidence_deg)))
    with np.errstate(invalid="ignore"):
        ok = (r >= device.min_range_m) & (r <= device.max_range_m) & (cos_inc >= cos_max)
    if cfg.dropout_probability > 0:
        ok &= rng.random(shape, dtype=np.float32) >= cfg.dropout_probability
    noise = cfg.intensity_noise * rng.standard_normal(shape, dtype=np.float32)
    inten = intensity_model(refl, cos_inc, np.where(ok, r, 0.0).astype(np.float32), noise)
    # A split footprint returns part of each surface's light.
    w = mix.weight.astype(np.float32)
    near, far = inten[mix.rows, mix.near], inten[mix.rows, mix.beams]
    inten[mix.rows, mix.beams] = 0.5 * ((1 - w) * near + w * far)
    return _Returns(range_m=r, valid=ok, intensity=inten, mixed=mix)


class _Sink:
    """The capture grid and the truth cloud, filled chunk by chunk."""

    def __init__(self, profile_t: np.ndarray, dt: np.ndarray):
        shape = (profile_t.size, dt.size)
        self.profile_t, self.dt = profile_t, dt
        self.range_m = np.empty(shape)
        self.intensity = np.empty(shape, np.float32)
        self.valid = np.empty(shape, bool)
        self.mixed = np.zeros(shape, bool)
        self.parts: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "t", "i", "p", "b")}

    def put(self, p0: int, rays: np.ndarray, ret: _Returns) -> None:
        rows = slice(p0, p0 + ret.range_m.shape[0])
        ok = ret.valid
        self.range_m[rows] = np.where(ok, ret.range_m, np.nan)
        self.intensity[rows] = np.where(ok, ret.intensity, np.float32(np.nan))
        self.valid[rows] = ok
        self.mixed[rows][ret.mixed.rows, ret.mixed.beams] = True
        # Truth: the measured range along the true ray of each valid beam.
        prof, beam = np.nonzero(ok)
        hit = rays[ok.ravel()]
        r = ret.range_m[ok]
        self.parts["xyz"].append(hit[:, :3] + r[:, None] * hit[:, 3:])
        self.parts["t"].append(self.profile_t[p0 + prof] + self.dt[beam])
        self.parts["i"].append(ret.intensity[ok])
        self.parts["p"].append(p0 + prof)
        self.parts["b"].append(beam.astype(np.int32))

    def truth_cloud(self) -> Cloud:
        return Cloud(
            points_xyz=_concat(self.parts["xyz"]),
            t_s=_concat(self.parts["t"]),
            intensity=_concat(self.parts["i"]),
            profile_index=_concat(self.parts["p"]),
            beam_index=_concat(self.parts["b"]),
        )


def scan_capture(
    scene: Scene,
    motion: Motion,
    device: DeviceConfig,
    cfg: SimSensorConfig,
    *,
    n_beams: int,
    duration_s: float,
    seed: int,
    progress: Callable[[float, float], None] | None = None,
) -> ScanResult:
    """Simulate every profile of a ``duration_s`` capture (module docstring), in chunks."""
    rate = device.profile_rate_hz
    n_profiles = max(1, math.ceil(duration_s * rate - 1e-9))
    angle, dt32 = beam_layout(device, n_beams)
    profile_t = np.arange(n_profiles) / rate
    sink = _Sink(profile_t, dt32.astype(np.float64))
    chunk = max(1, _RAYS_PER_CHUNK // n_beams)
    for index, p0 in enumerate(range(0, n_profiles, chunk)):
        p1 = min(n_profiles, p0 + chunk)
        shape = (p1 - p0, n_beams)
        rays = beam_rays(motion, profile_t[p0:p1], sink.dt, angle)
        t_hit, cos_inc, refl = (a.reshape(shape) for a in cast(scene, rays))
        rng = np.random.default_rng([seed, 1, index])  # per chunk: reproducible in any order
        sink.put(p0, rays, _measure(t_hit, cos_inc, refl, device, cfg, rng))
        if progress is not None:
            progress(p1, n_profiles)
    capture = Capture(
        profile_t_s=profile_t,
        angle_rad=np.broadcast_to(angle, (n_profiles, n_beams)),
        range_m=sink.range_m,
        intensity=sink.intensity,
        valid=sink.valid,
        point_dt_s=np.broadcast_to(dt32, (n_profiles, n_beams)),
        source=f"simulate:{scene.name}:seed={seed}",
        meta={
            "simulated": True,
            "scene": scene.name,
            "seed": seed,
            "rolling_radius_m": device.rolling_radius_m,
            "ptf_floor_distance_m": device.ptf_floor_distance_m,
            "profile_rate_hz": rate,
            "field_of_view_deg": device.field_of_view_deg,
        },
    )
    return ScanResult(capture=capture, truth_cloud=sink.truth_cloud(), mixed_pixel=sink.mixed)


def _concat(parts: list[np.ndarray]) -> np.ndarray:
    """Concatenate, then drop the parts (they can be gigabytes)."""
    out = np.concatenate(parts)
    parts.clear()
    return out
