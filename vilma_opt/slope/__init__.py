"""Beyond the paper: sloped floors and rolling-direction drift (issue 9, ``--model slope-heading``).

The paper's Sec. 4 names the two distortions its flat-floor, straight-line model leaves: a
sloped floor is reconstructed flat (pillars and walls lean), and the hand-kept rolling direction
drifts (0.5 m in 30 m in its car park). This package extends the 1-DoF trajectory (theta) by the
quantities that model ignores, as slow functions of the distance rolled s (knots every
``slope.knot_step_m``): the floor's pitch and roll, the heading, and the contact's lateral
drift and elevation (:mod:`.kinematics`). They are observable from the scan data alone:

* **floor** (:mod:`.observe`): the floor line near the wheel gives theta relative to the floor,
  as in the 1-DoF refinement, and, seen ahead of the wheel, where the floor has gone;
* **ceiling**: horizontal surfaces above that are flat in the world while the floor is not
  give theta + pitch, the roll (a ceiling line spans metres sideways) and the elevation;
* **verticals** (:mod:`.associate`): planar near-vertical faces (pillars, walls, doors) must
  stay vertical: pitch and roll;
* **registration**: the sweeps of successive turns see the same structures; point-to-plane
  pairs between them tie the relative poses: heading and lateral drift above all.

:func:`refine_slope_heading` solves them jointly with theta (:mod:`.problem`: robust
Gauss-Newton, banded Schur-preconditioned steps, an active set and CasADi ``piqp`` for the
monotone constraint), re-associating levels and pairs in a few outer iterations (the first with
floor and ceiling only, so that pairs are found in a nearly right world), and reports the
uncertainty of every state (Laplace approximation) and what each source contributed (how much
each state's uncertainty grows without it). Paths longer than ``slope.window_m`` are solved in
overlapping windows along s, each tied to the previous one's heading, drift and elevation over
their overlap, so memory and time grow linearly. :func:`reconstruct_slope_heading` and
:func:`trajectory_slope_heading` turn the result into a cloud (chunk by chunk) and TUM poses;
``--model slope-heading`` of ``vilma-opt refine`` runs all of it
(:func:`vilma_opt.run.refine_source`).

Assumptions (and where they break): the wheel does not slip; horizontal levels (a ceiling, beam
soffits) are level in the world (``slope.level_tilt_sigma_rad``; raise it on ramps, where the
ceiling follows the floor, and the vertical faces then set the pitch); faces taken as vertical
are vertical; the scene is static; the rolling direction is forward.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import DeviceConfig, RefineConfig, SlopeConfig
from ..errors import InputFileError
from ..model import Capture, Cloud, ThetaSeries, Trajectory
from ..reconstruct import place_beams
from ..refine.problem import Loss
from .associate import SweepGeometry, ceiling_levels, registration_pairs, vertical_pairs
from .kinematics import (
    ELEVATION,
    HEADING,
    LATERAL,
    PITCH,
    ROLL,
    STATE_NAMES,
    SlopeHeadingModel,
    SlowStates,
)
from .observe import SlopeData, SurfaceObservations, collect
from .problem import (
    Context,
    Evaluator,
    Layout,
    Pairs,
    Priors,
    SchurSolver,
    assemble,
    solve,
    surfaces,
)

__all__ = [
    "SlopeHeadingModel",
    "SlopeHeadingResult",
    "SlowStates",
    "collect",
    "reconstruct_slope_heading",
    "read_states_csv",
    "refine_slope_heading",
    "trajectory_slope_heading",
    "write_states_csv",
]

ProgressFn = Callable[[float, float], None]
_STATE_UNITS = {"pitch": "rad", "roll": "rad", "heading": "rad", "lateral": "m", "elevation": "m"}


@dataclass(frozen=True, eq=False)
class SlopeHeadingResult:
    """The slope-heading solve: theta (with sigma), the slow states (with sigma) and its facts.

    ``model`` places any return (:meth:`SlopeHeadingModel.points`); ``states`` holds pitch(s),
    roll(s), heading(s), lateral(s), elevation(s) on the knots ``states.knots_m`` with their
    one-sigma ``states.sigma``. ``contributions[source][state]`` is the factor by which the
    median sigma of that state (or of theta) grows when the source is left out (inf: the state is
    then unobserved but for the priors); ``information_share`` the source's share of the
    Gauss-Newton information on each state; ``change_sigmas`` the one-sigma of the heading's and
    the lateral drift's change over 10 m. The sigmas are Laplace approximations at the assumed
    residual scales (floor and ceiling flat to 2-3 mm, pairs scattering 1.5-3 cm): on the
    simulator's exactly flat surfaces they are 3-10x the errors actually made.
    """

    model: SlopeHeadingModel
    levels_m: np.ndarray  # heights of the horizontal levels (ceiling, soffits) at the path's middle
    status: str
    iterations: int
    cost_by_source: dict[str, float]
    contributions: dict[str, dict[str, float]]
    information_share: dict[str, dict[str, float]]
    counts: dict[str, Any]
    seconds: dict[str, float]
    outer_history: list[dict[str, Any]] = field(default_factory=list)
    change_sigmas: dict[str, float] = field(default_factory=dict)  # heading / lateral change over 10 m

    @property
    def theta(self) -> ThetaSeries:
        return self.model.theta

    @property
    def states(self) -> SlowStates:
        return self.model.states

    def state(self, name: str, s_m: np.ndarray | None = None) -> np.ndarray:
        """One state (``pitch``, ``roll``, ``heading``, ``lateral``, ``elevation``) at s (default: knots)."""
        j = STATE_NAMES.index(name)
        s = self.states.knots_m if s_m is None else np.asarray(s_m, float)
        return self.states.at(s)[:, j]

    def state_sigma(self, name: str, s_m: np.ndarray | None = None) -> np.ndarray:
        j = STATE_NAMES.index(name)
        sig = self.states.sigma
        if sig is None:
            return np.full(self.states.n_knots if s_m is None else np.size(s_m), np.nan)
        if s_m is None:
            return sig[:, j]
        return np.interp(s_m, self.states.knots_m, sig[:, j])

    def seen_range_m(self) -> tuple[float, float]:
        """The distance rolled covered by the capture."""
        s = self.model.r0_m * self.theta.theta_rad
        return float(s.min()), float(s.max())

    def report(self) -> dict[str, Any]:
        """JSON-ready facts: states along the path (summary), their uncertainty, the sources."""
        lo, hi = self.seen_range_m()
        knots = self.states.knots_m
        inside = (knots >= lo) & (knots <= hi)
        summary = {}
        for j, name in enumerate(STATE_NAMES):
            v = self.states.values[inside, j]
            sig = self.states.sigma[inside, j] if self.states.sigma is not None else np.full(v.size, np.nan)
            summary[name] = {
                "unit": _STATE_UNITS[name], "min": float(v.min()), "max": float(v.max()),
                "sigma_median": float(np.nanmedian(sig)), "sigma_max": float(np.nanmax(sig)),
            }
        sig_t = self.theta.sigma_rad if self.theta.sigma_rad is not None else np.full(len(self.theta), np.nan)
        return {
            "model": "slope-heading",
            "status": self.status,
            "iterations": self.iterations,
            "knot_step_m": self.states.step_m,
            "knots": self.states.n_knots,
            "distance_rolled_m": hi - lo,
            "states": summary,
            "theta_sigma_rad": {"median": float(np.nanmedian(sig_t)), "p95": float(np.nanpercentile(sig_t, 95))},
            "change_10m_sigma": self.change_sigmas,
            "ceiling_levels_m": [float(v) for v in self.levels_m],
            "ceiling_level_tilts_mrad": self.outer_history[-1].get("level_tilts_mrad", []) if self.outer_history else [],
            "cost_by_source": self.cost_by_source,
            "contributions_sigma_growth_without_source": self.contributions,
            "information_share": self.information_share,
            "counts": self.counts,
            "seconds": self.seconds,
            "outer_iterations": self.outer_history,
        }


def _surface_heights(obs: SurfaceObservations, model: SlopeHeadingModel) -> np.ndarray:
    th = model.theta.interpolate(obs.t_s)
    st = model.states.at(model.r0_m * th)
    p, r, e = st[:, PITCH], st[:, ROLL], st[:, ELEVATION]
    inner = model.r0_m * np.cos(p) + obs.a_m * np.cos(th + p) - obs.b_m * np.sin(th + p)
    return e - obs.xbar_m * np.sin(r) + np.cos(r) * inner


def _level_coordinates(obs: SurfaceObservations, model: SlopeHeadingModel, origin: tuple[float, float]):
    """World (x, y) of each ceiling line's mean point, relative to ``origin``."""
    th = model.theta.interpolate(obs.t_s)
    s = model.r0_m * th
    st = model.states.at(s)
    tw = th + st[:, PITCH]
    return (st[:, LATERAL] + obs.xbar_m - origin[0],
            model.states.along_m(s) + obs.a_m * np.sin(tw) + obs.b_m * np.cos(tw) - origin[1])


def _scale(obs: SurfaceObservations, flatness: float, noise: float) -> np.ndarray:
    excess = np.maximum(obs.spread_m - 2.0 * noise, 0.0)
    return np.sqrt(obs.sigma_m**2 + flatness**2 + excess**2)


def refine_slope_heading(
    capture_or_source,
    theta: ThetaSeries | Any,
    device: DeviceConfig,
    config: SlopeConfig | None = None,
    *,
    refine_config: RefineConfig | None = None,
    start_upright: bool | None = None,
    data: SlopeData | None = None,
    progress: ProgressFn | None = None,
) -> SlopeHeadingResult:
    """Solve theta and the slow states of a capture jointly (module docstring).

    ``theta``: the 1-DoF refinement's theta (a :class:`ThetaSeries` at the profiles' zenith
    instants, or a :class:`~vilma_opt.run.ThetaRun`, whose start check is then used).
    ``capture_or_source``: the capture (or a chunked source) the theta belongs to; it is read
    once more, chunk by chunk, unless ``data`` (from :func:`collect`) is given.
    ``refine_config``: theta's priors (jerk, start anchor), as the 1-DoF refinement's.
    """
    from threadpoolctl import threadpool_limits

    # BLAS on one thread: the solve's dense blocks are a few hundred wide, where threads only
    # contend (20x slower on a loaded 2-core machine)
    with threadpool_limits(limits=1, user_api="blas"):
        return _refine(capture_or_source, theta, device, config or SlopeConfig(), refine_config or RefineConfig(),
                       start_upright, data, progress)


def _refine(capture_or_source, theta, device, config, refine_config, start_upright, data, progress):
    if hasattr(theta, "refined") and hasattr(theta, "start_upright"):
        if start_upright is None:
            start_upright = bool(theta.start_upright)
        theta = theta.theta
    start_upright = bool(start_upright)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    if data is None:
        data = collect(capture_or_source, theta, device, config)
    seconds["collect"] = data.seconds if data.seconds else time.perf_counter() - t0
    sources = {s.value for s in config.sources}
    floor_obs = data.floor
    ceil_obs = data.ceiling if "ceiling" in sources else data.ceiling.select(np.zeros(len(data.ceiling), bool))
    if len(floor_obs) < 8:
        name = getattr(capture_or_source, "source", "<memory>")
        raise InputFileError(name, f"only {len(floor_obs)} profile halves show a floor; the slope-heading model needs it")
    r0 = device.rolling_radius_m
    tau = theta.t_s
    s_all = r0 * theta.theta_rad
    step = config.knot_step_m
    # one knot grid for the whole capture; every window's grid is a slice of it
    full = SlowStates.zeros(float(s_all.min()) - 2.0, float(s_all.max()) + 2.0, step, float(s_all[0]))
    windows = _plan_windows(s_all, config)
    values = np.zeros_like(full.values)
    sigma = np.full_like(full.values, np.nan)
    th_out = theta.theta_rad.copy()
    sig_th = np.full(tau.size, np.nan)
    outs = []
    for w, (core_lo, core_hi, lo, hi) in enumerate(windows):
        # profiles whose distance rolled lies in the window (a wheel at rest stays in one window)
        sel = np.flatnonzero((s_all >= lo) & (s_all <= hi))
        sel = np.arange(sel.min(), sel.max() + 1)
        t_lo, t_hi = tau[sel[0]], tau[sel[-1]]
        sub_theta = ThetaSeries(t_s=tau[sel], theta_rad=theta.theta_rad[sel])
        sweeps = [sw for sw in data.sweeps if t_lo <= float(np.median(sw.t_s)) <= t_hi]
        k0 = round((float(s_all[sel].min()) - 2.0 - step - full.s0_m) / step)
        k0 = max(k0, 0)
        k1 = min(full.n_knots, round((float(s_all[sel].max()) + 2.0 + step - full.s0_m) / step) + 2)
        grid = SlowStates(full.s0_m + k0 * step, step, np.zeros((k1 - k0, 5)), full.origin_s_m)
        gauge = ()
        if w > 0:  # tie heading, lateral, elevation to the previous window over the overlap
            ks = np.flatnonzero((full.knots_m >= lo) & (full.knots_m <= core_lo))
            gauge = tuple((float(full.knots_m[k]), *(float(v) for v in values[k, [HEADING, LATERAL, ELEVATION]]))
                          for k in ks)
        out = _solve_window(sub_theta, _in_time(floor_obs, t_lo, t_hi), _in_time(ceil_obs, t_lo, t_hi), sweeps,
                            grid, device, config, refine_config,
                            anchor=start_upright and sel[0] == 0, gauge=gauge, sources=sources,
                            progress=progress if len(windows) == 1 else None, contributions=w == 0)
        outs.append(out)
        keep_t = (s_all[sel] >= core_lo) & (s_all[sel] < core_hi) if len(windows) > 1 else np.ones(sel.size, bool)
        th_out[sel[keep_t]] = out["model"].theta.theta_rad[keep_t]
        sig_th[sel[keep_t]] = out["sigma_theta"][keep_t]
        kk = np.arange(k0, k1)
        keep_k = (full.knots_m[kk] >= core_lo) & (full.knots_m[kk] < core_hi) if len(windows) > 1 else np.ones(kk.size, bool)
        if w == 0:
            keep_k |= full.knots_m[kk] < core_hi  # the grid's margin before the start
        if w == len(windows) - 1:
            keep_k |= full.knots_m[kk] >= core_lo  # and after the end
        values[kk[keep_k]] = out["model"].states.values[keep_k]
        sigma[kk[keep_k]] = out["sigma_states"][keep_k]
        if progress and len(windows) > 1:
            progress(w + 1, len(windows))
    if not np.all(np.diff(th_out) >= -1e-9) and not refine_config.allow_backwards:
        th_out = np.maximum.accumulate(th_out)  # joins agree to micro-radians; keep them monotone
    first = outs[0]
    model = SlopeHeadingModel(
        ThetaSeries(t_s=tau, theta_rad=th_out, sigma_rad=np.nan_to_num(sig_th, nan=float(np.nanmedian(sig_th)))),
        full.with_values(values, sigma), r0, device.sensor_offset_m,
    )
    for key in ("associate", "solve", "uncertainty"):
        seconds[key] = float(sum(o["seconds"][key] for o in outs))
    counts = dict(data.counts)
    counts["windows"] = len(windows)
    for o in outs:
        for k, v in o["counts"].items():
            counts[k] = counts.get(k, 0) + v
    worst = next((o["status"] for o in outs if o["status"] != "converged"), "converged")
    history = [h | {"window": w} for w, o in enumerate(outs) for h in o["history"]]
    cost: dict[str, float] = {}
    for o in outs:
        for k, v in o["cost_by_source"].items():
            cost[k] = cost.get(k, 0.0) + v
    return SlopeHeadingResult(
        model=model, levels_m=first["levels"], status=worst, iterations=max(o["iterations"] for o in outs),
        cost_by_source=cost, contributions=first["contributions"], information_share=first["shares"],
        counts=counts, seconds=seconds, outer_history=history, change_sigmas=first["change_sigmas"],
    )


def _in_time(obs: SurfaceObservations, t_lo: float, t_hi: float) -> SurfaceObservations:
    return obs.select((obs.t_s >= t_lo - 0.02) & (obs.t_s <= t_hi + 0.02))


def _plan_windows(s_all: np.ndarray, config: SlopeConfig) -> list[tuple[float, float, float, float]]:
    """(core_lo, core_hi, lo, hi) along the distance rolled: cores of ``window_m`` tiling the path,
    each solved with ``window_overlap_m`` more on both sides; one window for a short path."""
    lo, hi = float(s_all.min()), float(s_all.max())
    size, over = config.window_m, config.window_overlap_m
    if hi - lo <= size + 2 * over:
        return [(-np.inf, np.inf, -np.inf, np.inf)]
    n = int(np.ceil((hi - lo) / size))
    edges = lo + (hi - lo) * np.arange(n + 1) / n
    out = []
    for k in range(n):
        c_lo = -np.inf if k == 0 else edges[k]
        c_hi = np.inf if k == n - 1 else edges[k + 1]
        out.append((c_lo, c_hi, edges[k] - over if k else -np.inf, edges[k + 1] + over if k < n - 1 else np.inf))
    return out


def _solve_window(theta, floor_obs, ceil_obs, sweeps, grid, device, config, refine_config, *, anchor, gauge,
                  sources, progress, contributions: bool = True) -> dict[str, Any]:
    """The outer iterations on one window of the capture (or the whole of a short one)."""
    r0 = device.rolling_radius_m
    tau = theta.t_s
    s_all = r0 * theta.theta_rad
    priors = Priors(
        jerk_sigma=refine_config.jerk_scale_rad_s3,
        jerk_loss=Loss(refine_config.jerk_loss.value) if refine_config.jerk_loss.value != "l1" else Loss.HUBER,
        jerk_delta=refine_config.jerk_huber_delta,
        anchor=(float(tau[0]), 0.0, refine_config.start_anchor_sigma_rad)
        if anchor and refine_config.start_anchor_sigma_rad > 0 else None,
        curvature_sigma=(config.pitch_curvature_sigma, config.roll_curvature_sigma, config.heading_curvature_sigma),
        absolute_sigma=config.absolute_sigma_rad,
        kinematic_sigma=config.kinematic_sigma_m,
        level_tilt_sigma=config.level_tilt_sigma_rad,
        gauge=gauge,
        gauge_sigma=1e-6 if not gauge else 2e-4,
    )
    level_origin = (0.0, float(np.mean(s_all)))
    floor_scale = _scale(floor_obs, config.floor_flatness_m, config.range_noise_m)
    ceil_scale = _scale(ceil_obs, config.ceiling_flatness_m, config.range_noise_m)
    model = SlopeHeadingModel.of(theta, grid, device)
    levels = np.zeros(0)
    tilts = np.zeros((0, 2))
    assign = np.zeros(0, np.int64)
    history: list[dict[str, Any]] = []
    seconds = {"associate": 0.0, "solve": 0.0}
    result = None
    ctx = None
    for outer in range(config.outer_iterations):
        ta = time.perf_counter()
        heights = _surface_heights(ceil_obs, model) if len(ceil_obs) else np.zeros(0)
        gate = config.level_gate_m * (1.5 if outer == 0 else 1.0)  # the flat start is a few cm off
        if tilts.size and len(ceil_obs):  # levels are found with the ceiling's tilt taken out
            xp, yp = _level_coordinates(ceil_obs, model, level_origin)
            main = tilts[int(np.argmax(np.bincount(assign[assign >= 0], minlength=len(tilts))))] if (assign >= 0).any() else tilts[0]
            heights = heights - main[0] * xp - main[1] * yp
        old_levels, old_tilts = levels, tilts
        levels, assign = ceiling_levels(heights, config, gate_m=gate)
        if old_levels.size and levels.size:  # each level keeps the tilt of the nearest old one
            tilts = old_tilts[np.argmin(np.abs(levels[:, None] - old_levels[None, :]), axis=1)]
        else:
            tilts = np.zeros((levels.size, 2))
        pair_sets: list[Pairs] = []
        # The first solve sees floor and ceiling only: they fix theta, pitch, roll and elevation
        # from the flat start, so that pairs are associated in a nearly right world (pairs found
        # in the flat-floor cloud hold its distortion and would keep it).
        stage = outer - 1 if config.outer_iterations > 1 else 0
        geometry = SweepGeometry(sweeps, model) if stage >= 0 and sweeps and (
            "registration" in sources or "verticals" in sources) else None
        if geometry is not None and "registration" in sources and len(sweeps) > 1:
            g = config.registration_gates_m[min(stage, len(config.registration_gates_m) - 1)]
            pair_sets.append(registration_pairs(sweeps, model, config, g, geometry=geometry))
        if geometry is not None and "verticals" in sources:
            pair_sets.append(vertical_pairs(sweeps, model, config, geometry=geometry))
        th_now = model.theta.theta_rad
        layout = Layout(tau.size, grid.n_knots, levels.size)
        ctx = Context(
            layout=layout, tau_s=tau, grid=model.states, r0_m=r0,
            floor=surfaces(floor_obs, tau, th_now, model.states, r0, floor_scale),
            ceiling=surfaces(ceil_obs, tau, th_now, model.states, r0, ceil_scale, assign),
            pairs=tuple(pair_sets), priors=priors, robust_delta=config.robust_delta,
            allow_backwards=refine_config.allow_backwards, theta0=th_now, level_origin=level_origin,
        )
        seconds["associate"] += time.perf_counter() - ta
        z0 = layout.join(th_now, model.states.values, np.r_[levels, tilts[:, 0], tilts[:, 1]])
        result = solve(ctx, z0, max_iterations=config.max_iterations,
                       active=result.active if result is not None else None)
        seconds["solve"] += result.seconds
        th_new, V, lev = layout.split(result.z)
        nl = levels.size
        levels, tilts = lev[:nl], np.column_stack([lev[nl:2 * nl], lev[2 * nl:]])
        model = SlopeHeadingModel(ThetaSeries(t_s=tau, theta_rad=th_new), model.states.with_values(V), r0,
                                  device.sensor_offset_m)
        history.append({
            "status": result.status, "iterations": result.iterations, "cost": result.cost,
            "levels_m": [float(v) for v in levels], "level_tilts_mrad": [[round(1e3 * float(g), 3) for g in t] for t in tilts],
            "ceiling_assigned": int(np.count_nonzero(assign >= 0)),
            "pairs": {p.source: len(p) for p in pair_sets}, "qp_steps": result.qp_steps,
        })
        if progress:
            progress(outer + 1, config.outer_iterations)
    assert result is not None and ctx is not None
    tu = time.perf_counter()
    sigma_theta, sigma_slow, contributions, shares, changes = _uncertainty(
        ctx, result.z, sources, with_sources=contributions)
    seconds["uncertainty"] = time.perf_counter() - tu
    K = grid.n_knots
    return {
        "model": model, "sigma_theta": sigma_theta, "sigma_states": sigma_slow[: 5 * K].reshape(5, K).T,
        "levels": levels, "status": result.status, "iterations": result.iterations,
        "cost_by_source": result.cost_by_source, "contributions": contributions, "shares": shares,
        "seconds": seconds, "history": history, "change_sigmas": changes,
        "counts": {"ceiling_observations_used": int(np.count_nonzero(ctx.ceiling.level >= 0)),
                   **{f"{p.source}_pairs": len(p) for p in ctx.pairs}},
    }


def _uncertainty(ctx: Context, z: np.ndarray, sources: set[str], *, with_sources: bool = True):
    """Laplace sigmas (scaled by the fit's chi^2 per degree of freedom when above 1), and for
    each source the growth of every state's median sigma without it."""
    L = ctx.layout
    ev = Evaluator(ctx)
    terms = ev.terms(z, jacobian=True)
    schur = SchurSolver(L)
    _, _, _, H = assemble(terms, L.size, newton=False, majoriser=True)
    fac = schur.factor(H)
    sig_t, sig_s, cov = schur.marginal_sigma(fac, covariance=True)
    m = sum(t.u.size for t in terms)
    from ..refine.problem import irls_weight

    chi2 = sum(float(np.sum(irls_weight(t.loss, t.u, t.delta) * t.u**2)) for t in terms) / max(m - L.size, 1)
    f = np.sqrt(max(chi2, 1.0))
    sig_t, sig_s = sig_t * f, sig_s * f
    K = L.n_knots
    changes = _change_sigmas(cov * f * f, K, ctx.grid.step_m)

    def med(sig_slow: np.ndarray) -> dict[str, float]:
        s = sig_slow[: 5 * K].reshape(5, K).T
        return {name: float(np.median(s[1:-1, j])) for j, name in enumerate(STATE_NAMES)}

    base = med(sig_s)
    base["theta"] = float(np.median(sig_t))
    contributions: dict[str, dict[str, float]] = {}
    shares: dict[str, dict[str, float]] = {}
    info = {}
    for src in ("floor", "ceiling", "verticals", "registration", "prior") if with_sources else ():
        sel = [t for t in terms if t.source == src]
        if not sel:
            continue
        Hs, _, _ = assemble(sel, L.size, newton=False)
        d = Hs.diagonal()[L.n_theta: L.n_theta + 5 * K].reshape(5, K)
        info[src] = {name: float(d[j].sum()) for j, name in enumerate(STATE_NAMES)}
        info[src]["theta"] = float(Hs.diagonal()[: L.n_theta].sum())
        if src == "prior" or src not in sources | {"floor"}:
            continue
        _, _, _, Hx = assemble(terms, L.size, newton=False, exclude=src, majoriser=True)
        try:
            tx, sx = schur.marginal_sigma(schur.factor(Hx))
            without = med(sx * f)
            without["theta"] = float(np.median(tx * f))
            contributions[src] = {k: (without[k] / base[k] if base[k] > 0 else float("nan")) for k in base}
        except (np.linalg.LinAlgError, ValueError):
            contributions[src] = {k: float("inf") for k in base}
    for name in (*STATE_NAMES, "theta"):
        total = sum(v[name] for v in info.values())
        for src, v in info.items():
            shares.setdefault(src, {})[name] = v[name] / total if total > 0 else 0.0
    return sig_t, sig_s, contributions, shares, changes


def _change_sigmas(cov: np.ndarray, K: int, step: float, length_m: float = 10.0) -> dict[str, float]:
    """Median one-sigma of the heading's and the lateral drift's change over ``length_m`` (what
    the paper's 'per 10 m' measures), from the slow states' covariance."""
    lag = round(length_m / step)
    if K <= lag + 2:
        return {}
    out = {}
    for name, j in (("heading_change_10m_rad", HEADING), ("lateral_change_10m_m", LATERAL)):
        i = j * K + np.arange(1, K - lag - 1)
        var = cov[i, i] + cov[i + lag, i + lag] - 2 * cov[i, i + lag]
        out[name] = float(np.median(np.sqrt(np.maximum(var, 0.0))))
    return out


def reconstruct_slope_heading(
    chunk: Capture, result: SlopeHeadingResult | SlopeHeadingModel, device: DeviceConfig | None = None,
    *, first_profile: int = 0,
) -> Cloud:
    """Every valid beam of ``chunk`` in the world frame under the slope-heading model, per point
    (each beam at its own time), as :func:`vilma_opt.reconstruct.reconstruct_chunk` for the
    1-DoF model: ``chunk`` may be one chunk of a longer capture whose first profile has index
    ``first_profile``. ``device`` is accepted for symmetry; the model carries R0 and R0 - R1."""
    return place_beams(chunk, _placer(result), first_profile=first_profile)


def reconstruct(capture: Capture, result: SlopeHeadingResult | SlopeHeadingModel, *, chunk_profiles: int = 2048) -> Cloud:
    """:func:`reconstruct_slope_heading` over a whole in-memory capture, chunk by chunk."""
    return place_beams(capture, _placer(result), chunk_profiles=chunk_profiles)


def _placer(result: SlopeHeadingResult | SlopeHeadingModel):
    model = result.model if isinstance(result, SlopeHeadingResult) else result
    return lambda x, z, t, rows: model.points(x, z, t)


def trajectory_slope_heading(result: SlopeHeadingResult | SlopeHeadingModel, t_s: np.ndarray | None = None) -> Trajectory:
    """The sensor's poses T_world_sensor (TUM) at theta's instants (or ``t_s``)."""
    model = result.model if isinstance(result, SlopeHeadingResult) else result
    return model.trajectory(t_s)


def write_states_csv(path, result: SlopeHeadingResult) -> None:
    """The slow states at the knots: ``s,pitch,roll,heading,lateral,elevation`` and their sigmas
    (metres along the distance rolled, radians, metres), one row per knot."""
    from pathlib import Path

    st = result.states
    sig = st.sigma if st.sigma is not None else np.full_like(st.values, np.nan)
    names = ",".join([*STATE_NAMES, *(f"sigma_{n}" for n in STATE_NAMES)])
    np.savetxt(Path(path), np.column_stack([st.knots_m, st.values, sig]), fmt="%.9g", delimiter=",",
               header="s," + names, comments="")


def read_states_csv(path, theta: ThetaSeries, device: DeviceConfig) -> SlopeHeadingModel:
    """The model written by ``vilma-opt refine --model slope-heading``: its ``slope_states.csv``
    (:func:`write_states_csv`) and its theta (``theta.csv``, the floor-relative theta the states
    belong to). Raises :class:`InputFileError` naming the file for a missing column, a knot grid
    that is not uniform, non-finite values or a theta the states do not cover."""
    from pathlib import Path

    path = Path(path)
    try:
        with path.open(encoding="utf-8") as f:
            header = f.readline().strip().split(",")
            rows = np.loadtxt(f, delimiter=",", ndmin=2)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise InputFileError(path, f"not a slope_states.csv ({e})") from None
    need = ["s", *STATE_NAMES]
    missing = [c for c in need if c not in header]
    if missing:
        raise InputFileError(path, f"missing column(s) {', '.join(missing)}; expected s,{','.join(STATE_NAMES)},...")
    if rows.shape[1] != len(header):
        raise InputFileError(path, f"rows have {rows.shape[1]} values but the header names {len(header)} columns")
    if rows.shape[0] < 3:
        raise InputFileError(path, f"only {rows.shape[0]} knot(s); the states need at least 3")
    col = {c: rows[:, header.index(c)] for c in header}
    values = np.column_stack([col[c] for c in STATE_NAMES])
    knots = col["s"]
    if not np.all(np.isfinite(values)) or not np.all(np.isfinite(knots)):
        raise InputFileError(path, "non-finite knot or state values")
    step = float(np.median(np.diff(knots)))
    if step <= 0 or np.max(np.abs(np.diff(knots) - step)) > 1e-6 * max(1.0, step):
        raise InputFileError(path, "the knots (column s) are not a uniform, increasing grid")
    sig_cols = [f"sigma_{c}" for c in STATE_NAMES]
    sigma = np.column_stack([col[c] for c in sig_cols]) if all(c in col for c in sig_cols) else None
    s_theta = device.rolling_radius_m * theta.theta_rad
    if s_theta.min() < knots[0] - step or s_theta.max() > knots[-1] + step:
        raise InputFileError(
            path, f"the states cover s = {knots[0]:.2f} .. {knots[-1]:.2f} m but theta rolls "
                  f"{s_theta.min():.2f} .. {s_theta.max():.2f} m: not the states of this theta")
    states = SlowStates(float(knots[0]), step, values, float(s_theta[0]), sigma)
    return SlopeHeadingModel.of(theta, states, device)
