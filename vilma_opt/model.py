"""The data objects every pipeline stage passes around.

All are frozen dataclasses that validate themselves on construction and hold read-only numpy
arrays, so a stage can never change its input in place.

Frames and conventions (the same in every reader and writer):

* **Sensor frame**: X is the wheel's rotation axis, Z the scanner zenith; the scan plane is X-Z.
  A beam's angle is ``atan2(X, Z)`` in radians, 0 at the zenith, in (-pi, pi]; the dead angle is
  centred on +-pi. A scanner mounted off the wheel's axes (``device.zenith_offset_deg``
  delta, ``device.scan_plane_tilt_deg`` psi) puts a beam reported at angle a with range r at
  ``r (sin(a + delta) cos psi, sin(a + delta) sin psi, cos(a + delta))`` in the wheel's frame
  (X the axle, Z the wheel's zenith); :func:`usable_beams` adds delta to every angle, Eq. 8
  (:mod:`vilma_opt.reconstruct`) and the floor observations (:mod:`vilma_opt.refine.observe`)
  apply psi.
* **World frame** (paper Eq. 5 and 8): x along the wheel axis, y the rolling direction, z up, the
  floor at z = 0 under the wheel's start.
* **Time**: seconds on the capture's own clock, *relative inside*: the readers subtract the
  first profile's time from every time of a file and keep it, in integer nanoseconds, as the
  capture's ``time_origin_ns`` (a bag's epoch stamps, ~1.77e9 s, would keep only 0.24 us in a
  float64, and differences of such values lose digits in every stage); the writers add it back,
  so the files carry absolute times (float64 seconds, or the bag's integer stamps). Every time
  in the data objects below (profile times, theta's instants, a cloud's ``t_s``) is relative to
  the origin of the capture it came from. A per-profile value (one theta per profile) belongs
  to the instant it describes, not to the profile's start.
* **theta**: cumulative radians, 0 when the zenith points straight up, growing while rolling
  forwards.

Captures are read as a stream of profile chunks (:class:`CaptureSource`, :func:`iter_chunks`):
how the pipeline reads its input in bounded memory.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from .errors import DataError

if TYPE_CHECKING:  # annotations only: the data model does not depend on the configuration
    from .config import DeviceConfig


def _frozen(array: Any, dtype: Any, name: str, ndim: int) -> np.ndarray:
    out = np.asarray(array, dtype=dtype)
    if out.ndim != ndim:
        raise DataError(f"{name} must be {ndim}-D, got shape {out.shape}")
    if out.flags.writeable:
        if out is array or (isinstance(array, np.ndarray) and np.may_share_memory(out, array)):
            out = out.view()
        out.flags.writeable = False
    return out


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True, eq=False)
class Capture:
    """A sequence of 2D profiles from the rolling scanner, as a padded grid.

    Profiles are rows (time order), beams are columns (the order the mirror swept them). Beam
    count and beam angles come from the file; beams a profile did not record are ``valid=False``.

    Attributes
    ----------
    profile_t_s : (P,) float64
        Time of each profile's first beam, strictly increasing.
    angle_rad : (P, B) float64
        Beam angle in the scan plane, ``atan2(X, Z)``; NaN allowed where the direction is unknown.
    range_m : (P, B) float64
        In-plane range ``hypot(X, Z)`` in metres; only meaningful where ``valid``.
    intensity : (P, B) float32
        Return intensity as the file gave it (no rescaling); NaN where unknown.
    valid : (P, B) bool
        True where the beam has a usable return.
    point_dt_s : (P, B) float32
        Time of each beam after its profile's first beam, >= 0.
    source : str
        Where the capture came from (a path or a description), for messages and reports.
    time_origin_ns : int
        Absolute time, in integer nanoseconds on the file's clock, of ``t = 0``: the readers
        put the first profile there, the writers add it back (see the module's *Time*).
    """

    profile_t_s: np.ndarray
    angle_rad: np.ndarray
    range_m: np.ndarray
    intensity: np.ndarray
    valid: np.ndarray
    point_dt_s: np.ndarray
    source: str = "<memory>"
    meta: Mapping[str, Any] = field(default_factory=dict)
    time_origin_ns: int = 0

    def __post_init__(self) -> None:
        _set(self, "time_origin_ns", int(self.time_origin_ns))
        _set(self, "profile_t_s", _frozen(self.profile_t_s, np.float64, "profile_t_s", 1))
        for name, dtype in (
            ("angle_rad", np.float64),
            ("range_m", np.float64),
            ("intensity", np.float32),
            ("valid", bool),
            ("point_dt_s", np.float32),
        ):
            _set(self, name, _frozen(getattr(self, name), dtype, name, 2))
        n_profiles = self.profile_t_s.shape[0]
        shape = self.range_m.shape
        for name in ("angle_rad", "intensity", "valid", "point_dt_s"):
            if getattr(self, name).shape != shape:
                raise DataError(
                    f"{name} has shape {getattr(self, name).shape}, range_m has {shape}"
                )
        if shape[0] != n_profiles:
            raise DataError(f"{n_profiles} profile times but {shape[0]} profiles of ranges")
        if n_profiles == 0 or shape[1] == 0:
            raise DataError("capture holds no profiles")
        if not np.all(np.isfinite(self.profile_t_s)):
            raise DataError("profile times contain NaN or infinity")
        steps = np.diff(self.profile_t_s)
        if np.any(steps <= 0):
            k = int(np.argmax(steps <= 0))
            raise DataError(
                f"profile times must increase strictly; profile {k + 1} is at "
                f"{self.profile_t_s[k + 1]:.6f} s after {self.profile_t_s[k]:.6f} s"
            )
        v = self.valid
        if not np.all(np.isfinite(self.range_m[v])) or np.any(self.range_m[v] <= 0):
            raise DataError("valid beams must have finite, positive ranges")
        if not np.all(np.isfinite(self.angle_rad[v])):
            raise DataError("valid beams must have finite angles")
        if not np.all(np.isfinite(self.point_dt_s)) or np.any(self.point_dt_s < 0):
            raise DataError("point_dt_s must be finite and >= 0")
        _set(self, "meta", dict(self.meta))

    @property
    def n_profiles(self) -> int:
        return int(self.profile_t_s.shape[0])

    @property
    def n_beams(self) -> int:
        return int(self.range_m.shape[1])

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.valid))

    @property
    def duration_s(self) -> float:
        return float(self.profile_t_s[-1] - self.profile_t_s[0] + self.point_dt_s[-1].max())

    @property
    def profile_rate_hz(self) -> float:
        """Median profile rate; NaN for a single profile."""
        if self.n_profiles < 2:
            return float("nan")
        return float(1.0 / np.median(np.diff(self.profile_t_s)))

    @property
    def invalid_fraction(self) -> float:
        return 1.0 - self.n_valid / self.valid.size

    def absolute_profile_t_s(self) -> np.ndarray:
        """(P,) float64 profile times on the file's clock (origin added; 0.24 us at 1.77e9 s)."""
        return self.profile_t_s + origin_s(self.time_origin_ns)

    def point_t_s(self) -> np.ndarray:
        """(P, B) float64 time of every beam (relative to ``time_origin_ns``)."""
        return self.profile_t_s[:, None] + self.point_dt_s.astype(np.float64)

    def points_sensor_xz(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, B) sensor-frame X and Z of every beam (NaN where not valid)."""
        r = np.where(self.valid, self.range_m, np.nan)
        return r * np.sin(self.angle_rad), r * np.cos(self.angle_rad)

    def zenith_t_s(self) -> np.ndarray:
        """(P,) time at which each profile's beam nearest the zenith (angle 0) was recorded.

        This is the instant a per-profile value such as the paper's theta describes. The
        pipeline asks it of :func:`usable_beams`' chunks, whose angle 0 is the wheel's zenith
        (the device's zenith offset applied), not the scanner's own angle origin.
        """
        a = np.where(np.isfinite(self.angle_rad), np.abs(self.angle_rad), np.inf)
        col = np.argmin(a, axis=1)
        rows = np.arange(self.n_profiles)
        dt = self.point_dt_s[rows, col].astype(np.float64)
        no_angle = ~np.isfinite(a[rows, col])
        if np.any(no_angle):
            dt[no_angle] = np.median(self.point_dt_s[:, self.n_beams // 2])
        return self.profile_t_s + dt

    def select_profiles(self, index: slice | np.ndarray) -> Capture:
        """A new capture holding the chosen profiles (a slice or an index array)."""
        return Capture(
            profile_t_s=self.profile_t_s[index],
            angle_rad=self.angle_rad[index],
            range_m=self.range_m[index],
            intensity=self.intensity[index],
            valid=self.valid[index],
            point_dt_s=self.point_dt_s[index],
            source=self.source,
            meta=self.meta,
            time_origin_ns=self.time_origin_ns,
        )

    def relative(self) -> Capture:
        """This capture with its first profile at ``t = 0`` (the readers' rule), the time
        subtracted moved into ``time_origin_ns`` (rounded to the nanosecond)."""
        if self.profile_t_s[0] == 0.0:
            return self
        profile_t_s, shift_ns = relative_times(self.profile_t_s)
        return replace(self, profile_t_s=profile_t_s, time_origin_ns=self.time_origin_ns + shift_ns)


def relative_times(t_s: np.ndarray) -> tuple[np.ndarray, int]:
    """``(t_s - t_s[0], t_s[0] in integer nanoseconds)``: a file's absolute float64 times made
    relative (the subtraction is exact for times within a factor two of each other)."""
    t = np.asarray(t_s, np.float64)
    t0 = float(t[0])
    whole = math.floor(t0)  # t0 * 1e9 in float64 would be 256 ns coarse at 1.77e9 s
    return t - t0, whole * 1_000_000_000 + round((t0 - whole) * 1e9)


def seconds_to_ns(t_s: np.ndarray) -> np.ndarray:
    """Seconds as int64 nanoseconds, rounded to the nearest: whole seconds and the fraction
    apart, since ``t_s * 1e9`` in float64 would be 256 ns coarse at 1.77e9 s (the writers' way
    back to a file's integer or decimal times)."""
    t = np.asarray(t_s, np.float64)
    whole = np.floor(t)  # t - floor(t) is exact in float64
    return whole.astype(np.int64) * 1_000_000_000 + np.rint((t - whole) * 1e9).astype(np.int64)


def origin_s(time_origin_ns: int) -> float:
    """A time origin in float64 seconds, to add to relative times on the way into a file."""
    return int(time_origin_ns) / 1e9


@runtime_checkable
class CaptureSource(Protocol):
    """A capture read as consecutive chunks of profiles: the pipeline's input in bounded memory.

    An hour at full Faro resolution is ~342,000 profiles x 8534 beams = 2.9 billion beams, some
    50 GB as a :class:`Capture` grid, which does not fit in RAM. The pipeline therefore never
    needs the whole grid: every stage that touches beams (the paper's channel distances, floor
    candidates, reconstruction) runs over consecutive chunks of profiles, and only per-profile
    quantities (times, theta, floor observations) are held for the whole capture.

    A source is what those stages read: its per-profile times in memory, and its beams chunk by
    chunk. Sources:

    - :class:`MemorySource`: a capture already in memory (E57 and bag files are read whole);
    - :class:`~vilma_opt.io.native.NativeSource`: the native ``.npz`` (stored uncompressed) read
      member by member at file offsets, so a capture of any length is read chunk by chunk
      straight from the file;
    - :class:`~vilma_opt.io.e57_stream.E57Source`: a large structured E57 scan;
    - anything else with the same attributes (the streaming benchmark generates its capture
      chunk by chunk and never holds it whole).
    """

    source: str
    n_profiles: int
    n_beams: int
    profile_t_s: np.ndarray  # (P,) float64, strictly increasing, relative to time_origin_ns
    time_origin_ns: int  # absolute time of t = 0 (see the module's *Time*)

    def chunk(self, start: int, stop: int) -> Capture:
        """Profiles [start, stop) as a capture (their times and origin are the source's)."""
        ...


class MemorySource:
    """A :class:`Capture` in memory, seen as a source."""

    def __init__(self, capture: Capture):
        self.capture = capture
        self.source = capture.source
        self.n_profiles = capture.n_profiles
        self.n_beams = capture.n_beams
        self.profile_t_s = capture.profile_t_s
        self.time_origin_ns = capture.time_origin_ns

    def chunk(self, start: int, stop: int) -> Capture:
        if start == 0 and stop >= self.n_profiles:
            return self.capture
        return self.capture.select_profiles(slice(start, stop))


ZENITH_OFFSET_META = "zenith_offset_rad"
"""The key of :attr:`Capture.meta` recording the zenith offset already added to ``angle_rad``."""


def usable_beams(chunk: Capture, device: DeviceConfig) -> Capture:
    """``chunk`` with returns outside the device's range limits marked invalid, and its beam
    angles turned by the device's mounting offset.

    A return nearer than ``device.min_range_m`` or farther than ``max_range_m`` is not one the
    scanner can measure (a glitch, or a placeholder such as 1e9); the bag reader applies the
    same limits from the messages. A beam the scanner reports at angle a points at
    a + ``device.zenith_offset_deg`` from the wheel's zenith, so every stage reads that angle
    (and :meth:`Capture.zenith_t_s` finds the beam along the wheel's zenith). The offset added
    is recorded in ``meta`` (:data:`ZENITH_OFFSET_META`), so a chunk passed through twice is
    turned once. Every pipeline stage sees the beams through this; outputs that are the capture
    itself (``convert``) keep the file's own angles.
    """
    with np.errstate(invalid="ignore"):
        outside = chunk.valid & (
            (chunk.range_m < device.min_range_m) | (chunk.range_m > device.max_range_m)
        )
    offset = math.radians(device.zenith_offset_deg)
    turn = offset - chunk.meta.get(ZENITH_OFFSET_META, 0.0)
    if not turn and not outside.any():
        return chunk
    changes: dict[str, Any] = {}
    if outside.any():
        changes["valid"] = chunk.valid & ~outside
    if turn:
        changes["angle_rad"] = _wrapped(chunk.angle_rad + turn)
        changes["meta"] = {**chunk.meta, ZENITH_OFFSET_META: offset}
    return replace(chunk, **changes)


def _wrapped(angle_rad: np.ndarray) -> np.ndarray:
    """Angles back in (-pi, pi] (a 360 deg field of view turned by the offset), NaN kept."""
    with np.errstate(invalid="ignore"):
        return np.where(
            angle_rad > np.pi,
            angle_rad - 2 * np.pi,
            np.where(angle_rad <= -np.pi, angle_rad + 2 * np.pi, angle_rad),
        )


def as_source(capture: Capture | CaptureSource) -> CaptureSource:
    return MemorySource(capture) if isinstance(capture, Capture) else capture


def iter_chunks(
    source: CaptureSource,
    chunk_profiles: int,
    start: int = 0,
    stop: int | None = None,
    *,
    device: DeviceConfig | None = None,
) -> Iterator[tuple[int, Capture]]:
    """(first profile, chunk) over profiles [start, stop) in chunks of ``chunk_profiles``;
    with ``device``, through :func:`usable_beams`."""
    stop = source.n_profiles if stop is None else min(stop, source.n_profiles)
    for a in range(start, stop, chunk_profiles):
        chunk = source.chunk(a, min(a + chunk_profiles, stop))
        yield a, chunk if device is None else usable_beams(chunk, device)


@dataclass(frozen=True, eq=False)
class ThetaSeries:
    """theta(t): the scanner's cumulative rotation angle at given instants.

    ``t_s`` strictly increasing seconds; ``theta_rad`` cumulative radians (0 = zenith up);
    ``sigma_rad`` an optional one-sigma uncertainty per sample.
    """

    t_s: np.ndarray
    theta_rad: np.ndarray
    sigma_rad: np.ndarray | None = None

    def __post_init__(self) -> None:
        _set(self, "t_s", _frozen(self.t_s, np.float64, "t_s", 1))
        _set(self, "theta_rad", _frozen(self.theta_rad, np.float64, "theta_rad", 1))
        if self.sigma_rad is not None:
            _set(self, "sigma_rad", _frozen(self.sigma_rad, np.float64, "sigma_rad", 1))
            if self.sigma_rad.shape != self.t_s.shape:
                raise DataError("sigma_rad must have one value per sample")
        if self.t_s.shape != self.theta_rad.shape:
            raise DataError(f"{self.t_s.size} times but {self.theta_rad.size} theta values")
        if self.t_s.size == 0:
            raise DataError("theta series is empty")
        if not (np.all(np.isfinite(self.t_s)) and np.all(np.isfinite(self.theta_rad))):
            raise DataError("theta series contains NaN or infinity")
        if np.any(np.diff(self.t_s) <= 0):
            k = int(np.argmax(np.diff(self.t_s) <= 0))
            raise DataError(f"theta times must increase strictly (sample {k + 1})")

    def __len__(self) -> int:
        return int(self.t_s.size)

    def time_shifted(self, offset_s: float) -> ThetaSeries:
        """The same series at ``t_s + offset_s`` (to and from a file's absolute times)."""
        if offset_s == 0:
            return self
        return replace(self, t_s=self.t_s + offset_s)

    def interpolate(self, t_s: np.ndarray) -> np.ndarray:
        """theta at arbitrary times: linear inside, linear extrapolation from the end slopes."""
        t = np.asarray(t_s, dtype=np.float64)
        theta = np.interp(t, self.t_s, self.theta_rad)
        if self.t_s.size >= 2:
            slope0 = (self.theta_rad[1] - self.theta_rad[0]) / (self.t_s[1] - self.t_s[0])
            slope1 = (self.theta_rad[-1] - self.theta_rad[-2]) / (self.t_s[-1] - self.t_s[-2])
            before, after = t < self.t_s[0], t > self.t_s[-1]
            if before.any():  # (most calls lie inside: skip the full-size temporaries)
                theta = np.where(before, self.theta_rad[0] + slope0 * (t - self.t_s[0]), theta)
            if after.any():
                theta = np.where(after, self.theta_rad[-1] + slope1 * (t - self.t_s[-1]), theta)
        return theta


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Sensor poses T_world_sensor at instants: positions (N, 3) in metres, unit quaternions
    (N, 4) in x, y, z, w order (the TUM file order)."""

    t_s: np.ndarray
    positions_xyz: np.ndarray
    quat_xyzw: np.ndarray

    def __post_init__(self) -> None:
        _set(self, "t_s", _frozen(self.t_s, np.float64, "t_s", 1))
        _set(self, "positions_xyz", _frozen(self.positions_xyz, np.float64, "positions_xyz", 2))
        _set(self, "quat_xyzw", _frozen(self.quat_xyzw, np.float64, "quat_xyzw", 2))
        n = self.t_s.size
        if n == 0:
            raise DataError("trajectory is empty")
        if self.positions_xyz.shape != (n, 3) or self.quat_xyzw.shape != (n, 4):
            raise DataError(
                f"trajectory of {n} stamps needs ({n}, 3) positions and ({n}, 4) quaternions, got "
                f"{self.positions_xyz.shape} and {self.quat_xyzw.shape}"
            )
        finite = np.isfinite
        if not (finite(self.t_s).all() and finite(self.positions_xyz).all()):
            raise DataError("trajectory contains NaN or infinity")
        if not finite(self.quat_xyzw).all():
            raise DataError("trajectory quaternions contain NaN or infinity")
        norms = np.linalg.norm(self.quat_xyzw, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            raise DataError("trajectory quaternions must be unit length")
        if np.any(np.diff(self.t_s) <= 0):
            raise DataError("trajectory times must increase strictly")

    def __len__(self) -> int:
        return int(self.t_s.size)

    def time_shifted(self, offset_s: float) -> Trajectory:
        """The same poses at ``t_s + offset_s`` (to and from a file's absolute times)."""
        if offset_s == 0:
            return self
        return replace(self, t_s=self.t_s + offset_s)


@dataclass(frozen=True, eq=False)
class Cloud:
    """A point cloud in the world frame with per-point provenance.

    ``t_s``: a reconstructed cloud's times are relative to its capture's time origin (the
    cloud writers of a run add it); a cloud read from a file has the file's times.

    ``profile_index`` and ``beam_index`` are -1 where unknown (e.g. a TLS reference).
    """

    points_xyz: np.ndarray
    t_s: np.ndarray
    intensity: np.ndarray
    profile_index: np.ndarray
    beam_index: np.ndarray

    def __post_init__(self) -> None:
        _set(self, "points_xyz", _frozen(self.points_xyz, np.float64, "points_xyz", 2))
        n = self.points_xyz.shape[0]
        if self.points_xyz.shape[1:] != (3,):
            raise DataError(f"points_xyz must be (N, 3), got {self.points_xyz.shape}")
        for name, dtype in (
            ("t_s", np.float64),
            ("intensity", np.float32),
            ("profile_index", np.int64),
            ("beam_index", np.int32),
        ):
            arr = _frozen(getattr(self, name), dtype, name, 1)
            if arr.shape != (n,):
                raise DataError(f"{name} has {arr.size} values for {n} points")
            _set(self, name, arr)
        if not np.all(np.isfinite(self.points_xyz)):
            raise DataError("cloud points contain NaN or infinity")

    def __len__(self) -> int:
        return int(self.points_xyz.shape[0])

    @classmethod
    def from_points(
        cls,
        points_xyz: np.ndarray,
        *,
        t_s: np.ndarray | None = None,
        intensity: np.ndarray | None = None,
    ) -> Cloud:
        """A cloud with only positions (and optionally time and intensity) known."""
        n = np.asarray(points_xyz).shape[0]
        return cls(
            points_xyz=points_xyz,
            t_s=np.zeros(n) if t_s is None else t_s,
            intensity=np.full(n, np.nan, np.float32) if intensity is None else intensity,
            profile_index=np.full(n, -1, np.int64),
            beam_index=np.full(n, -1, np.int32),
        )

    def time_shifted(self, offset_s: float) -> Cloud:
        """The same points with ``t_s + offset_s`` (to a file's absolute times)."""
        if offset_s == 0:
            return self
        return replace(self, t_s=self.t_s + offset_s)

    def select(self, mask_or_index: np.ndarray) -> Cloud:
        return Cloud(
            points_xyz=self.points_xyz[mask_or_index],
            t_s=self.t_s[mask_or_index],
            intensity=self.intensity[mask_or_index],
            profile_index=self.profile_index[mask_or_index],
            beam_index=self.beam_index[mask_or_index],
        )

    @staticmethod
    def concatenate(clouds: list[Cloud]) -> Cloud:
        if not clouds:
            raise DataError("no clouds to concatenate")
        return Cloud(
            points_xyz=np.concatenate([c.points_xyz for c in clouds]),
            t_s=np.concatenate([c.t_s for c in clouds]),
            intensity=np.concatenate([c.intensity for c in clouds]),
            profile_index=np.concatenate([c.profile_index for c in clouds]),
            beam_index=np.concatenate([c.beam_index for c in clouds]),
        )
