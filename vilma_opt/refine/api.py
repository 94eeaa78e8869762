"""The refinement stage: the outer passes of floor observation and windowed solve, the
uncertainty of the result and where it is weak (see :mod:`vilma_opt.refine`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import DataLoss, DeviceConfig, JerkLoss, RefineConfig, RefineSolver
from ..errors import InputFileError
from ..model import Capture, MemorySource, ThetaSeries, iter_chunks
from ..numerics import (
    Loss,
    ProgressFn,
    banded_inverse_diagonal,
    banded_normal_matrix,
    interpolation_weights,
    irls_weight,
    rho,
    true_runs,
)
from .events import speed_events
from .observe import (
    CandidateStore,
    FloorObservations,
    ObserveOptions,
    beam_steps,
    floor_candidates,
    observe_all,
)
from .problem import Problem
from .solvers import Solution, SolverOptions, solve_gauss_newton, solve_reference


@dataclass(frozen=True, eq=False)
class RefineResult:
    theta: ThetaSeries  # at the profile instants, with sigma_rad
    solution: Solution  # of the last outer iteration (windows merged)
    observations: FloorObservations
    data_weight: np.ndarray  # robust weight of each observation at the solution (1 = trusted)
    push_t_s: np.ndarray  # where a push begins (vilma_opt.refine.events.speed_events)
    seconds: dict[str, float]
    windows: int
    outer_history: list[dict[str, Any]] = field(default_factory=list)
    backwards_s: list[tuple[float, float]] = field(default_factory=list)  # see backwards_intervals
    brake_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # where a brake begins
    floor_misfit: float = float("nan")  # how well the flat-floor model fits: see floor_misfit()

    def report(self, weak_sigma_rad: float = 0.02) -> dict[str, Any]:
        """JSON-ready facts about the solve and where the result is weak (theta sigma above
        ``weak_sigma_rad``, no floor in view, floor data down-weighted)."""
        t = self.theta.t_s
        n = t.size
        seen = np.zeros(n, bool)
        seen[np.unique(self.observations.profile)] = True
        sigma = self.theta.sigma_rad if self.theta.sigma_rad is not None else np.full(n, np.nan)
        down = self.data_weight < 0.5
        return {
            "solver": self.solution.solver,
            "status": self.solution.status,
            "iterations": self.solution.iterations,
            "windows": self.windows,
            "cost": self.solution.cost,
            "cost_terms": {"data": self.solution.cost_data, "jerk": self.solution.cost_jerk},
            "floor_misfit": self.floor_misfit,
            "profiles": n,
            "observations": len(self.observations),
            "profiles_without_floor": int(n - seen.sum()),
            "no_floor_intervals_s": _intervals(t, ~seen, min_len=3),
            "pushes": int(self.push_t_s.size),
            "push_times_s": [round(float(x), 3) for x in self.push_t_s[:200]],
            "brakes": int(self.brake_t_s.size),
            "brake_times_s": [round(float(x), 3) for x in self.brake_t_s[:200]],
            "downweighted_observations": int(down.sum()),
            "downweighted_times_s": [round(float(x), 4) for x in self.observations.t_s[down][:200]],
            "weak_sigma_rad": weak_sigma_rad,
            "weak_profiles": int(np.count_nonzero(sigma > weak_sigma_rad)),
            "weak_intervals_s": _intervals(t, sigma > weak_sigma_rad, min_len=1),
            "theta_sigma_rad": {
                "median": float(np.nanmedian(sigma)),
                "p95": float(np.nanpercentile(sigma, 95)),
                "max": float(np.nanmax(sigma)),
            },
            "turns": float((self.theta.theta_rad[-1] - self.theta.theta_rad[0]) / (2 * np.pi)),
            "seconds": self.seconds,
            "outer_iterations": self.outer_history,
        }


def _intervals(t: np.ndarray, mask: np.ndarray, *, min_len: int) -> list[list[float]]:
    """[first, last] instant of every run of at least ``min_len`` True values (at most 500)."""
    runs = [(a, b) for a, b in true_runs(mask) if b - a >= min_len]
    return [[round(float(t[a]), 4), round(float(t[b - 1]), 4)] for a, b in runs[:500]]


def observe_options(config: RefineConfig, *, refined: bool = False) -> ObserveOptions:
    """Floor extraction settings; once theta is refined the height gate tightens to
    ``floor_gate_refined_m`` (an object a few centimetres tall is no longer taken for floor)."""
    return ObserveOptions(
        gate_m=config.floor_gate_refined_m if refined else config.floor_gate_m,
        max_floor_range_m=config.max_floor_range_m,
        min_points=config.min_floor_points,
        range_noise_m=config.range_noise_m,
    )


def build_problem(
    tau_s: np.ndarray,
    obs: FloorObservations,
    device: DeviceConfig,
    config: RefineConfig,
    *,
    start_anchor: tuple[float, float, float] | None = None,
    rests: Rests | None = None,
    blind: Blind | None = None,
) -> Problem:
    """The stated problem for one set of observations (scales from the observations' own
    scatter, the range noise and the floor's flatness).

    ``rests``: profile pairs held still (their mask covers ``tau_s``'s pairs); ``blind``:
    instants with no floor in view (rows after the floor observations)."""
    # A half whose points scatter well beyond the range noise is not one flat floor line (a
    # car bonnet, a drain, a cable): its scatter then counts in full, not divided by sqrt(n).
    excess = np.maximum(obs.spread_m - 2.0 * config.range_noise_m, 0.0)
    scale = np.sqrt(obs.sigma_m**2 + config.floor_flatness_m**2 + excess**2)
    t, a, b = obs.t_s, obs.a_m, obs.b_m
    flag = None
    if blind is not None and blind.t_s.size:
        t = np.concatenate([t, blind.t_s])
        a = np.concatenate([a, np.full(blind.t_s.size, blind.cos_max)])
        b = np.concatenate([b, np.zeros(blind.t_s.size)])
        scale = np.concatenate([scale, np.full(blind.t_s.size, blind.sigma)])
        flag = np.r_[np.zeros(len(obs), bool), np.ones(blind.t_s.size, bool)]
    return Problem(
        tau_s=tau_s,
        obs_t_s=t,
        obs_a_m=a,
        obs_b_m=b,
        obs_scale_m=scale,
        obs_blind=flag,
        r0_m=device.rolling_radius_m,
        sigma_jerk=config.jerk_scale_rad_s3,
        data_loss=Loss(config.data_loss.value),
        data_delta=config.data_robust_delta,
        jerk_loss=Loss(config.jerk_loss.value),
        jerk_delta=config.jerk_huber_delta,
        allow_backwards=config.allow_backwards,
        start_anchor=start_anchor,
        rest_pairs=None if rests is None or not rests.pairs.any() else np.flatnonzero(rests.pairs),
        rest_sigma=1.0 if rests is None else rests.sigma_rad,
    )


@dataclass(frozen=True, eq=False)
class Blind:
    """Instants at which the scanner sees no floor line within range although the profile holds
    returns (:mod:`vilma_opt.start`): the scan plane is then near parallel to the floor,
    |cos theta| <= ``cos_max`` (within ``sigma``, a robust data term)."""

    t_s: np.ndarray
    cos_max: float
    sigma: float = 0.01

    def window(self, t_lo: float, t_hi: float) -> Blind:
        keep = (self.t_s >= t_lo) & (self.t_s <= t_hi)
        return Blind(self.t_s[keep], self.cos_max, self.sigma)


@dataclass(frozen=True, eq=False)
class Rests:
    """Rests seen in the data (:mod:`vilma_opt.start.rest`): ``pairs[k]`` holds theta_k+1 =
    theta_k within ``sigma_rad``."""

    pairs: np.ndarray  # (P - 1,) bool
    sigma_rad: float = 1e-4

    def window(self, lo: int, hi: int) -> Rests:
        return Rests(self.pairs[lo : max(lo, hi - 1)], self.sigma_rad)


def refine_theta(
    capture: Capture,
    initial: ThetaSeries,
    device: DeviceConfig,
    config: RefineConfig | None = None,
    *,
    start_upright: bool = False,
    progress: ProgressFn | None = None,
) -> RefineResult:
    """Refine ``initial`` (one theta per profile, at the profiles' zenith instants).

    ``start_upright``: the capture starts with the zenith up (the paper's theta(0) = 0); theta at
    the start of the first profile is then held to 0 within ``config.start_anchor_sigma_rad``.
    """
    config = config or RefineConfig()
    t0 = time.perf_counter()
    store = collect_candidates(capture, config, device=device)
    return refine_from_candidates(
        store,
        initial,
        device,
        config,
        source=capture.source,
        start_t_s=float(capture.profile_t_s[0]),
        start_upright=start_upright,
        progress=progress,
        observe_s=time.perf_counter() - t0,
    )


def collect_candidates(
    capture: Capture,
    config: RefineConfig,
    *,
    device: DeviceConfig | None = None,
    chunk_profiles: int = 2048,
) -> CandidateStore:
    """The floor candidates of an in-memory capture, chunk by chunk (as the streaming pipeline
    collects them)."""
    options = observe_options(config)
    steps = beam_steps(capture)
    store = CandidateStore()
    for a, chunk in iter_chunks(MemorySource(capture), chunk_profiles, device=device):
        store.add(floor_candidates(chunk, options, steps=steps, first_profile=a))
    return store


def refine_from_candidates(
    store: CandidateStore,
    initial: ThetaSeries,
    device: DeviceConfig,
    config: RefineConfig | None = None,
    *,
    source: str = "<memory>",
    start_t_s: float | None = None,
    start_upright: bool = False,
    progress: ProgressFn | None = None,
    observe_s: float = 0.0,
    rests: Rests | None = None,
    blind: Blind | None = None,
    check_backwards: bool = True,
    supplement: Callable[[ThetaSeries, FloorObservations], FloorObservations] | None = None,
) -> RefineResult:
    """:func:`refine_theta` from a capture's floor candidates (see :class:`CandidateStore`):
    the beams are not needed again, so a capture of any length refines in bounded memory.

    ``start_t_s``: the first profile's start (the instant the upright anchor holds); ``rests``:
    profile pairs held still and ``blind``: instants with no floor in view (both from the data,
    :mod:`vilma_opt.start`). ``check_backwards``: a
    wheel that rolls backwards (:func:`backwards_intervals`) is an error; False leaves the
    intervals in the result for the caller to judge (the pipeline asks the start first).
    ``supplement(guess, observations)``: more floor observations for each outer pass, where the
    candidates gave none (the start's floor lines reach farther than ``max_floor_range_m``: the
    scanner turning parallel to the floor, at rest there).
    """
    config = config or RefineConfig()
    tau = initial.t_s
    anchor = None
    if start_upright and config.start_anchor_sigma_rad > 0:
        anchor = (
            float(tau[0] if start_t_s is None else start_t_s),
            0.0,
            config.start_anchor_sigma_rad,
        )
    if tau.size < 8:
        raise InputFileError(source, f"{tau.size} profiles; refine needs at least 8")
    seconds = {"observe": observe_s, "solve": 0.0, "uncertainty": 0.0}
    guess = initial
    history: list[dict[str, Any]] = []
    total_steps = config.outer_iterations + 2  # the passes, then the uncertainty
    solution = None
    for outer in range(config.outer_iterations + 1):
        # Pass 0 is a continuation step: a stiff, quadratic jerk prior and a convex (Huber) data
        # loss first find the smooth motion through the data from the paper's rough guess, so
        # that where the floor cannot tell theta from its mirror image (at rest near a
        # vertical) the robust solve starts on the physical side, and a redescending loss
        # (Cauchy) does not discard good data that a bad guess makes look wrong.
        pass_config = (
            config
            if outer
            else config.model_copy(
                update={
                    "jerk_scale_rad_s3": config.jerk_scale_rad_s3 * 0.1,
                    "jerk_loss": JerkLoss.QUADRATIC,
                    "data_loss": DataLoss.HUBER
                    if config.data_loss is not DataLoss.QUADRATIC
                    else DataLoss.QUADRATIC,
                }
            )
        )
        t0 = time.perf_counter()
        obs = observe_all(store, guess, device, observe_options(config, refined=outer >= 2))
        if supplement is not None:
            obs = _with(obs, supplement(guess, obs))
        seconds["observe"] += time.perf_counter() - t0
        if len(obs) < 4:
            raise InputFileError(
                source,
                f"only {len(obs)} profile halves show a floor; refine needs the floor in view "
                "(check the device geometry, or refine.floor_gate_m / max_floor_range_m)",
            )
        t0 = time.perf_counter()
        solution = _solve_windowed(tau, obs, guess, device, pass_config, anchor, rests, blind)
        seconds["solve"] += time.perf_counter() - t0
        history.append(
            {
                "observations": len(obs),
                "status": solution.status,
                "iterations": solution.iterations,
                "cost": solution.cost,
            }
        )
        guess = ThetaSeries(t_s=tau, theta_rad=solution.theta_rad)
        if progress:
            progress(outer + 1, total_steps)
    assert solution is not None
    turns = (solution.theta_rad[-1] - solution.theta_rad[0]) / (2 * np.pi)
    if turns < config.min_turns:
        raise InputFileError(
            source,
            f"the wheel turns only {turns:.2f} times in this capture; refine needs at least "
            f"{config.min_turns:g} (refine.min_turns)",
        )
    problem = build_problem(
        tau, obs, device, config, start_anchor=anchor, rests=rests, blind=blind
    )
    t0 = time.perf_counter()
    sigma, weights = _uncertainty(problem, solution.theta_rad)
    weights = weights[: len(obs)]
    events = speed_events(tau, solution.theta_rad)
    misfit = floor_misfit(problem, solution.theta_rad)
    seconds["uncertainty"] = time.perf_counter() - t0
    if progress:
        progress(total_steps, total_steps)
    backwards = backwards_intervals(problem, solution.theta_rad, config)
    if backwards and check_backwards:
        raise backwards_error(source, backwards[0])
    return RefineResult(
        theta=ThetaSeries(t_s=tau, theta_rad=solution.theta_rad, sigma_rad=sigma),
        solution=solution,
        observations=obs,
        data_weight=weights,
        push_t_s=events.push_t_s,
        seconds=seconds,
        windows=_window_count(tau.size, config),
        outer_history=history,
        backwards_s=backwards,
        brake_t_s=events.brake_t_s,
        floor_misfit=misfit,
    )


def floor_misfit(problem: Problem, theta: np.ndarray) -> float:
    """How far the floor observations depart from the flat-floor model at ``theta``: the mean
    of 2 rho(r_m / s_m) over them (the blind rows, the start anchor and the rests left out),
    about the mean squared residual in units of its expected scatter s_m, with a single wild
    observation (a car, a kerb) capped by the robust loss.

    A floor that is not a plane near the wheel (drains, changes of slope) leaves a systematic
    residual the model cannot absorb, which raises it several times over that of a flat floor;
    a planar slope does not (the wheel and the floor it sees tilt together: theta relative to
    the floor still fits). ``refine.floor_misfit_max`` is where the two are told apart."""
    W, D3 = problem.interp_matrix(), problem.jerk_matrix()
    r, _ = problem.residuals(theta, W, D3)
    if problem.obs_blind is not None:
        r = r[~problem.obs_blind]
    if r.size == 0:
        return float("nan")
    return float(np.mean(2.0 * rho(problem.data_loss, r, problem.data_delta)))


def _with(obs: FloorObservations, extra: FloorObservations) -> FloorObservations:
    """Both sets of observations, in time order."""
    if len(extra) == 0:
        return obs
    both = FloorObservations.concatenate([obs, extra])
    return both.select(np.argsort(both.t_s, kind="stable"))


def _window_count(n: int, config: RefineConfig) -> int:
    return max(1, int(np.ceil(n / config.window_profiles)))


def _solve_one(problem: Problem, theta0: np.ndarray, config: RefineConfig) -> Solution:
    if config.solver is RefineSolver.IPOPT or problem.jerk_loss is Loss.L1:
        return solve_reference(problem, theta0)
    return solve_gauss_newton(problem, theta0, SolverOptions(max_iterations=config.max_iterations))


def _solve_windowed(
    tau: np.ndarray,
    obs: FloorObservations,
    guess: ThetaSeries,
    device: DeviceConfig,
    config: RefineConfig,
    anchor: tuple[float, float, float] | None,
    rests: Rests | None = None,
    blind: Blind | None = None,
) -> Solution:
    """Solve in windows of ``window_profiles`` with ``window_overlap_profiles`` on each side.

    Each window keeps only its central part. The problem is banded and its data are local, so
    the influence of a window's free ends decays within the overlap; tests check that the
    joined solution equals the one-window solution.
    """
    n = tau.size
    size, over = config.window_profiles, config.window_overlap_profiles
    if n <= size + over:
        problem = build_problem(
            tau, obs, device, config, start_anchor=anchor, rests=rests, blind=blind
        )
        return _solve_one(problem, guess.theta_rad, config)
    theta = guess.theta_rad.copy()
    parts: list[Solution] = []
    for start in range(0, n, size):
        stop = min(n, start + size)
        lo, hi = max(0, start - over), min(n, stop + over)
        # observations of the first and last profiles lie outside [tau_0, tau_n-1]: keep them
        t_lo = tau[lo] if lo > 0 else -np.inf
        t_hi = tau[hi - 1] if hi < n else np.inf
        sel = (obs.t_s >= t_lo) & (obs.t_s <= t_hi)
        sub_obs = obs.select(sel)
        sub = build_problem(
            tau[lo:hi],
            sub_obs,
            device,
            config,
            start_anchor=anchor if lo == 0 else None,
            rests=None if rests is None else rests.window(lo, hi),
            blind=None if blind is None else blind.window(t_lo, t_hi),
        )
        sol = _solve_one(sub, theta[lo:hi], config)
        theta[start:stop] = sol.theta_rad[start - lo : stop - lo]
        parts.append(sol)
    if not config.allow_backwards:
        theta = np.maximum.accumulate(theta)  # joins are exact to rounding; keep them monotone
    full = build_problem(
        tau,
        obs,
        device,
        config,
        start_anchor=anchor,
        rests=rests,
        blind=blind,
    )
    W, D3 = full.interp_matrix(), full.jerk_matrix()
    d, j = full.cost_terms(theta, W, D3)
    worst = next((p.status for p in parts if p.status != "converged"), "converged")
    return Solution(
        theta_rad=theta,
        status=worst,
        iterations=max(p.iterations for p in parts),
        cost=d + j,
        cost_data=d,
        cost_jerk=j,
        solver=parts[0].solver + f" x{len(parts)} windows",
        seconds=sum(p.seconds for p in parts),
    )


def _uncertainty(
    problem: Problem, theta: np.ndarray, *, block: int = 256, margin: int = 128, rounds: int = 4
):
    """Standard deviation of each theta from the curvature at the solution, and data weights.

    sigma_k = sqrt(chi2 (H^-1)_kk), H the Gauss-Newton Hessian with the robust weights at the
    optimum (a Laplace approximation) and chi2 the fit's own residual level (the weighted sum of
    squared scaled residuals over its degrees of freedom): the observations' stated scales s_m
    carry a floor flatness and a range-noise floor that a flat floor and a good scanner undercut
    severalfold, and a floor that is not flat exceeds, so the residuals set the noise scale in
    both directions (raising it only left sigma several times the error on flat floors;
    benchmarks/results/sigma.md measures the calibration) and by the floor residuals'
    correlation (:func:`_correlation_factor`), plus what the
    linearisation leaves out where the floor's distance is flat in theta (a vertical): there an
    offset eps still changes r_m by r_m'' eps^2 / 2, so each observation adds the information
    (r_m'' sigma_m / 2)^2 of that change at the scale of theta's own sigma (the secant of the
    cost over +-sigma instead of its tangent; ``rounds`` fixed-point steps, geometric mean).
    Without it a rest at theta = 0 read sigma 0.8 rad where the error was 3 mrad: the floor
    bounds theta there to second order, the Laplace sigma saw none of it.
    The inverse of a banded positive-definite matrix decays away from its diagonal, so blocks
    with margins give its diagonal to high accuracy at O(n) cost.
    """
    W, D3 = problem.interp_matrix(), problem.jerk_matrix()
    r, e = problem.residuals(theta, W, D3)
    wd = irls_weight(problem.data_loss, r, problem.data_delta)
    wj = irls_weight(problem.jerk_loss, e, problem.jerk_delta)
    bands = problem.normal_bands(theta, W, wd, wj) + problem.prior_bands()
    bands[3] += 1e-12 * max(float(bands[3].mean()), 1e-12)
    dof = max(r.size + e.size - problem.n, 1)
    chi2 = float(np.sum(wd * r * r) + np.sum(wj * e * e)) / dof
    var = banded_inverse_diagonal(bands, block=block, margin=margin)
    var = _with_second_order(problem, theta, W, wd, bands, var, rounds, block, margin)
    chi2 *= _correlation_factor(np.sqrt(wd) * r, problem.obs_blind)
    return np.sqrt(np.maximum(var, 0.0) * chi2), wd


def _correlation_factor(u: np.ndarray, blind: np.ndarray | None, *, lags: int = 2) -> float:
    """How much more a local average of the floor residuals ``u`` (weighted, scaled, in time
    order) scatters than independent residuals would: (1 + rho) / (1 - rho), the long-run
    variance of an AR(1) series over its variance, with rho the largest autocorrelation at lags
    1..``lags`` (two halves per profile: lag 2 is the same half's neighbour), clipped to
    [0, 0.9]. White noise gives 1; a floor that is not flat (a bump seen over several profiles)
    biases neighbouring observations alike, which the Laplace sigma, counting each as
    independent, would otherwise take for information."""
    if blind is not None:
        u = u[~blind[: u.size]]
    if u.size <= 10 or not np.any(u):
        return 1.0
    energy = float(np.sum(u * u))
    rho = max(float(np.sum(u[k:] * u[:-k])) / energy for k in range(1, lags + 1))
    rho = min(max(rho, 0.0), 0.9)
    return (1.0 + rho) / (1.0 - rho)


def _with_second_order(problem, theta, W, wd, bands, var, rounds: int, block: int, margin: int):
    """``var`` (the Laplace variances) with the floor's second-order information added (see
    :func:`_uncertainty`): recomputed only about the profiles where it adds over 0.1 % to the
    precision (an upright rest, not the vertical passes of a rolling wheel), each stretch with
    ``margin`` profiles either side, so a long capture pays for its rests only."""
    n = problem.n
    half_curvature = 0.5 * problem.data_curvature(theta, W)
    interp = interpolation_weights(problem.tau_s, problem.obs_t_s)
    for _ in range(rounds):
        second = wd * (half_curvature * (W @ np.sqrt(np.maximum(var, 0.0)))) ** 2
        extra = banded_normal_matrix(n, interp, second, np.zeros((0, 4)), np.zeros(0))
        near = np.convolve(extra[3] * var > 1e-3, np.ones(2 * margin + 1), mode="same") > 0
        if not near.any():
            break
        new = var.copy()
        for a, b in true_runs(near):
            lo, hi = max(0, a - margin), min(n, b + margin)
            # banded_inverse_diagonal leaves out the couplings to profiles before lo itself
            sub = bands[:, lo:hi] + extra[:, lo:hi]
            new[a:b] = banded_inverse_diagonal(sub, block=block, margin=margin)[a - lo : b - lo]
        var = np.sqrt(np.maximum(var, 0.0) * new)
    return var


def backwards_intervals(
    problem: Problem, theta: np.ndarray, config: RefineConfig
) -> list[tuple[float, float]]:
    """[t0, t1] of the stretches where the monotonic constraint holds the wheel still while its
    floor data disagree with a stopped wheel: what a wheel rolling backwards looks like (a real
    stop fits the floor; rolling back under a flat theta does not). Empty with allow_backwards."""
    if config.allow_backwards:
        return []
    tau = problem.tau_s
    stalled = np.r_[np.diff(theta) <= 1e-9, False]
    W = problem.interp_matrix()
    r, _ = problem.residuals(theta, W, problem.jerk_matrix())
    out = []
    floor = np.ones(problem.obs_t_s.size, bool) if problem.obs_blind is None else ~problem.obs_blind
    for a, b in _intervals(tau, stalled, min_len=10):
        inside = (problem.obs_t_s >= a) & (problem.obs_t_s <= b) & floor
        if inside.sum() >= 10 and np.median(np.abs(r[inside])) > 3 * problem.data_delta:
            out.append((a, b))
    return out


def backwards_error(source: str, interval: tuple[float, float]) -> InputFileError:
    a, b = interval
    return InputFileError(
        source,
        f"the wheel rolls backwards between {a:.2f} s and {b:.2f} s (the floor data disagree "
        "with a stopped wheel there, and no forward motion explains them); set "
        "refine.allow_backwards = true to solve it",
    )
