"""The slope-heading stage: :func:`refine_slope_heading` solves theta and the slow states of a
capture jointly, in overlapping windows along the distance rolled, with outer iterations that
re-associate ceiling levels and point pairs, and reports every state's uncertainty and what each
source contributed; the result places the cloud and gives the TUM poses through the
:class:`~vilma_opt.reconstruct.Placement` protocol (see :mod:`vilma_opt.slope`)."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from ..config import DeviceConfig, RefineConfig, SlopeConfig
from ..errors import InputFileError
from ..model import ThetaSeries
from ..numerics import Loss, ProgressFn
from .associate import SweepGeometry, ceiling_levels, registration_pairs, vertical_pairs
from .kinematics import (
    ELEVATION,
    HEADING,
    LATERAL,
    PITCH,
    ROLL,
    SlopeHeadingModel,
    SlowStates,
    check_mount,
)
from .observe import SlopeData, SurfaceObservations, collect
from .problem import Context, Layout, Pairs, Priors, surfaces
from .result import SlopeHeadingResult
from .solvers import solve
from .uncertainty import uncertainty


def _surface_heights(obs: SurfaceObservations, model: SlopeHeadingModel) -> np.ndarray:
    th = model.theta.interpolate(obs.t_s)
    st = model.states.at(model.r0_m * th)
    p, r, e = st[:, PITCH], st[:, ROLL], st[:, ELEVATION]
    inner = model.r0_m * np.cos(p) + obs.a_m * np.cos(th + p) - obs.b_m * np.sin(th + p)
    return e - obs.xbar_m * np.sin(r) + np.cos(r) * inner


def _level_coordinates(
    obs: SurfaceObservations, model: SlopeHeadingModel, origin: tuple[float, float]
):
    """World (x, y) of each ceiling line's mean point, relative to ``origin``."""
    th = model.theta.interpolate(obs.t_s)
    s = model.r0_m * th
    st = model.states.at(s)
    tw = th + st[:, PITCH]
    return (
        st[:, LATERAL] + obs.xbar_m - origin[0],
        model.states.along_m(s) + obs.a_m * np.sin(tw) + obs.b_m * np.cos(tw) - origin[1],
    )


def _scale(obs: SurfaceObservations, flatness: float, noise: float) -> np.ndarray:
    excess = np.maximum(obs.spread_m - 2.0 * noise, 0.0)
    return np.sqrt(obs.sigma_m**2 + flatness**2 + excess**2)


def refine_slope_heading(
    capture_or_source,
    theta: ThetaSeries,
    device: DeviceConfig,
    config: SlopeConfig | None = None,
    *,
    refine_config: RefineConfig | None = None,
    start_upright: bool = False,
    data: SlopeData | None = None,
    progress: ProgressFn | None = None,
    collect_progress: ProgressFn | None = None,
) -> SlopeHeadingResult:
    """Solve theta and the slow states of a capture jointly (module docstring).

    ``theta``: the 1-DoF refinement's theta (at the profiles' zenith instants);
    ``start_upright``: whether it held theta(0) = 0 (:attr:`vilma_opt.run.ThetaRun.start_upright`).
    ``capture_or_source``: the capture (or a chunked source) the theta belongs to; it is read
    once more, chunk by chunk, unless ``data`` (from :func:`collect`) is given;
    ``collect_progress`` follows that pass, ``progress`` the solve.
    ``refine_config``: theta's priors (jerk, start anchor), as the 1-DoF refinement's.
    Raises :class:`~vilma_opt.errors.ConfigError` for a scan plane turned off the axle
    (:func:`~vilma_opt.slope.kinematics.check_mount`) before reading any beam.
    """
    from threadpoolctl import threadpool_limits

    check_mount(device)
    # BLAS on one thread: the solve's dense blocks are a few hundred wide, where threads only
    # contend (20x slower on a loaded 2-core machine)
    with threadpool_limits(limits=1, user_api="blas"):
        return _refine(
            capture_or_source,
            theta,
            device,
            config or SlopeConfig(),
            refine_config or RefineConfig(),
            start_upright,
            data,
            progress,
            collect_progress,
        )


def _refine(
    capture_or_source,
    theta,
    device,
    config,
    refine_config,
    start_upright,
    data,
    progress,
    collect_progress=None,
):
    start_upright = bool(start_upright)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    if data is None:
        data = collect(capture_or_source, theta, device, config, progress=collect_progress)
    seconds["collect"] = data.seconds if data.seconds else time.perf_counter() - t0
    sources = {s.value for s in config.sources}
    floor_obs = data.floor
    ceil_obs = (
        data.ceiling
        if "ceiling" in sources
        else data.ceiling.select(np.zeros(len(data.ceiling), bool))
    )
    if len(floor_obs) < 8:
        name = getattr(capture_or_source, "source", "<memory>")
        raise InputFileError(
            name,
            f"only {len(floor_obs)} profile halves show a floor; the slope-heading model needs it",
        )
    r0 = device.rolling_radius_m
    tau = theta.t_s
    s_all = r0 * theta.theta_rad
    step = config.knot_step_m
    # one knot grid for the whole capture; every window's grid is a slice of it
    full = SlowStates.zeros(
        float(s_all.min()) - 2.0, float(s_all.max()) + 2.0, step, float(s_all[0])
    )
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
            gauge = tuple(
                (
                    float(full.knots_m[k]),
                    *(float(v) for v in values[k, [HEADING, LATERAL, ELEVATION]]),
                )
                for k in ks
            )
        out = _solve_window(
            sub_theta,
            _in_time(floor_obs, t_lo, t_hi),
            _in_time(ceil_obs, t_lo, t_hi),
            sweeps,
            grid,
            device,
            config,
            refine_config,
            anchor=start_upright and sel[0] == 0,
            gauge=gauge,
            sources=sources,
            progress=progress if len(windows) == 1 else None,
            contributions=w == 0,
        )
        outs.append(out)
        keep_t = (
            (s_all[sel] >= core_lo) & (s_all[sel] < core_hi)
            if len(windows) > 1
            else np.ones(sel.size, bool)
        )
        th_out[sel[keep_t]] = out["model"].theta.theta_rad[keep_t]
        sig_th[sel[keep_t]] = out["sigma_theta"][keep_t]
        kk = np.arange(k0, k1)
        keep_k = (
            (full.knots_m[kk] >= core_lo) & (full.knots_m[kk] < core_hi)
            if len(windows) > 1
            else np.ones(kk.size, bool)
        )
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
        ThetaSeries(
            t_s=tau,
            theta_rad=th_out,
            sigma_rad=np.nan_to_num(sig_th, nan=float(np.nanmedian(sig_th))),
        ),
        full.with_values(values, sigma),
        r0,
        device.sensor_offset_m,
        math.radians(device.zenith_offset_deg),  # (the poses' orientation)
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
        model=model,
        levels_m=first["levels"],
        status=worst,
        iterations=max(o["iterations"] for o in outs),
        cost_by_source=cost,
        contributions=first["contributions"],
        information_share=first["shares"],
        counts=counts,
        seconds=seconds,
        outer_history=history,
        change_sigmas=first["change_sigmas"],
    )


def _in_time(obs: SurfaceObservations, t_lo: float, t_hi: float) -> SurfaceObservations:
    return obs.select((obs.t_s >= t_lo - 0.02) & (obs.t_s <= t_hi + 0.02))


def _plan_windows(
    s_all: np.ndarray, config: SlopeConfig
) -> list[tuple[float, float, float, float]]:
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
        out.append(
            (
                c_lo,
                c_hi,
                edges[k] - over if k else -np.inf,
                edges[k + 1] + over if k < n - 1 else np.inf,
            )
        )
    return out


def _solve_window(
    theta,
    floor_obs,
    ceil_obs,
    sweeps,
    grid,
    device,
    config,
    refine_config,
    *,
    anchor,
    gauge,
    sources,
    progress,
    contributions: bool = True,
) -> dict[str, Any]:
    """The outer iterations on one window of the capture (or the whole of a short one)."""
    r0 = device.rolling_radius_m
    tau = theta.t_s
    s_all = r0 * theta.theta_rad
    priors = Priors(
        jerk_sigma=refine_config.jerk_scale_rad_s3,
        jerk_loss=Loss(refine_config.jerk_loss.value)
        if refine_config.jerk_loss.value != "l1"
        else Loss.HUBER,
        jerk_delta=refine_config.jerk_huber_delta,
        anchor=(float(tau[0]), 0.0, refine_config.start_anchor_sigma_rad)
        if anchor and refine_config.start_anchor_sigma_rad > 0
        else None,
        curvature_sigma=(
            config.pitch_curvature_sigma,
            config.roll_curvature_sigma,
            config.heading_curvature_sigma,
        ),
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
            main = (
                tilts[int(np.argmax(np.bincount(assign[assign >= 0], minlength=len(tilts))))]
                if (assign >= 0).any()
                else tilts[0]
            )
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
        geometry = (
            SweepGeometry(sweeps, model)
            if stage >= 0 and sweeps and ("registration" in sources or "verticals" in sources)
            else None
        )
        if geometry is not None and "registration" in sources and len(sweeps) > 1:
            g = config.registration_gates_m[min(stage, len(config.registration_gates_m) - 1)]
            pair_sets.append(registration_pairs(sweeps, model, config, g, geometry=geometry))
        if geometry is not None and "verticals" in sources:
            pair_sets.append(vertical_pairs(sweeps, model, config, geometry=geometry))
        th_now = model.theta.theta_rad
        layout = Layout(tau.size, grid.n_knots, levels.size)
        ctx = Context(
            layout=layout,
            tau_s=tau,
            grid=model.states,
            r0_m=r0,
            floor=surfaces(floor_obs, tau, th_now, model.states, r0, floor_scale),
            ceiling=surfaces(ceil_obs, tau, th_now, model.states, r0, ceil_scale, assign),
            pairs=tuple(pair_sets),
            priors=priors,
            robust_delta=config.robust_delta,
            allow_backwards=refine_config.allow_backwards,
            theta0=th_now,
            level_origin=level_origin,
        )
        seconds["associate"] += time.perf_counter() - ta
        z0 = layout.join(th_now, model.states.values, np.r_[levels, tilts[:, 0], tilts[:, 1]])
        result = solve(
            ctx,
            z0,
            max_iterations=config.max_iterations,
            active=result.active if result is not None else None,
        )
        seconds["solve"] += result.seconds
        th_new, V, lev = layout.split(result.z)
        nl = levels.size
        levels, tilts = lev[:nl], np.column_stack([lev[nl : 2 * nl], lev[2 * nl :]])
        model = SlopeHeadingModel(
            ThetaSeries(t_s=tau, theta_rad=th_new),
            model.states.with_values(V),
            r0,
            device.sensor_offset_m,
            model.zenith_offset_rad,
        )
        history.append(
            {
                "status": result.status,
                "iterations": result.iterations,
                "cost": result.cost,
                "levels_m": [float(v) for v in levels],
                "level_tilts_mrad": [[round(1e3 * float(g), 3) for g in t] for t in tilts],
                "ceiling_assigned": int(np.count_nonzero(assign >= 0)),
                "pairs": {p.source: len(p) for p in pair_sets},
                "qp_steps": result.qp_steps,
            }
        )
        if progress:
            progress(outer + 1, config.outer_iterations + 1)  # the passes, then the uncertainty
    assert result is not None and ctx is not None
    tu = time.perf_counter()
    sigma_theta, sigma_slow, contributions, shares, changes = uncertainty(
        ctx, result.z, sources, with_sources=contributions
    )
    seconds["uncertainty"] = time.perf_counter() - tu
    if progress:
        progress(config.outer_iterations + 1, config.outer_iterations + 1)
    K = grid.n_knots
    return {
        "model": model,
        "sigma_theta": sigma_theta,
        "sigma_states": sigma_slow[: 5 * K].reshape(5, K).T,
        "levels": levels,
        "status": result.status,
        "iterations": result.iterations,
        "cost_by_source": result.cost_by_source,
        "contributions": contributions,
        "shares": shares,
        "seconds": seconds,
        "history": history,
        "change_sigmas": changes,
        "counts": {
            "ceiling_observations_used": int(np.count_nonzero(ctx.ceiling.level >= 0)),
            **{f"{p.source}_pairs": len(p) for p in ctx.pairs},
        },
    }
