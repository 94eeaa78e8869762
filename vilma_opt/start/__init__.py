"""Where the refinement starts: theta from the scan data with no guess of theta, and checks.

The paper's estimate (:mod:`vilma_opt.estimate`) reads theta from the minimum range of two
channels, so one sporadic short return can put it radians off for a second, and a refinement
started there loses those stretches for good. This stage removes that single point of failure:

1. :mod:`.floorline`: the floor as a line of constant height in the scan plane, per profile
   half, by consensus of every return near the wheel (short and long returns are outvoted);
   it says cos(theta) and which side of the axis the floor is on, with no theta guess;
2. :mod:`.rest`: rests from the data alone (consecutive profiles repeat up to noise), with or
   without the floor in view;
3. :mod:`.branch`: the branch (theta or -theta) and the turn count resolved globally, as the
   cheapest monotone, smooth motion through the floor lines and the rests (dynamic
   programming: the exact optimum of the discretised problem);
4. :func:`choose_start`: the paper's estimates (faithful and robust) are candidates too; every
   candidate is scored by how well it explains the floor lines and the best one starts the
   refinement;
5. :mod:`.recover`: after a solve, the stretches where the solution no longer explains the
   floor lines while the start does (:func:`lost_stretches`) are refined again from the
   start's path, both mirror branches of a rest near a vertical are tried, and what the data
   do not decide is reported (ambiguous stretches).

:class:`Start` also hands the refinement what the floor lines say beyond the refinement's own
floor candidates: lines farther than ``refine.max_floor_range_m`` where it has none
(:meth:`Start.floor_observations`), the "no floor in view" bound (:meth:`Start.blind`) and the
rests with the floor out of view (:meth:`Start.blind_rests`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import DeviceConfig, StartConfig
from ..model import ThetaSeries
from ..numerics import true_runs
from ..refine import Blind
from ..refine.observe import FloorObservations
from .branch import (
    BLIND,
    BLIND_REST,
    BranchObservations,
    BranchOptions,
    BranchSolution,
    solve_branch,
)
from .floorline import (
    COUNT,
    N_FIELDS,
    SIGMA,
    T_MEAN,
    U0,
    X_SPAN,
    FloorLineOptions,
    FloorLines,
    detect_floor_lines,
)
from .rest import RestScanner, classify

__all__ = [
    "NoStart",
    "Start",
    "StartScanner",
    "StartData",
    "choose_start",
    "lost_stretches",
]

_FAR_PRIOR = 2.0  # added cost of taking a farther line of a half for the floor
_NARROW_PRIOR = 1.0  # ... of a line spanning less than 0.3 m across the track
_VERTICAL_COS = 0.9  # rests are not trusted within ~0.45 rad of a vertical (see rest_pairs_used)


def line_options(config: StartConfig) -> FloorLineOptions:
    return FloorLineOptions(
        max_range_m=config.floor_max_range_m,
        lateral_m=config.floor_lateral_m,
        window_m=config.floor_window_m,
    )


class StartScanner:
    """What the start needs from the beams, collected chunk by chunk in the scan pass."""

    def __init__(self, n_beams: int, device: DeviceConfig, config: StartConfig):
        self.device, self.options = device, line_options(config)
        self.lines: list[FloorLines] = []
        self.valid: list[np.ndarray] = []
        self.rest = RestScanner(n_beams)

    def add(self, chunk) -> None:
        self.lines.append(detect_floor_lines(chunk, self.device, self.options))
        self.valid.append(chunk.valid.sum(axis=1).astype(np.int32))
        self.rest.add(chunk)

    def finish(self) -> StartData:
        lines = (
            FloorLines.concatenate(self.lines)
            if self.lines
            else FloorLines(np.zeros((0, 2, 4, N_FIELDS)))
        )
        valid = np.concatenate(self.valid) if self.valid else np.zeros(0, np.int32)
        return StartData(lines=lines, changes=self.rest.changes(), valid=valid)


@dataclass(frozen=True, eq=False)
class StartData:
    """Per profile: the candidate floor lines of both halves, the range changes at each lag and
    the number of valid returns."""

    lines: FloorLines
    changes: np.ndarray  # (P, len(rest.LAGS))
    valid: np.ndarray  # (P,) int32

    @property
    def n_profiles(self) -> int:
        return self.lines.n_profiles


def branch_observations(
    lines: FloorLines,
    device: DeviceConfig,
    config: StartConfig,
    *,
    zenith_t_s: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    resting: np.ndarray | None = None,
) -> BranchObservations:
    """What the floor lines say about theta, per profile half (see :mod:`.branch`):

    * a half that shows lines: each candidate's cos(theta) and sigma, and a prior cost: 0 for
      the nearest line of the half, more for a farther one, a narrow one, or one the other
      half does not show too (the floor passes under the wheel and is seen on both sides; a
      face across the path, a door recess or a pillar, on one);
    * with ``zenith_t_s`` and ``valid``: a half that shows none in a profile that holds returns
      says the floor is out of view, |cos theta| <= :func:`blind_cos_max` (a hinge);
    * ``resting`` (P,): profiles in a rest; a rest with the floor out of view
      (:func:`floor_out_of_view`) gives one row cos(theta) = 0 within the band's spread
      (:func:`blind_rest_sigma`).
    """
    r0 = device.rolling_radius_m
    n_prof, _, n_cand, n_fields = lines.table.shape
    cos3 = lines.cos_theta(r0)  # (P, 2, J)
    confirmed = _confirmed(lines, cos3)
    table = lines.table.reshape(-1, n_cand, n_fields)
    cos = cos3.reshape(-1, n_cand)
    confirmed = confirmed.reshape(-1, n_cand)
    has = np.isfinite(cos).any(axis=1)
    table, cos, confirmed = table[has], cos[has], confirmed[has]
    count = table[..., COUNT]
    fit_u = table[..., SIGMA] / np.sqrt(np.maximum(count, 1))
    sigma = line_sigma(cos, fit_u, r0, config.floor_flatness_m)
    dist = np.where(np.isfinite(cos), np.abs(table[..., U0]), np.inf)
    prior = np.where(dist <= dist.min(axis=1, keepdims=True), 0.0, _FAR_PRIOR)
    prior = prior + np.where(table[..., X_SPAN] < 0.3, _NARROW_PRIOR, 0.0)
    prior = prior + np.where(confirmed, 0.0, _ONE_SIDED_PRIOR)
    w = np.where(np.isfinite(cos), count, 0.0)
    t = (w * np.nan_to_num(table[..., T_MEAN])).sum(axis=1) / w.sum(axis=1)
    obs = BranchObservations(t_s=t, cos=cos, sigma=sigma, prior=prior, fit_u_m=fit_u)
    if zenith_t_s is None or valid is None:
        return obs
    zenith = np.asarray(zenith_t_s)
    cmax = blind_cos_max(lines, device, config)
    # (P, 2)
    empty_half = ~(lines.table[..., COUNT] > 0).any(axis=2) & (np.asarray(valid) >= 20)[:, None]
    still = np.zeros(n_prof, bool) if resting is None else np.asarray(resting, bool)
    blind = floor_out_of_view(lines, valid, r0, cmax)
    p, _ = np.nonzero(empty_half)  # a hinge per empty half, at rest too: the band is a bound
    parts = [
        obs,
        BranchObservations(
            t_s=zenith[p],
            cos=np.full((p.size, 1), cmax),
            sigma=np.full((p.size, 1), _BLIND_SIGMA),
            prior=np.zeros((p.size, 1)),
            kind=np.full(p.size, BLIND, np.int8),
        ),
    ]
    # one row per blind rest: the band's whole information about that one angle
    mids = [(a + b - 1) // 2 for a, b in true_runs(blind & still)]
    if mids:
        k = len(mids)
        parts.append(
            BranchObservations(
                t_s=zenith[mids],
                cos=np.zeros((k, 1)),
                sigma=np.full((k, 1), blind_rest_sigma(cmax)),
                prior=np.zeros((k, 1)),
                kind=np.full(k, BLIND_REST, np.int8),
            )
        )
    both = BranchObservations.concatenate(parts)
    return both.select(np.argsort(both.t_s, kind="stable"))


_ONE_SIDED_PRIOR = 1.0  # added cost of a line the other half of its profile does not show


def _confirmed(lines: FloorLines, cos3: np.ndarray) -> np.ndarray:
    """(P, 2, J): the other half of the profile shows a line at the same u (within 5 cm or 5 %)."""
    u3 = lines.table[..., U0]
    other = u3[:, ::-1, None, :]
    near_other = np.isfinite(cos3[:, ::-1, None, :]) & (
        np.abs(u3[..., None] - other) <= np.maximum(0.05, 0.05 * np.abs(u3[..., None]))
    )
    return near_other.any(axis=-1)


def floor_out_of_view(
    lines: FloorLines, valid: np.ndarray, r0_m: float, cos_max: float
) -> np.ndarray:
    """(P,) profiles that hold returns (20 or more) but show the floor nowhere for sure: no
    line both halves show over 0.3 m of X, and none that would put the floor clearly in view
    (|cos| above twice cos_max). A lone, narrow line near the horizontal is more often a face
    across the path (a door recess) than the floor."""
    cos3 = lines.cos_theta(r0_m)
    found = np.isfinite(cos3)
    wide = lines.table[..., X_SPAN] >= 0.3
    sure = found & ((_confirmed(lines, cos3) & wide) | (np.abs(np.nan_to_num(cos3)) > 2 * cos_max))
    return ~sure.any(axis=(1, 2)) & (np.asarray(valid) >= 20)


_TURN_IN_HALF_RAD = 0.003  # theta's spread over the floor returns of one half profile


def line_sigma(cos: np.ndarray, fit_u_m: np.ndarray, r0_m: float, flatness_m: float) -> np.ndarray:
    """Standard deviation of a line's cos(theta): d cos / d u = R0 / u^2 = cos^2 / R0 times the
    line's error in u (its fit and how far the floor departs from it), and the turn within a
    half profile (sin theta times a few mrad)."""
    c = np.nan_to_num(cos)
    sigma_u = np.sqrt(fit_u_m**2 + flatness_m**2)
    return np.sqrt(
        (c * c * sigma_u / r0_m) ** 2 + (1.0 - np.minimum(c * c, 1.0)) * _TURN_IN_HALF_RAD**2 + 1e-8
    )


_BLIND_SIGMA = 0.02  # of |cos theta| above blind_cos_max where no floor is in view


def blind_rest_sigma(cos_max: float) -> float:
    """At rest with no floor in view the data say only |cos theta| < cos_max: every angle of the
    band is as likely, and its centre (the scanner parallel to the floor) is the estimate of
    least expected error, with the band's standard deviation (uniform: half-width / sqrt 3)."""
    return cos_max / np.sqrt(3.0)


def blind_cos_max(lines: FloorLines, device: DeviceConfig, config: StartConfig) -> float:
    """|cos theta| below which this capture's floor lines go out of view: 1.25 times the 2nd
    percentile of |cos| of the nearest lines found (the floor is lost at the range limit, or
    earlier at grazing incidence), at least R0 over the range limit."""
    c = lines.cos_theta(device.rolling_radius_m)
    best = lines.best()
    p, h = np.nonzero(best >= 0)
    vals = np.abs(c[p, h, best[p, h]])
    vals = vals[np.isfinite(vals)]
    floor = device.rolling_radius_m / config.floor_max_range_m
    return float(max(1.25 * np.percentile(vals, 2), floor)) if vals.size else floor


@dataclass(frozen=True, eq=False)
class Start:
    """The refinement's start and what it was chosen from."""

    theta: ThetaSeries  # at the profile instants
    method: str  # "floor lines", "paper", "paper, robust channels", "given"
    scores: dict[str, float]  # per candidate: mean floor-line cost (lower is better)
    branch: BranchSolution | None
    observations: BranchObservations
    rest_pairs: np.ndarray  # (P - 1,) bool: theta_k = theta_k+1 held (see rest_pairs_used)
    moving_pairs: np.ndarray  # (P - 1,) bool: the profiles show motion
    upright: bool  # the capture starts zenith up (theta(0) = 0 is held)
    start_tilt_rad: float  # |theta| at the start from the floor lines (inf: no floor seen)
    cap: float
    lines: FloorLines
    flatness_m: float
    r0_m: float
    blind_rest_profiles: np.ndarray  # (P,) bool: at rest with no floor in view
    cos_max: float  # blind_cos_max of the capture
    notes: list[str] = field(default_factory=list)

    def floor_observations(
        self,
        guess: ThetaSeries,
        have: FloorObservations,
        device: DeviceConfig,
        *,
        distance_sigma: float = 0.003,
    ) -> FloorObservations:
        """The refinement's floor observations from the floor lines, for the profiles the
        refinement's own extraction left without any (the floor beyond its range, as when the
        scanner rests nearly parallel to the floor): per half, the line that fits ``guess``
        (within 3 sigma), as R0 + u0 cos(theta) = 0 at the line's mean instant. Their scale
        grows with the line's distance (``distance_sigma`` per metre: a far floor line sees
        the floor away from the wheel, where a slope has moved it). A scan plane turned off
        the axle (``device.scan_plane_tilt_deg`` psi) only tilts a floor line, by
        sin(psi) tan(theta) (:mod:`vilma_opt.refine.observe`): u0, its value at X = 0, is
        exact without it."""
        lines = self.lines
        n_prof = lines.n_profiles
        seen = np.zeros(n_prof, bool)
        seen[np.asarray(have.profile, np.int64)] = True
        rows = np.flatnonzero(~seen)
        empty = have.select(np.zeros(len(have), bool))
        if rows.size == 0:
            return empty
        table = lines.table[rows]  # (R, 2, J, F)
        cos = lines.cos_theta(device.rolling_radius_m)[rows]
        sigma_u = np.sqrt(
            table[..., SIGMA] ** 2 / np.maximum(table[..., COUNT], 1) + self.flatness_m**2
        )
        sigma_c = np.sqrt(
            (np.nan_to_num(cos) ** 2 * sigma_u / device.rolling_radius_m) ** 2 + 0.003**2
        )
        c_guess = np.cos(guess.interpolate(np.nan_to_num(table[..., T_MEAN])))
        e = np.where(np.isfinite(cos), (cos - c_guess) / sigma_c, np.inf)
        j = np.argmin(np.abs(e), axis=-1)  # (R, 2)
        pick = np.take_along_axis(table, j[..., None, None], axis=2)[:, :, 0]  # (R, 2, F)
        ok = np.take_along_axis(np.abs(e), j[..., None], axis=2)[..., 0] < 3.0
        prof = np.repeat(rows[:, None], 2, axis=1)[ok]
        pick = pick[ok]
        u0 = pick[:, U0]
        n = pick[:, COUNT]
        return FloorObservations(
            t_s=pick[:, T_MEAN],
            a_m=u0,
            b_m=np.zeros(u0.size),
            sigma_m=np.sqrt(pick[:, SIGMA] ** 2 / n + (distance_sigma * np.abs(u0)) ** 2),
            n_points=n.astype(np.int64),
            profile=prof.astype(np.int64),
            spread_m=pick[:, SIGMA],
        )

    def blind(self) -> Blind | None:
        """The instants with no floor in view (moving), for the refinement."""
        b = self.observations.flags()
        if not b.any():
            return None
        return Blind(self.observations.t_s[b], float(self.observations.cos[b, 0][0]), _BLIND_SIGMA)

    def blind_rests(self, device: DeviceConfig) -> FloorObservations:
        """The refinement's rows for rests with no floor in view: cos(theta) = 0 within
        :func:`blind_rest_sigma`, written as a floor row R0 + A cos(theta) with A = R0 / eps
        (its zero at cos theta = -eps, eps = 1e-6) and scale A sigma."""
        o = self.observations
        rows = o.kinds() == BLIND_REST
        n = int(rows.sum())
        a = device.rolling_radius_m / 1e-6
        return FloorObservations(
            t_s=o.t_s[rows],
            a_m=np.full(n, a),
            b_m=np.zeros(n),
            sigma_m=a * o.sigma[rows, 0],
            n_points=np.ones(n, np.int64),
            profile=np.full(n, -1, np.int64),
            spread_m=np.zeros(n),
        )

    def explains(self, t0_s: float, t1_s: float) -> bool | None:
        """Whether the start's monotone motion explains the floor lines of [t0, t1] (mean cost of
        its half profiles below a quarter of the cap); None without floor lines there."""
        if self.branch is None:
            return None
        inside = (self.observations.t_s >= t0_s) & (self.observations.t_s <= t1_s)
        if inside.sum() < 4:
            return None
        sub = self.observations.select(inside)
        cost = sub.cost(self.branch.interpolate(sub.t_s), self.cap)
        return bool(np.mean(cost) < 0.25 * self.cap)

    def report(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "scores": {k: round(v, 4) for k, v in self.scores.items()},
            "upright": self.upright,
            "start_tilt_rad": self.start_tilt_rad if np.isfinite(self.start_tilt_rad) else None,
            "rest_profiles": int(self.rest_pairs.sum()),
            "floor_line_profiles": int(np.unique(np.round(self.observations.t_s, 6)).size),
            "notes": list(self.notes),
        }


def choose_start(
    data: StartData,
    zenith_t_s: np.ndarray,
    profile_t_s: np.ndarray,
    device: DeviceConfig,
    config: StartConfig,
    *,
    candidates: dict[str, ThetaSeries],
    initial_zero: bool,
    given: ThetaSeries | None = None,
) -> Start:
    """The start (see the module docstring): the global floor-line solution and ``candidates``
    (the paper's estimates), scored alike; ``given`` (``--initial``) is used as it is but scored.

    ``initial_zero``: the paper's theta(0) = 0 may be held when the floor lines show the
    capture starting upright (within 0.15 rad).
    """
    from ..config import StartMethod

    none = np.zeros(max(data.n_profiles - 1, 0), bool)
    rest, moving = classify(data.changes) if config.rests and data.n_profiles > 1 else (none, none)
    rest = rest_pairs_used(rest, data.lines, device)
    resting = np.r_[rest, False] | np.r_[False, rest]
    obs = branch_observations(
        data.lines, device, config, zenith_t_s=zenith_t_s, valid=data.valid, resting=resting
    )
    options = BranchOptions(
        bins=config.branch_bins,
        step_profiles=config.branch_step_profiles,
        max_speed_rad_s=config.max_speed_rad_s,
    )
    cap = options.obs_cap
    rate = 1.0 / float(np.median(np.diff(profile_t_s))) if profile_t_s.size > 1 else 95.0
    branch = None
    scores: dict[str, float] = {}
    series: dict[str, ThetaSeries] = {}
    notes: list[str] = []
    if config.method is not StartMethod.PAPER and obs.t_s.size:
        pair_t = 0.5 * (zenith_t_s[1:] + zenith_t_s[:-1])
        branch = solve_branch(
            obs,
            float(profile_t_s[0]),
            float(zenith_t_s[-1]) + 1e-6,
            rate,
            rest=rest,
            moving=moving,
            rest_t_s=pair_t,
            options=options,
        )
        series["floor lines"] = ThetaSeries(
            t_s=zenith_t_s, theta_rad=branch.interpolate(zenith_t_s)
        )
    if config.method is not StartMethod.FLOOR_LINES or not series:
        series.update(candidates)
    for name, theta in series.items():
        scores[name] = _score(theta, obs, cap)
    if given is not None:
        scores["given"] = _score(given, obs, cap)
        chosen, theta = "given", given
    elif not series:
        raise NoStart(
            "the floor is never seen (no floor line in any profile) and the paper's estimate failed"
        )
    else:
        chosen = min(series, key=lambda k: (scores[k], k != "floor lines"))
        theta = series[chosen]
    tilt = _start_tilt(data.lines, device)
    cos_max = blind_cos_max(data.lines, device, config)
    upright = initial_zero and tilt <= _UPRIGHT_START_RAD
    if upright and chosen != "given":
        # the paper's theta(0) = 0, where the floor lines show it: the start's own value near
        # the vertical (flat there) gives way to it
        theta = ThetaSeries(
            t_s=theta.t_s, theta_rad=theta.theta_rad - _turns_offset(theta.theta_rad[0])
        )
    if (
        chosen != "floor lines"
        and "floor lines" in scores
        and scores["floor lines"] < scores[chosen]
    ):
        notes.append(f"started from {chosen} although the floor lines fit better")
    return Start(
        theta=theta,
        method=chosen,
        scores=scores,
        branch=branch,
        observations=obs,
        rest_pairs=rest,
        moving_pairs=moving,
        upright=upright,
        start_tilt_rad=tilt,
        cap=cap,
        lines=data.lines,
        flatness_m=config.floor_flatness_m,
        r0_m=device.rolling_radius_m,
        blind_rest_profiles=resting
        & floor_out_of_view(data.lines, data.valid, device.rolling_radius_m, cos_max),
        cos_max=cos_max,
        notes=notes,
    )


class NoStart(ValueError):
    """No candidate start at all (the caller names the capture)."""


_UPRIGHT_START_RAD = 0.05  # a start this close to the zenith-up pose is taken as theta(0) = 0


def _turns_offset(theta0: float) -> float:
    return 2 * np.pi * np.round(theta0 / (2 * np.pi))


def _score(theta: ThetaSeries, obs: BranchObservations, cap: float) -> float:
    if obs.t_s.size == 0:
        return 0.0
    return float(np.mean(obs.cost(theta.interpolate(obs.t_s), cap)))


def _start_tilt(lines: FloorLines, device: DeviceConfig) -> float:
    """|theta| at the start from the earliest floor lines (inf if the first five profiles see no
    floor): the smaller of the first profile's two halves that show one, since a rolling wheel
    turns ~0.06 rad per profile and the left half is recorded first."""
    c = lines.cos_theta(device.rolling_radius_m)[: min(lines.n_profiles, 5)]
    best = lines.best()[: c.shape[0]]
    for p in range(c.shape[0]):
        vals = [
            c[p, h, best[p, h]]
            for h in range(2)
            if best[p, h] >= 0 and np.isfinite(c[p, h, best[p, h]])
        ]
        if vals:
            return float(np.arccos(np.clip(max(vals), -1.0, 1.0)))
    return float("inf")


def rest_pairs_used(rest: np.ndarray, lines: FloorLines, device: DeviceConfig) -> np.ndarray:
    """Rests the start and the refinement hold: not within ~0.45 rad of a vertical (|cos| of
    the floor lines above 0.9). There the scan plane holds the normals of the floor, ceiling and
    side walls, every range changes only to second order in the turn, and a slowly rolling
    wheel looks at rest; the floor is flat in theta there too, so only the motion decides."""
    if rest.size == 0:
        return rest
    c = lines.cos_theta(device.rolling_radius_m)
    best = lines.best()
    nearest = np.take_along_axis(c, np.maximum(best, 0)[..., None], axis=2)[..., 0]
    near = (np.abs(np.where(best >= 0, nearest, 0.0)) > _VERTICAL_COS).any(axis=1)
    near_pair = near[1:] | near[:-1]
    out = rest & ~near_pair
    # the ends of a rest are its least certain part (a slow roll looks still where the scene
    # changes only to second order): the motion prior bridges them
    for a, b in true_runs(out):
        out[a : min(b, a + _REST_TRIM)] = False
        out[max(a, b - _REST_TRIM) : b] = False
    return out


_REST_TRIM = 8  # profile pairs dropped at each end of a rest


def lost_stretches(
    theta: ThetaSeries, start: Start, *, min_profiles: int = 5, margin: float = 0.5
) -> list[tuple[float, float]]:
    """[t0, t1] of the stretches where ``theta`` explains the floor lines clearly worse than the
    start's global solution (a refinement that lost its way there): per half profile, its cost
    exceeds the start's by ``margin`` of the cap, over at least ``min_profiles`` profiles."""
    obs = start.observations
    if start.branch is None or obs.t_s.size == 0:
        return []
    mine = obs.cost(theta.interpolate(obs.t_s), start.cap)
    ref = obs.cost(start.branch.interpolate(obs.t_s), start.cap)
    worse = mine > ref + margin * start.cap
    order = np.argsort(obs.t_s, kind="stable")
    t, bad = obs.t_s[order], worse[order]
    out: list[tuple[float, float]] = []
    for a, b in true_runs(bad):
        if b - a >= 2 * min_profiles:  # two halves per profile
            out.append((float(t[a]), float(t[b - 1])))
    return out
