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

Imperfections of real scanners, on by default (an estimator tuned on clean data must meet them;
each has its own random stream, so switching one off leaves the others and the noise above alone):

* short returns (``short_return_probability``): a valid return comes back at a uniform fraction
  in ``[short_return_min_fraction, 1)`` of its range: dust and insects in the beam, mixed pixels
  away from depth edges; they sit at any depth, so no range gate removes them;
* long returns (``long_return_probability``): a valid return comes back longer by a uniform
  factor in ``(1, long_return_max_factor]``: multipath via a glossy surface (glass, wet floor,
  car paint); beyond the device's ``max_range_m`` it is lost as usual;
* dropout bursts (``dropout_burst_probability`` per profile): a run of consecutive beams returns
  nothing, exponentially long with mean ``dropout_burst_deg``, starting at a uniform angle in
  the field of view (truncated at its end): black or wet stretches, sunlight, the receiver
  recovering from a bright return;
* rim returns (``rim_return_probability``): a beam within ``rim_band_deg`` of either edge of
  the dead angle clips the wheel's own disc ``rim_half_width_m`` to the side of the scan plane
  and returns from it, at range ``rim_half_width_m / |sin(angle)|`` (``|sin|``: the share of
  the beam's physical direction along the axle, :class:`Mount`) plus the range noise (lost
  below ``min_range_m``); these points are fixed in the sensor frame and repeat in every
  profile: they are the device, not the scene, and they fall into the down channels;
* timing jitter (``profile_time_jitter_s``): profile ``k`` really starts at
  ``k / rate + N(0, jitter)``; its beams are cast from the poses at the real instants while the
  capture records the nominal ``k / rate`` (the truth cloud's times are the real ones).

Short, long and rim returns are flagged in ``spurious_return``; a beam is flagged either there
or in ``mixed_pixel``, never in both (a spurious return replaces whatever the beam saw).

Mounting (:class:`Mount`, from the device's ``zenith_offset_deg`` and ``scan_plane_tilt_deg``):
every beam is cast along the direction it physically takes, while the capture records the
nominal angle grid above; the scanner does not know how it sits in the wheel.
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
_RIM_REFLECTIVITY = 0.3  # the wheel's disc (painted aluminium behind the padding)
# Random streams per chunk: default_rng([seed, stream, chunk]); 1 is the noise of the basic model.
_STREAM_SHORT, _STREAM_LONG, _STREAM_BURST, _STREAM_RIM, _STREAM_JITTER = 2, 3, 4, 5, 6


@dataclass(frozen=True, eq=False)
class ScanResult:
    """The simulated capture, the truth cloud and which beams are mixed pixels or spurious.

    ``truth_cloud`` holds every valid beam's *measured* range placed with the *true* per-beam
    pose: the cloud a perfect theta estimate reconstructs (mixed pixels and spurious returns
    included; they are flagged in ``mixed_pixel`` and ``spurious_return``).
    """

    capture: Capture
    truth_cloud: Cloud
    mixed_pixel: np.ndarray  # (P, B) bool
    spurious_return: np.ndarray  # (P, B) bool: valid short, long and rim returns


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


@dataclass(frozen=True)
class Mount:
    """How the scanner sits in the wheel (``DeviceConfig.zenith_offset_deg``,
    ``scan_plane_tilt_deg``): a beam reported at angle ``a`` points, in the sensor frame
    (X along the axle, Z the wheel's zenith), along

        (sin(a + delta) cos(psi), sin(a + delta) sin(psi), cos(a + delta)),

    ``delta`` the angle origin's offset off the zenith within the scan plane, ``psi`` the scan
    plane turned about the zenith. Both 0: the nominal ``(sin a, 0, cos a)``.
    """

    zenith_offset_rad: float = 0.0
    scan_plane_tilt_rad: float = 0.0

    @classmethod
    def of(cls, device: DeviceConfig) -> Mount:
        return cls(math.radians(device.zenith_offset_deg), math.radians(device.scan_plane_tilt_deg))

    def directions(self, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """float32 sensor-frame (x, y, z) of the beams reported at ``angle`` (rad); y is None
        when the scan plane is not tilted (it is 0 there)."""
        physical = angle + self.zenith_offset_rad  # + 0.0 changes no bit: nominal rays stay
        s_a = np.sin(physical).astype(np.float32)
        c_a = np.cos(physical).astype(np.float32)
        if self.scan_plane_tilt_rad == 0.0:
            return s_a, None, c_a
        c_p = np.float32(math.cos(self.scan_plane_tilt_rad))
        s_p = np.float32(math.sin(self.scan_plane_tilt_rad))
        return s_a * c_p, s_a * s_p, c_a


def beam_rays(
    motion: Motion,
    t0_s: np.ndarray,
    dt: np.ndarray,
    angle: np.ndarray,
    mount: Mount = Mount(),
) -> np.ndarray:
    """(C*B, 6) float32 world rays (origin, unit direction) of every beam of the profiles at t0.

    ``angle`` are the reported beam angles; ``mount`` turns them into the sensor-frame
    directions the beams really take (:class:`Mount`). The arithmetic runs in float32 relative
    to each profile's mid-sweep pose (theta offsets of a few degrees, centre offsets of
    centimetres), so nothing loses precision that the float32 rays keep.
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
    s_a, y_a, c_a = mount.directions(angle)
    rays = np.empty((c, b, 6), np.float32)
    # Sensor direction (s_a, y_a, c_a) -> Rx(-theta) -> Ry(roll) -> Rz(heading).
    dy = s_t * c_a
    dz0 = c_t * c_a
    if y_a is not None:  # a tilted scan plane: the sensor's Y turns to (0, cos theta, -sin theta)
        dy += c_t * y_a
        dz0 -= s_t * y_a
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


def _scaled_returns(
    r: np.ndarray,
    ok: np.ndarray,
    spurious: np.ndarray,
    probability: float,
    factor: Callable[[int], np.ndarray],
    in_range: Callable[[np.ndarray], np.ndarray],
    rng: np.random.Generator,
    *,
    skip_spurious: bool,
) -> None:
    """Each valid return, with ``probability``, comes back at ``factor(n)`` times its range, in
    place; ``in_range`` decides which of them the scanner still reports (module docstring)."""
    if probability == 0.0:
        return
    rows, cols = np.nonzero(rng.random(r.shape) < probability)
    scale = factor(rows.size)
    keep = ok[rows, cols] & (~spurious[rows, cols] if skip_spurious else True)
    rows, cols = rows[keep], cols[keep]
    r[rows, cols] *= scale[keep]
    ok[rows, cols] = in_range(r[rows, cols])
    spurious[rows, cols] = True


def _short_returns(
    r, ok, spurious, device: DeviceConfig, cfg: SimSensorConfig, rng: np.random.Generator
) -> None:
    """Some valid returns come back at a fraction of their range (dust, mixed pixels, the rim)."""
    _scaled_returns(
        r,
        ok,
        spurious,
        cfg.short_return_probability,
        lambda n: rng.uniform(cfg.short_return_min_fraction, 1.0, n),
        lambda v: v >= device.min_range_m,
        rng,
        skip_spurious=False,
    )


def _long_returns(
    r, ok, spurious, device: DeviceConfig, cfg: SimSensorConfig, rng: np.random.Generator
) -> None:
    """Some valid returns come back longer (multipath), by a factor in (1, long_return_max_factor]."""
    _scaled_returns(
        r,
        ok,
        spurious,
        cfg.long_return_probability,
        lambda n: 1.0 + (cfg.long_return_max_factor - 1.0) * (1.0 - rng.random(n)),
        lambda v: v <= device.max_range_m,
        rng,
        skip_spurious=True,
    )


def _rim_returns(
    r: np.ndarray,
    ok: np.ndarray,
    spurious: np.ndarray,
    cos_inc: np.ndarray,
    refl: np.ndarray,
    angle: np.ndarray,
    device: DeviceConfig,
    cfg: SimSensorConfig,
    rng: np.random.Generator,
) -> None:
    """Beams next to the dead angle that return from the wheel's disc, in place (docstring)."""
    if cfg.rim_return_probability == 0.0:
        return
    edge = math.radians(device.field_of_view_deg) / 2 - math.radians(cfg.rim_band_deg)
    band = np.flatnonzero(np.abs(angle) >= edge)
    if band.size == 0:
        return
    hit = rng.random((r.shape[0], band.size)) < cfg.rim_return_probability
    noise = rng.standard_normal((r.shape[0], band.size))
    rows, k = np.nonzero(hit)
    cols = band[k]
    # The beam's share along the axle, the disc's normal (the mount turns it: Mount).
    mount = Mount.of(device)
    s = np.abs(np.sin(angle[cols] + mount.zenith_offset_rad)) * math.cos(mount.scan_plane_tilt_rad)
    with np.errstate(divide="ignore"):
        rim = cfg.rim_half_width_m / s
    finite = np.where(np.isfinite(rim), rim, 0.0)
    sigma = range_sigma(cfg.range_noise_m, cfg.beam_divergence_mrad, finite, s)
    r[rows, cols] = rim + sigma * noise[rows, k]
    ok[rows, cols] = (r[rows, cols] >= device.min_range_m) & (r[rows, cols] <= device.max_range_m)
    cos_inc[rows, cols] = s
    refl[rows, cols] = _RIM_REFLECTIVITY
    spurious[rows, cols] = True


def _dropout_bursts(
    ok: np.ndarray,
    angle: np.ndarray,
    device: DeviceConfig,
    cfg: SimSensorConfig,
    rng: np.random.Generator,
) -> None:
    """Runs of consecutive beams that return nothing, in place (module docstring)."""
    if cfg.dropout_burst_probability == 0.0:
        return
    n = ok.shape[0]
    starts = rng.random(n) < cfg.dropout_burst_probability
    length = rng.exponential(math.radians(cfg.dropout_burst_deg), n)
    half = math.radians(device.field_of_view_deg) / 2
    first = rng.uniform(-half, half, n)
    rows = np.flatnonzero(starts)
    if rows.size == 0:
        return
    a0, a1 = first[rows, None], (first + length)[rows, None]
    ok[rows] &= ~((angle >= a0) & (angle < a1))


@dataclass(frozen=True, eq=False)
class _Returns:
    """What the scanner reports for one chunk of profiles (C, B)."""

    range_m: np.ndarray
    valid: np.ndarray
    intensity: np.ndarray
    mixed: _Mixed
    spurious: np.ndarray  # (C, B) bool, valid spurious returns only


def _measure(
    t_hit: np.ndarray,
    cos_inc: np.ndarray,
    refl: np.ndarray,
    angle: np.ndarray,
    device: DeviceConfig,
    cfg: SimSensorConfig,
    rng: np.random.Generator,
    stream: Callable[[int], np.random.Generator],
) -> _Returns:
    """True ranges to reported ones: mixed pixels, noise, dropouts, the imperfections (short,
    long and rim returns, dropout bursts) and intensity (module docstring).

    ``rng`` draws the basic model's randomness, ``stream(k)`` the generator of imperfection
    ``k`` (``_STREAM_*``), so that switching one off leaves the others' draws alone.
    """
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
    spurious = np.zeros(shape, bool)
    _short_returns(r, ok, spurious, device, cfg, stream(_STREAM_SHORT))
    _long_returns(r, ok, spurious, device, cfg, stream(_STREAM_LONG))
    if cfg.rim_return_probability > 0:
        cos_inc, refl = cos_inc.copy(), refl.copy()
        _rim_returns(r, ok, spurious, cos_inc, refl, angle, device, cfg, stream(_STREAM_RIM))
    _dropout_bursts(ok, angle, device, cfg, stream(_STREAM_BURST))
    if spurious.any():  # a spurious return replaced the mixed one
        keep = ~spurious[mix.rows, mix.beams]
        mix = _Mixed(mix.rows[keep], mix.beams[keep], mix.near[keep], mix.weight[keep])
    inten = intensity_model(refl, cos_inc, np.where(ok, r, 0.0).astype(np.float32), noise)
    # A split footprint returns part of each surface's light.
    w = mix.weight.astype(np.float32)
    near, far = inten[mix.rows, mix.near], inten[mix.rows, mix.beams]
    inten[mix.rows, mix.beams] = 0.5 * ((1 - w) * near + w * far)
    return _Returns(range_m=r, valid=ok, intensity=inten, mixed=mix, spurious=spurious & ok)


class _Sink:
    """The capture grid and the truth cloud, filled chunk by chunk."""

    def __init__(self, profile_t: np.ndarray, dt: np.ndarray):
        shape = (profile_t.size, dt.size)
        self.profile_t, self.dt = profile_t, dt
        self.range_m = np.empty(shape)
        self.intensity = np.empty(shape, np.float32)
        self.valid = np.empty(shape, bool)
        self.mixed = np.zeros(shape, bool)
        self.spurious = np.zeros(shape, bool)
        self.parts: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "t", "i", "p", "b")}

    def put(self, p0: int, rays: np.ndarray, ret: _Returns, t0_true: np.ndarray) -> None:
        """Store a chunk; ``t0_true`` are its profiles' real start instants (with the jitter)."""
        rows = slice(p0, p0 + ret.range_m.shape[0])
        ok = ret.valid
        self.range_m[rows] = np.where(ok, ret.range_m, np.nan)
        self.intensity[rows] = np.where(ok, ret.intensity, np.float32(np.nan))
        self.valid[rows] = ok
        self.mixed[rows][ret.mixed.rows, ret.mixed.beams] = True
        self.spurious[rows] = ret.spurious
        # Truth: the measured range along the true ray of each valid beam, at its real instant.
        prof, beam = np.nonzero(ok)
        hit = rays[ok.ravel()]
        r = ret.range_m[ok]
        self.parts["xyz"].append(hit[:, :3] + r[:, None] * hit[:, 3:])
        self.parts["t"].append(t0_true[prof] + self.dt[beam])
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
    meta_device: DeviceConfig | None = None,
) -> ScanResult:
    """Simulate every profile of a ``duration_s`` capture (module docstring), in chunks.

    ``device`` is the device the beams are traced with (the true one, mount included);
    ``meta_device`` the one the capture's metadata names (the configured one; default
    ``device``): a capture never tells the truth its calibration must find.
    """
    rate = device.profile_rate_hz
    mount = Mount.of(device)
    named = meta_device or device
    n_profiles = max(1, math.ceil(duration_s * rate - 1e-9))
    angle, dt32 = beam_layout(device, n_beams)
    profile_t = np.arange(n_profiles) / rate
    sink = _Sink(profile_t, dt32.astype(np.float64))
    chunk = max(1, _RAYS_PER_CHUNK // n_beams)
    for index, p0 in enumerate(range(0, n_profiles, chunk)):
        p1 = min(n_profiles, p0 + chunk)
        shape = (p1 - p0, n_beams)
        t0 = profile_t[p0:p1]
        if cfg.profile_time_jitter_s > 0:  # the real start instants; the capture keeps k / rate
            jitter = np.random.default_rng([seed, _STREAM_JITTER, index])
            t0 = t0 + cfg.profile_time_jitter_s * jitter.standard_normal(t0.size)
        rays = beam_rays(motion, t0, sink.dt, angle, mount)
        t_hit, cos_inc, refl = (a.reshape(shape) for a in cast(scene, rays))
        rng = np.random.default_rng([seed, 1, index])  # per chunk: reproducible in any order

        def stream(k: int, index: int = index) -> np.random.Generator:
            return np.random.default_rng([seed, k, index])

        ret = _measure(t_hit, cos_inc, refl, angle, device, cfg, rng, stream)
        sink.put(p0, rays, ret, t0)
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
            "rolling_radius_m": named.rolling_radius_m,
            "ptf_floor_distance_m": named.ptf_floor_distance_m,
            "profile_rate_hz": rate,
            "field_of_view_deg": device.field_of_view_deg,
        },
    )
    return ScanResult(
        capture=capture,
        truth_cloud=sink.truth_cloud(),
        mixed_pixel=sink.mixed,
        spurious_return=sink.spurious,
    )


def _concat(parts: list[np.ndarray]) -> np.ndarray:
    """Concatenate, then drop the parts (they can be gigabytes)."""
    out = np.concatenate(parts)
    parts.clear()
    return out
