"""R0 from the distance rolled per turn: each full turn's cloud registered against the next.

Placed with Eq. 8 under a nominal radius R0n, a return at rotation theta lands at::

    y_placed = y_true + (R0n - R0) theta + (terms of theta's phase only)

The phase-only terms (the sensor offset ``R0 - R1`` rotating with theta, the refined theta's
own bias, which a wrong R0 makes a function of the phase) are the same in every turn, so the
cloud of turn k+1 (theta in ``[theta0 + 2 pi (k+1), theta0 + 2 pi (k+2))``) is the cloud of
turn k moved along the track by ``2 pi (R0n - R0)``. Point-to-plane registration (Chen and
Medioni 1992) of turn k+1 onto turn k measures that move as its y translation ``t_y``, and::

    R0 = R0n + t_y / (2 pi)

Only surfaces facing along the track (pillars, end walls, cars, door frames) carry it: a
corridor seen only by its side walls, floor and ceiling says nothing about y, and is refused.

Two things keep the clouds from being exact copies, and the pairs scatter by a few tenths of
a millimetre of R0: a surface is seen from a viewpoint one turn further on, so at another
phase, where theta's phase-dependent error differs (with R0n off, one pass recovers most of
the offset but not all of it: refine theta again with the R0 found, and run it again); and
the wheel's heading drifts (the paper's 0.1 m per 10 m), which Eq. 8's straight track bends
into each sweep a little differently. The pairs are combined robustly, and ``sigma_m`` is
their scatter, which the first of these, a bias shared by all pairs, does not show.

Memory: the capture is read chunk by chunk and each turn's points are thinned to one per
voxel as they come; only the thinned turns being filled and the previous one are held.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from .._deps import import_open3d
from ..compare.geometry import o3d_cloud, rotation_angle_deg
from ..config import DeviceConfig, ReconstructMode
from ..model import Capture, CaptureSource, ThetaSeries, as_source, iter_chunks
from ..numerics import ProgressFn
from ..reconstruct import Eq8Placement, place_beams

TWO_PI = 2.0 * math.pi
PLANAR_SPREAD = 0.05  # a neighbourhood's second eigenvalue over its largest, at least
PLANAR_THIN = 0.1  # its smallest over its second, at most
NORMALS_AGREE = 0.9  # |n_source . n_target| of a correspondence, at least
REFIT_REACH = 2.0  # the refit's pairs lie within this many voxels (ICP's: three)
_GRID_HALF = 1 << 20  # voxel indices in [-2^20, 2^20) per axis: 100 km at 0.1 m, 21 bits each


@dataclass(frozen=True)
class TurnPair:
    """One registration of turn ``turn + 1`` onto turn ``turn``.

    ``shift_y_m``: the registration's translation along the track (``t_y``), with the axle at
    the start of turn k+1 as origin; ``information_y``: how many correspondences the y
    translation rests on, the Schur complement of the point-to-plane Hessian's y entry (sum
    of ``n_y^2`` with the other five degrees of freedom free; unit-less, a count of points
    facing straight along the track); ``sigma_y_m``: the formal standard error of ``t_y``
    (residuals taken as independent, which neighbouring points are not: a lower bound);
    ``rotation_deg`` and ``translation_xz_m``: the rest of the transform, which should stay
    near identity; ``used``: the pair entered R0, else ``note`` says why not.
    """

    turn: int
    shift_y_m: float
    information_y: float
    sigma_y_m: float
    rotation_deg: float
    translation_xz_m: float
    fitness: float
    rmse_m: float
    n_correspondences: int
    used: bool
    note: str = ""


@dataclass(frozen=True)
class TurnRadius:
    """R0 from the turns' registrations, or why the capture cannot give it.

    ``r0_m`` is the mean of the used pairs' radii, or the nominal ``R0n`` when not
    ``observable`` (``sigma_m`` infinite); ``sigma_m`` is empirical: the standard error of
    the mean from the scatter of every pair that passed the checks, before the outlier cut
    (with one such pair, its formal error); ``shifts_m`` and ``information_y`` hold every
    pair's ``t_y`` and y information in turn order (:class:`TurnPair` for the rest). Falsy
    when not observable.
    """

    r0_m: float
    sigma_m: float
    nominal_r0_m: float
    n_turns: int
    n_pairs: int  # pairs used
    shifts_m: tuple[float, ...]
    information_y: tuple[float, ...]
    pairs: tuple[TurnPair, ...] = field(default=())
    observable: bool = True
    reason: str = ""

    def __bool__(self) -> bool:
        return self.observable

    @property
    def distance_per_turn_m(self) -> float:
        """2 pi R0: what ``device.distance_per_turn_m`` should be."""
        return TWO_PI * self.r0_m

    def report(self) -> dict[str, object]:
        return {
            "observable": self.observable,
            "reason": self.reason,
            "r0_m": self.r0_m,
            "sigma_m": self.sigma_m,
            "nominal_r0_m": self.nominal_r0_m,
            "n_turns": self.n_turns,
            "n_pairs": self.n_pairs,
            "pairs": [asdict(p) for p in self.pairs],
        }


def radius_from_turns(
    source: CaptureSource | Capture,
    theta: ThetaSeries,
    device: DeviceConfig,
    *,
    voxel_m: float = 0.1,
    normal_radius_m: float = 0.4,
    max_range_m: float = 40.0,
    min_information: float = 60.0,
    max_rotation_deg: float = 3.0,
    chunk_profiles: int = 512,
    progress: ProgressFn | None = None,
) -> TurnRadius:
    """R0 from the y shift between consecutive full turns' clouds (see the module docstring).

    Parameters
    ----------
    source : the capture (in memory or streamed).
    theta : the refined theta (refined with ``device``), placed per point with Eq. 8.
    device : the device the cloud is placed with; its ``rolling_radius_m`` is R0n.
    voxel_m : each turn keeps one point per voxel of this edge; the ICP seeks correspondences
        within three voxels, the refit within ``REFIT_REACH``.
    normal_radius_m : the neighbourhood a point's plane is fitted in; it must span the
        stripes neighbouring profiles leave on a surface a few metres away.
    max_range_m : returns farther from the scanner are left out (sparse, and theta's error
        grows with range there).
    min_information : a pair whose y information (:class:`TurnPair`) is below this many
        points facing along the track is not used.
    max_rotation_deg : a pair whose registration turns more than this is not used (a wrong
        convergence); the floor's relief pitches a turn's cloud by a degree or so, and the
        heading's drift turns it.
    """
    r0n = device.rolling_radius_m
    source = as_source(source)
    theta0 = float(theta.interpolate(source.profile_t_s[:1])[0])
    turns_rolled = _turns_rolled(source, theta, theta0)
    refuse = _refusal(theta, source, turns_rolled)
    if refuse:
        return _unobservable(r0n, int(max(turns_rolled, 0)), refuse)
    n_turns = int(turns_rolled)
    pairs: list[TurnPair] = []
    previous: tuple[int, np.ndarray, np.ndarray] | None = None
    for k, points in _turn_clouds(
        source, theta, device, theta0, n_turns, voxel_m, max_range_m, chunk_profiles, progress
    ):
        points, normals = _planar_points(points, normal_radius_m)
        if previous is not None and previous[0] == k - 1:
            # origin: the axle at the start of turn k, about which a turn's cloud turns when the
            # wheel pitches (a rotation about the floor would move it along y by R0 times that)
            origin = np.array([0.0, r0n * (theta0 + TWO_PI * k), r0n])
            pair = _register(
                (previous[1] - origin, previous[2]), (points - origin, normals), voxel_m, k - 1
            )
            pairs.append(_judge(pair, min_information, max_rotation_deg))
        previous = (k, points, normals)
    return _combine(pairs, r0n, n_turns)


def _turns_rolled(source: CaptureSource, theta: ThetaSeries, theta0: float) -> float:
    """Full turns past the first profile's phase (theta is cumulative; its largest value)."""
    t = source.profile_t_s
    inside = theta.theta_rad[(theta.t_s >= t[0]) & (theta.t_s <= t[-1])]
    end = float(theta.interpolate(t[-1:])[0])
    top = max(end, float(inside.max())) if inside.size else end
    return (top - theta0) / TWO_PI


def _refusal(theta: ThetaSeries, source: CaptureSource, turns_rolled: float) -> str:
    t = source.profile_t_s
    th = theta.interpolate(t)
    if float(np.ptp(th)) < 0.05:
        return (
            f"the wheel stands still the whole capture (theta spans {np.ptp(th):.3f} rad): "
            "no turn was rolled"
        )
    if turns_rolled < 2.0:
        return (
            f"only {turns_rolled:.2f} turns rolled: two full turns are the least to register "
            "one against the next"
        )
    return ""


def _thin(points_xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """The first point in each occupied voxel of a grid fixed in the world (so thinning chunk
    by chunk and then the turn gives the turn's own thinning, whatever the chunks): a real
    point lies on a surface, where a voxel's centroid at a corner or an edge lies off all."""
    ijk = np.floor(points_xyz / voxel_m).astype(np.int64) + _GRID_HALF
    key = (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]
    _, first = np.unique(key, return_index=True)
    return points_xyz[np.sort(first)]


def _turn_clouds(
    source: CaptureSource,
    theta: ThetaSeries,
    device: DeviceConfig,
    theta0: float,
    n_turns: int,
    voxel_m: float,
    max_range_m: float,
    chunk_profiles: int,
    progress: ProgressFn | None,
) -> Iterator[tuple[int, np.ndarray]]:
    """(k, world points of turn k, downsampled) for each full turn, in order, as each completes.

    A turn is complete once a chunk holds no point of it or of an earlier turn (theta is
    cumulative; a wheel rocking back into a finished turn after that is not followed).
    """
    placement = Eq8Placement(theta, device, ReconstructMode.PER_POINT)
    filling: dict[int, list[np.ndarray]] = {}
    n = source.n_profiles
    for a, chunk in iter_chunks(source, chunk_profiles, device=device):
        with np.errstate(invalid="ignore"):
            chunk = replace(chunk, valid=chunk.valid & (chunk.range_m <= max_range_m))
        cloud = place_beams(chunk, placement.place_fn(chunk), first_profile=a)
        k = np.floor((theta.interpolate(cloud.t_s) - theta0) / TWO_PI).astype(np.int64)
        for turn in np.unique(k):
            if 0 <= turn < n_turns:
                points = cloud.points_xyz[k == turn]
                filling.setdefault(int(turn), []).append(_thin(points, voxel_m))
        lowest = int(k.min()) if k.size else -1
        for turn in sorted(t for t in filling if t < lowest):
            yield turn, _thin(np.concatenate(filling.pop(turn)), voxel_m)
        if progress:
            progress(min(a + chunk_profiles, n), n)
    for turn in sorted(filling):
        yield turn, _thin(np.concatenate(filling.pop(turn)), voxel_m)


def _register(
    target: tuple[np.ndarray, np.ndarray],
    source: tuple[np.ndarray, np.ndarray],
    voxel_m: float,
    turn: int,
) -> TurnPair:
    """Turn k+1 (``source``: planar points and their normals) onto turn k (``target``), the
    axle at the start of turn k+1 as origin: Open3D's point-to-plane ICP from identity (the
    shift sought is millimetres, far inside the basin), then :func:`_refit` from there."""
    o3d = import_open3d()
    reg = o3d.pipelines.registration
    (target, target_normals), (source, source_normals) = target, source
    if min(len(source), len(target)) < 6:
        note = "a turn without planar surfaces within range"
        return TurnPair(turn, 0.0, 0.0, math.inf, 0.0, 0.0, 0.0, math.nan, 0, False, note)
    result = reg.registration_icp(
        o3d_cloud(source),
        o3d_cloud(target, target_normals),
        3 * voxel_m,
        np.eye(4),
        reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=voxel_m)),
        reg.ICPConvergenceCriteria(1e-9, 1e-9, 30),
    )
    fit = _refit(
        np.array(result.transformation), source, source_normals, target, target_normals, voxel_m
    )
    return TurnPair(
        turn=turn,
        shift_y_m=float(fit.T[1, 3]),
        information_y=fit.information_y,
        sigma_y_m=fit.sigma_y_m,
        rotation_deg=rotation_angle_deg(fit.T[:3, :3]),
        translation_xz_m=float(math.hypot(fit.T[0, 3], fit.T[2, 3])),
        fitness=fit.n / max(len(source), 1),
        rmse_m=fit.rmse_m,
        n_correspondences=fit.n,
        used=True,
    )


@dataclass(frozen=True)
class _Fit:
    T: np.ndarray  # (4, 4) source to target
    information_y: float
    sigma_y_m: float
    rmse_m: float
    n: int  # correspondences


def _refit(
    T0: np.ndarray,
    source: np.ndarray,
    source_normals: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    voxel_m: float,
    iterations: int = 30,
) -> _Fit:
    """Point-to-plane Gauss-Newton from ICP's transform, with only like-facing pairs.

    Where two faces meet (a pillar's front and side), a source point's nearest target can lie
    on the other face: a residual at the true transform, and the faces a sweep sees there
    change as the wheel rolls past, so these pairs pull the shift along the track by about a
    millimetre. Here a pair must have normals within ``NORMALS_AGREE`` and lie within
    ``REFIT_REACH`` voxels; Tukey weights ``k = voxel_m``, pairs re-sought every iteration.
    """
    tree = cKDTree(target)
    R, t = T0[:3, :3].copy(), T0[:3, 3].copy()
    for _ in range(iterations):
        p, n, r, w, J = _pairs(R, t, source, source_normals, target, target_normals, tree, voxel_m)
        if p.shape[0] < 6:
            break
        try:
            step = -np.linalg.solve((J * w[:, None]).T @ J, J.T @ (w * r))
        except np.linalg.LinAlgError:
            break
        turn = _rotation(step[:3])
        R, t = turn @ R, turn @ t + step[3:]
        if np.max(np.abs(step)) < 1e-7:  # 0.1 um, 0.1 urad
            break
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    p, n, r, w, J = _pairs(R, t, source, source_normals, target, target_normals, tree, voxel_m)
    if p.shape[0] < 6:
        return _Fit(T, 0.0, math.inf, math.nan, int(p.shape[0]))
    info, sigma = _y_information((J * w[:, None]).T @ J, w, r)
    return _Fit(T, info, sigma, float(np.sqrt(np.mean(r**2))), int(p.shape[0]))


def _pairs(R, t, source, source_normals, target, target_normals, tree, voxel_m):
    """The moved source points with a like-facing target point near enough, their target
    normals, point-to-plane residuals, Tukey weights and Jacobian ``[p x n, n]``."""
    p = source @ R.T + t
    d, j = tree.query(p, distance_upper_bound=REFIT_REACH * voxel_m, workers=-1)
    ok = np.isfinite(d)
    ok[ok] &= (
        np.abs(np.einsum("ij,ij->i", source_normals[ok] @ R.T, target_normals[j[ok]]))
        >= NORMALS_AGREE
    )
    p, n = p[ok], target_normals[j[ok]]
    r = np.einsum("ij,ij->i", p - target[j[ok]], n)
    w = np.clip(1.0 - (r / voxel_m) ** 2, 0.0, None) ** 2
    return p, n, r, w, np.hstack([np.cross(p, n), n])


def _rotation(w: np.ndarray) -> np.ndarray:
    """The rotation by vector ``w`` (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-15:
        return np.eye(3)
    k = w / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


def _planar_points(points: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The points whose neighbourhood within ``radius_m`` is a plane, and its unit normals.

    Each profile is a line through the scene, and at a few degrees between profiles a far
    surface is a set of parallel stripes: within one stripe the neighbours are collinear and
    their covariance fixes no normal. Kept: neighbourhoods spread in two directions
    (``l2 >= 0.05 l3``) and thin in the third (``l1 <= 0.1 l2``), eigenvalues ascending.
    """
    o3d = import_open3d()
    pcd = o3d_cloud(points)
    pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=40))
    cov = np.asarray(pcd.covariances)
    lam, vec = np.linalg.eigh(cov)
    keep = (lam[:, 1] >= PLANAR_SPREAD * lam[:, 2]) & (lam[:, 0] <= PLANAR_THIN * lam[:, 1])
    keep &= lam[:, 2] > 0
    return points[keep], vec[keep, :, 0]


def _y_information(H: np.ndarray, w: np.ndarray, r: np.ndarray) -> tuple[float, float]:
    """The y translation's information at the optimum and its formal standard error.

    ``H = sum w J^T J`` (Tukey weights ``w``, ``J`` the derivatives of the point-to-plane
    residuals in rotation then translation); the y information with every other parameter
    free is ``1 / (H^-1)_yy``: for unit normals, the count of correspondences facing straight
    along the track that would pin y as well. The error takes the residuals as independent,
    which neighbouring points are not: a lower bound.
    """
    try:
        var_yy = float(np.linalg.inv(H)[4, 4])
    except np.linalg.LinAlgError:
        return 0.0, math.inf
    if not math.isfinite(var_yy) or var_yy <= 0:
        return 0.0, math.inf
    dof = max(float(w.sum()) - H.shape[0], 1.0)
    return 1.0 / var_yy, math.sqrt(float(np.sum(w * r**2)) / dof * var_yy)


def _judge(pair: TurnPair, min_information: float, max_rotation_deg: float) -> TurnPair:
    if not pair.used:
        return pair
    if not pair.information_y >= min_information:
        note = (
            f"y information {pair.information_y:.1f} < {min_information:g}: no surface faces "
            "along the track"
        )
        return replace(pair, used=False, note=note)
    if pair.rotation_deg > max_rotation_deg:
        note = f"registration turned {pair.rotation_deg:.2f} deg > {max_rotation_deg:g} deg"
        return replace(pair, used=False, note=note)
    return pair


def _combine(pairs: list[TurnPair], r0n: float, n_turns: int) -> TurnRadius:
    """The used pairs' radii, outliers beyond 3.5 robust sigmas of the median dropped, averaged."""
    used = [p for p in pairs if p.used]
    shifts = tuple(p.shift_y_m for p in pairs)
    info = tuple(p.information_y for p in pairs)
    if not used:
        notes = "; ".join(sorted({p.note for p in pairs})) or "no pair registered"
        return _unobservable(
            r0n,
            n_turns,
            f"no pair of turns constrains the shift along the track ({notes})",
            pairs=tuple(pairs),
            shifts=shifts,
            info=info,
        )
    r0 = np.array([r0n + p.shift_y_m / TWO_PI for p in used])
    # The scatter of every pair that passed, before the outlier cut: sigma stays honest when
    # the cut keeps a tight cluster by chance.
    if r0.size >= 2:
        sigma = float(np.std(r0, ddof=1) / math.sqrt(r0.size))
    else:
        sigma = used[0].sigma_y_m / TWO_PI
    if r0.size >= 3:
        med = float(np.median(r0))
        mad = 1.4826 * float(np.median(np.abs(r0 - med)))
        floor = max(p.sigma_y_m for p in used) / TWO_PI
        keep = np.abs(r0 - med) <= 3.5 * max(mad, floor)
        dropped = {p.turn for p, k in zip(used, keep) if not k}
        pairs = [
            replace(p, used=False, note="outlier among the pairs") if p.turn in dropped else p
            for p in pairs
        ]
        r0 = r0[keep]
        used = [p for p, k in zip(used, keep) if k]
    return TurnRadius(
        r0_m=float(np.mean(r0)),
        sigma_m=sigma,
        nominal_r0_m=r0n,
        n_turns=n_turns,
        n_pairs=len(used),
        shifts_m=shifts,
        information_y=info,
        pairs=tuple(pairs),
    )


def _unobservable(
    r0n: float,
    n_turns: int,
    reason: str,
    *,
    pairs: tuple[TurnPair, ...] = (),
    shifts: tuple[float, ...] = (),
    info: tuple[float, ...] = (),
) -> TurnRadius:
    return TurnRadius(
        r0_m=r0n,
        sigma_m=math.inf,
        nominal_r0_m=r0n,
        n_turns=n_turns,
        n_pairs=0,
        shifts_m=shifts,
        information_y=info,
        pairs=pairs,
        observable=False,
        reason=reason,
    )
