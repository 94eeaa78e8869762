"""Pictures of comparisons (matplotlib, Agg backend: no display needed).

Only :mod:`vilma_opt.run` (the commands' folder writers) imports this module; the stages never
plot. Every function takes result objects
(and point arrays where a picture needs them), writes one PNG atomically and returns its path.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .compare import Comparison
from .compare.trajectory import ThetaComparison, TrajectoryComparison
from .io.atomic import atomic_path

_MAX_POINTS = 400_000
_DPI = 110


def _figure(**kwargs):
    """A matplotlib Figure outside pyplot's state (Agg canvas): tests inspect it, _save writes it."""
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=_DPI, bbox_inches="tight", format="png")
    return path


def _thin(xyz: np.ndarray, n: int = _MAX_POINTS, seed: int = 0) -> np.ndarray:
    if len(xyz) <= n:
        return np.arange(len(xyz))
    return np.sort(np.random.default_rng(seed).choice(len(xyz), n, replace=False))


def _extent(c: np.ndarray, r: np.ndarray) -> tuple[float, float, float, float]:
    x0, x1 = np.percentile(c[:, 0], [0.2, 99.8])
    y0, y1 = np.percentile(c[:, 1], [0.2, 99.8])
    return x0 - 1, x1 + 1, y0 - 1, y1 + 1


def plot_overlay(
    path: Path, cloud_xyz: np.ndarray, reference_xyz: np.ndarray, comparison: Comparison
) -> Path:
    """Fig. 5a: reference grey, cloud red, from above (rolling direction to the right), with the
    assumed straight path (black) and the traversed one from the drift dx(y) (green)."""
    # A horizontal band between floor and ceiling: walls, pillars and cars, as in Fig. 5a.
    floor = float(np.percentile(cloud_xyz[:, 2], 2))
    band = (floor + 0.3, floor + 2.0)
    c = cloud_xyz[(cloud_xyz[:, 2] > band[0]) & (cloud_xyz[:, 2] < band[1])]
    r = reference_xyz[(reference_xyz[:, 2] > band[0]) & (reference_xyz[:, 2] < band[1])]
    if len(c) < 100:
        c, r = cloud_xyz, reference_xyz
    c, r = c[_thin(c)], r[_thin(r, seed=1)]
    fig, ax = _top_figure_landscape(c)
    ax.scatter(r[:, 1], r[:, 0], s=0.05, c="0.6", rasterized=True, label="reference")
    ax.scatter(c[:, 1], c[:, 0], s=0.05, c="tab:red", rasterized=True, label="cloud")
    prof = comparison.drift.profile
    if prof.y_m.size:
        ax.plot([prof.y_m[0], prof.y_m[-1]], [0, 0], "k-", lw=1.2, label="assumed path")
        ok = np.isfinite(prof.dx_m)
        ax.plot(
            prof.y_m[ok],
            prof.dx_m[ok],
            "-",
            color="tab:green",
            lw=2.0,
            label="traversed path (x = dx)",
        )
    x0, x1, y0, y1 = _extent(c, r)
    ax.set_xlim(y0, y1)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xlabel("y: distance rolled (m)")
    ax.set_ylabel("x: lateral (m)")
    ax.set_title(
        "Cloud (red) over the reference (grey), from above: points 0.3-2.0 m above the floor"
    )
    ax.legend(loc="upper right", markerscale=40, fontsize=8)
    return _save(fig, path)


def _top_figure_landscape(c: np.ndarray):
    x0, x1 = np.percentile(c[:, 0], [0.2, 99.8])
    y0, y1 = np.percentile(c[:, 1], [0.2, 99.8])
    ratio = (x1 - x0 + 2) / max(y1 - y0 + 2, 1.0)
    fig = _figure(figsize=(13.0, min(max(13.0 * ratio, 3.5), 10.0)))
    return fig, fig.subplots()


def plot_drift(path: Path, comparison: Comparison) -> Path:
    """drift.png: :func:`drift_figure`, written to ``path``."""
    return _save(drift_figure(comparison), path)


def drift_figure(comparison: Comparison):
    """Fig. 5b: dx(y) dashed black on the left axis, dz(y) solid green on the right, both in
    millimetres (as the report and the CLI give them)."""
    prof = comparison.drift.profile
    fig = _figure(figsize=(10, 4.5))
    ax = fig.subplots()
    ax.plot(prof.y_m, 1e3 * prof.dx_m, "k--", lw=1.6, label="dx (lateral)")
    ax.set_xlabel("y: distance rolled (m)")
    ax.set_ylabel("dx (mm)")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(prof.y_m, 1e3 * prof.dz_m, "-", color="tab:green", lw=1.6, label="dz (elevation)")
    ax2.set_ylabel("dz (mm)", color="tab:green")
    ax2.tick_params(axis="y", colors="tab:green")
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], loc="upper left", fontsize=9)
    sm = comparison.drift.summary
    ax.set_title(
        "Deviation from the straight path (reference minus cloud): "
        f"dx {_fmt(_mm(sm.dx_per_10m_m), 1)} mm per 10 m, dz range {_fmt(_mm(sm.dz_range_m), 1)} mm"
    )
    return fig


def _mm(v: float | None) -> float | None:
    return None if v is None else 1e3 * v


def _fmt(v: float, digits: int = 3) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def plot_distance_histogram(path: Path, comparison: Comparison) -> Path:
    d = comparison.distances
    lim = d.overlap_distance_m
    fig = _figure(figsize=(12 if comparison.m3c2.available else 7, 4.2))
    axes = fig.subplots(1, 2 if comparison.m3c2.available else 1, squeeze=False)
    ax = axes[0, 0]
    vals = 100 * np.clip(d.distance_m, 0, lim)
    ax.hist(vals, bins=100, color="tab:blue")
    for v, style, name in (
        (d.overlap.median_m, "-", "median"),
        (d.overlap.p95_m, "--", "95th pct"),
    ):
        if math.isfinite(v):
            ax.axvline(100 * v, color="k", ls=style, lw=1, label=f"{name} {100 * v:.1f} cm")
    ax.set_xlabel(f"C2C distance (cm; above {100 * lim:g} cm piled in the last bin)")
    ax.set_ylabel("cloud points")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title(
        f"Cloud to reference (nearest neighbour), {100 * d.overlap_fraction:.1f} % within {100 * lim:g} cm"
    )
    if comparison.m3c2.available and comparison.m3c2.distance_m is not None:
        ax = axes[0, 1]
        m = comparison.m3c2.distance_m
        m = m[np.isfinite(m)]
        ax.hist(100 * m, bins=100, color="tab:orange")
        ax.set_xlabel("M3C2 distance (cm; + = cloud in front of the reference)")
        ax.set_ylabel("core points")
        ax.set_title(f"M3C2 on {m.size:,} core points")
    fig.tight_layout()
    return _save(fig, path)


def plot_distance_top(path: Path, cloud_xyz: np.ndarray, comparison: Comparison) -> Path:
    """distance_top.png: :func:`distance_top_figure`, written to ``path``."""
    return _save(distance_top_figure(cloud_xyz, comparison), path)


def distance_top_figure(cloud_xyz: np.ndarray, comparison: Comparison):
    """Top view of the cloud coloured by C2C distance, the colour scale capped at
    ``distances.colour_cap_m`` (farther points in its top colour, and the top tick says so)."""
    idx = _thin(cloud_xyz)
    c, d = cloud_xyz[idx], comparison.distances.distance_m[idx]
    order = np.argsort(d)  # far points drawn last, on top
    fig, ax = _top_figure_landscape(c)
    cap = comparison.distances.colour_cap_m
    sc = ax.scatter(
        c[order, 1],
        c[order, 0],
        c=100 * np.clip(d[order], 0, cap),
        s=0.1,
        cmap="viridis",
        vmin=0,
        vmax=100 * cap,
        rasterized=True,
    )
    bar = fig.colorbar(
        sc,
        ax=ax,
        label=f"C2C distance (cm; {100 * cap:.1f} cm and farther in the top colour)",
        fraction=0.03,
        pad=0.01,
    )
    ticks = [v for v in bar.get_ticks() if v < 100 * cap * 0.97] + [100 * cap]
    bar.set_ticks(ticks, labels=[f"{v:g}" for v in ticks[:-1]] + [f"≥ {100 * cap:.1f}"])
    ax.set_aspect("equal")
    ax.set_xlabel("y: distance rolled (m)")
    ax.set_ylabel("x: lateral (m)")
    ax.set_title(
        f"Cloud coloured by its distance to the reference (scale capped at {100 * cap:.1f} cm)"
    )
    return fig


def plot_pillars(path: Path, comparison: Comparison) -> Path:
    """pillars.png: :func:`pillars_figure`, written to ``path``."""
    return _save(pillars_figure(comparison), path)


def pillars_figure(comparison: Comparison):
    """The error of each pillar-to-pillar distance matched in both clouds, each bar named by
    where its pillars stand (:func:`~vilma_opt.compare.pillars.pair_label`); with no pair
    matched, a figure that says so and why, not an empty plot."""
    from .compare.pillars import pair_label

    p = comparison.pillars
    pairs = p.pairs
    if not pairs:
        fig = _figure(figsize=(7, 2.2))
        ax = fig.subplots()
        ax.set_axis_off()
        ax.text(
            0.5,
            0.5,
            "No pillar pair matched in both clouds: no pillar-to-pillar distance to compare\n"
            f"(pillars found: {len(p.cloud.pillars)} in the cloud, "
            f"{len(p.reference.pillars)} in the reference)",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
        return fig
    fig = _figure(figsize=(max(7, 1.4 * len(pairs) + 3), 4.5))
    ax = fig.subplots()
    err = [1000 * q.error_m for q in pairs]
    labels = [pair_label(q, p.cloud).replace(", ", "\n") for q in pairs]
    ax.bar(range(len(err)), err, color="tab:purple")
    ax.set_xticks(range(len(err)), labels, fontsize=7)
    s = p.summary
    ax.axhline(1000 * s.mean_error_m, color="k", lw=1, label=f"mean {1000 * s.mean_error_m:.1f} mm")
    ax.legend(fontsize=8)
    ax.set_title(f"Pillar-to-pillar distance: cloud minus reference (1:{s.ratio_n:.0f})")
    ax.set_ylabel("error (mm)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def plot_theta(path: Path, series: dict, comparison: ThetaComparison, truth=None) -> Path:
    """theta(t) of each series (and the truth), and below their errors or their difference."""
    fig = _figure(figsize=(11, 7))
    ax, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    if truth is not None:
        ax.plot(truth.t_s, truth.theta_rad, color="0.5", lw=3, label="truth")
    for name, s in series.items():
        ax.plot(s.t_s, s.theta_rad, lw=1, label=name)
    ax.set_ylabel("theta (rad)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if comparison.errors:
        for name, e in comparison.errors.items():
            ax2.plot(e.t_s, 1e3 * e.error_rad, lw=1, label=f"{name} - truth")
        ax2.set_ylabel("error (mrad)")
    elif len(series) >= 2:
        a, b = (series[n] for n in comparison.names[:2])
        inside = (a.t_s >= b.t_s[0]) & (a.t_s <= b.t_s[-1])
        ax2.plot(
            a.t_s[inside],
            1e3 * (np.interp(a.t_s[inside], b.t_s, b.theta_rad) - a.theta_rad[inside]),
            lw=1,
            label=f"{comparison.names[1]} - {comparison.names[0]}",
        )
        ax2.set_ylabel("difference (mrad)")
    ax2.set_xlabel("t (s)")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_trajectories(
    path: Path, trajectories: dict, comparison: TrajectoryComparison, truth=None
) -> Path:
    """Paths from above (x against y) and, with a truth, APE over time."""
    fig = _figure(figsize=(11, 7))
    ax, ax2 = fig.subplots(2, 1, gridspec_kw={"height_ratios": [1, 1]})
    if truth is not None:
        ax.plot(
            truth.positions_xyz[:, 1], truth.positions_xyz[:, 0], color="0.5", lw=3, label="truth"
        )
    for name, t in trajectories.items():
        ax.plot(t.positions_xyz[:, 1], t.positions_xyz[:, 0], lw=1, label=name)
    ax.set_xlabel("y (m)")
    ax.set_ylabel("x (m)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title("Sensor positions from above")
    if comparison.errors:
        for name, e in comparison.errors.items():
            ax2.plot(
                e.t_s, 100 * e.ape_series_m, lw=1, label=f"{name}: RMSE {100 * e.ape_m.rmse:.1f} cm"
            )
        ax2.set_ylabel("APE (cm)")
        ax2.set_title("Absolute position error (translation, no alignment)")
    else:
        for name, t in trajectories.items():
            ax2.plot(t.t_s, t.positions_xyz[:, 2], lw=1, label=name)
        ax2.set_ylabel("z (m)")
    ax2.set_xlabel("t (s)")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


_AMBIGUITY_LABELS = {
    "mirror": "mirror",
    "rest with no floor": "no floor",
    "start held": "theta(0)=0",
}


def plot_refine(path: Path, theta, paper_theta, report: dict) -> Path:
    """refine.png: :func:`refine_figure`, written to ``path``."""
    return _save(refine_figure(theta, paper_theta, report), path)


def refine_figure(theta, paper_theta, report: dict):
    """Where the refinement is strong or weak, along the capture: the angular speed (refined
    and the paper's estimate) with the pushes and brakes found in it, and theta's standard
    deviation against the sigma budget (``refine.weak_sigma_rad``), with the stretches without
    floor and those over the budget shaded, and the stretches the data do not decide
    (report.json's start.ambiguous: a rest at a vertical with a mirror branch, a rest with no
    floor in view) drawn as bars with the spread of theta they leave open. Returns the
    matplotlib Figure (not attached to pyplot)."""
    fig = _figure(figsize=(11, 6.5))
    ax, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    ref = report["refine"]
    series = [("refined", theta, {"color": "C0", "lw": 1.0})]
    if paper_theta is not None:  # the paper's estimate can fail where refine does not
        series.insert(0, ("paper's estimate", paper_theta, {"color": "0.6", "lw": 0.8}))
    speeds = {
        name: np.gradient(s.theta_rad, s.t_s) if s.t_s.size > 1 else np.zeros(s.t_s.size)
        for name, s, _ in series
    }
    top = 1.6 * float(np.nanmax(speeds["refined"], initial=0.0))
    for name, s, style in series:
        clipped = top > 0 and float(np.nanmax(speeds[name], initial=0.0)) > top
        ax.plot(s.t_s, speeds[name], label=name + (" (clipped)" if clipped else ""), **style)
    if top > 0:  # the paper's spikes must not flatten the refined speed and its pushes
        ax.set_ylim(-0.05 * top, top)
    for i, t in enumerate(ref.get("push_times_s", [])):
        ax.axvline(t, color="C3", lw=1.0, label="push" if i == 0 else None)
    for i, t in enumerate(ref.get("brake_times_s", [])):
        ax.axvline(t, color="C4", lw=1.0, ls="--", label="brake" if i == 0 else None)
    ax.set_ylabel("d theta / dt (rad/s)")
    ax.set_title(
        f"{report['capture']['source']}: {ref['turns']:.1f} turns; "
        f"{ref.get('pushes', 0)} pushes (red), {ref.get('brakes', 0)} brakes (purple): speed "
        "changes the wheel cannot make by itself",
        fontsize=9,
    )
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    if theta.sigma_rad is not None:
        ax2.semilogy(
            theta.t_s,
            1e3 * np.maximum(theta.sigma_rad, 1e-6),
            color="C0",
            lw=0.8,
            label="theta sigma",
        )
    budget = ref["weak_sigma_rad"]
    r0 = ref.get("rolling_radius_m")
    along = f", R0 sigma = {1e3 * r0 * budget:.1f} mm" if r0 else ""
    ax2.axhline(
        1e3 * budget, color="C3", ls="--", lw=0.8, label=f"budget {1e3 * budget:g} mrad{along}"
    )
    for i, (a, b) in enumerate(ref["no_floor_intervals_s"]):
        ax2.axvspan(a, b, color="0.8", lw=0, label="no floor in view" if i == 0 else None)
    for i, (a, b) in enumerate(ref["weak_intervals_s"]):
        ax2.axvspan(a, b, color="C3", alpha=0.15, lw=0, label="over budget" if i == 0 else None)
    ambiguous = (
        report.get("start", {}).get("ambiguous", [])
        if isinstance(report.get("start"), dict)
        else []
    )
    for i, amb in enumerate(ambiguous):
        (a, b), spread = amb["t_s"], max(amb["spread_mrad"], 1e-3)
        ax2.plot(
            [a, b],
            [spread, spread],
            color="C1",
            lw=3,
            solid_capstyle="butt",
            label="ambiguous: theta open by (mrad)" if i == 0 else None,
        )
        label = next(
            (v for k, v in _AMBIGUITY_LABELS.items() if amb["kind"].startswith(k)), amb["kind"]
        )
        ax2.annotate(
            label,
            (0.5 * (a + b), spread),
            textcoords="offset points",
            xytext=(0, 4),
            ha="center",
            fontsize=7,
            color="C1",
        )
    if ambiguous:  # room above the bars for their labels
        ax2.set_ylim(top=max(ax2.get_ylim()[1], 3 * max(a["spread_mrad"] for a in ambiguous)))
    ax2.set_ylabel("sigma (mrad)")
    ax2.set_xlabel("t (s)")
    ax2.legend(fontsize=8, loc="upper right")
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return fig


def plot_slope_heading(path: Path, result) -> Path:
    """The slope-heading model's slow states along the distance rolled (pitch, roll, heading,
    lateral drift, elevation) with their two-sigma bands, and what each observation source
    contributed (how much each state's sigma grows without it). ``result``: a
    :class:`vilma_opt.slope.SlopeHeadingResult`."""
    fig = _figure(figsize=(12, 8.5))
    axes = fig.subplots(3, 2, sharex=False)
    lo, hi = result.seen_range_m()
    s = result.states.knots_m
    inside = (s >= lo) & (s <= hi)
    panels = (
        ("pitch", 1e3, "pitch (mrad)"),
        ("roll", 1e3, "roll (mrad)"),
        ("heading", 1e3, "heading (mrad)"),
        ("lateral", 1e2, "lateral drift (cm)"),
        ("elevation", 1e2, "elevation (cm)"),
    )
    for ax, (name, scale, label) in zip(axes.flat, panels):
        v = scale * result.state(name)[inside]
        sig = scale * result.state_sigma(name)[inside]
        ax.fill_between(
            s[inside], v - 2 * sig, v + 2 * sig, color="C0", alpha=0.2, lw=0, label="2 sigma"
        )
        ax.plot(s[inside], v, color="C0", lw=1.0, label=name)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[2, 0].set_xlabel("distance rolled s (m)")
    axes[1, 1].set_xlabel("distance rolled s (m)")
    axes[0, 0].legend(fontsize=8, loc="best")
    ax = axes[2, 1]
    contrib = result.contributions
    names = ("pitch", "roll", "heading", "lateral", "elevation")
    if contrib:
        sources = list(contrib)
        width = 0.8 / max(len(sources), 1)
        for i, src in enumerate(sources):
            vals = [min(float(contrib[src].get(n, np.nan)), 1e3) for n in names]
            ax.bar(
                np.arange(len(names)) + (i - (len(sources) - 1) / 2) * width, vals, width, label=src
            )
        ax.axhline(1.0, color="0.3", lw=0.8)
        ax.set_yscale("log")
        from matplotlib.ticker import ScalarFormatter

        ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.yaxis.set_minor_formatter(ScalarFormatter())
        ax.set_xticks(np.arange(len(names)), names)
        ax.set_ylabel("sigma growth without the source")
        ax.legend(fontsize=8, loc="upper left", ncol=2)
        ax.grid(alpha=0.3, axis="y", which="both")
    else:
        ax.set_axis_off()
    levels = ", ".join(f"{h:.2f} m" for h in result.levels_m) or "none"
    fig.suptitle(
        f"slope-heading model: {hi - lo:.1f} m rolled, {result.status} after {result.iterations} "
        f"iterations; horizontal levels {levels}",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path)


def plot_placement(stage, placement) -> None:
    """The pictures a model of the motion has beyond refine.png, into ``stage``: slope.png for
    the slope-heading model (:func:`plot_slope_heading`); none for Eq. 8 under theta."""
    from .slope import SlopeHeadingResult

    if isinstance(placement, SlopeHeadingResult):
        plot_slope_heading(stage.path("slope.png"), placement)


def plot_calibration(path: Path, calibration) -> Path:
    """calibration.png: :func:`calibration_figure`, written to ``path``."""
    return _save(calibration_figure(calibration), path)


def calibration_figure(calibration):
    """What self-calibration did: the floor's median height along theta's phase under the
    configured device (its signature at theta = 0 and pi is a radius error, a slope one a
    mounting error) and under the calibrated one; and each parameter's change from the
    configured value round by round, in its own units, with the final two-sigma band."""
    fig = _figure(figsize=(11, 6.5))
    ax, ax2 = fig.subplots(2, 1, gridspec_kw={"height_ratios": [3, 2]})
    res = calibration.residuals
    if res:
        deg = np.degrees(res["phase_rad"])
        ax.plot(deg, res["nominal_mm"], "o-", ms=3, lw=1, color="C3", label="configured device")
        ax.plot(deg, res["calibrated_mm"], "o-", ms=3, lw=1, color="C0", label="calibrated")
        ax.legend(loc="upper right")
    ax.axhline(0.0, color="0.5", lw=0.6)
    for x in (0, 180, 360):
        ax.axvline(x, color="0.8", lw=0.6, zorder=0)
    ax.set_xlim(0, 360)
    ax.set_xlabel("theta modulo one turn (deg): 0 = zenith up (floor 2 R0 - R1 away), 180 = "
                  "upside down (R1 away)")
    ax.set_ylabel("floor's median height (mm)")
    title = "self-calibration"
    if calibration.refused:
        title += f": not calibrated ({calibration.refused})"
    ax.set_title(title)
    fit = calibration.fit
    rounds = calibration.rounds
    if fit is not None and rounds:
        rep = fit.report()
        units = {
            "distance_per_turn_m": ("R0 (mm)", lambda v: v / (2 * math.pi) * 1e3, "R0_mm"),
            "ptf_floor_distance_m": ("R1 (mm)", lambda v: v * 1e3, "R1_mm"),
            "zenith_offset_deg": ("zenith offset (0.01 deg)", lambda v: v * 100, "zenith_offset_deg"),
            "scan_plane_tilt_deg": ("plane tilt (0.01 deg)", lambda v: v * 100, "scan_plane_tilt_deg"),
        }
        k = np.arange(len(rounds) + 1)
        for i, (key, (label, conv, name)) in enumerate(units.items()):
            entry = rep[name]
            nominal = entry["nominal"] * (100 if "deg" in name else 1)
            values = [nominal] + [conv(r[key]) for r in rounds]
            line = ax2.plot(k, np.array(values) - nominal, "o-", ms=3, color=f"C{i}",
                            label=label + ("" if entry["estimated"] else ": not estimated"))
            if entry["estimated"]:
                s = entry["sigma"] * (100 if "deg" in name else 1)
                ax2.fill_between([k[-1] - 0.15, k[-1] + 0.15], values[-1] - nominal - 2 * s,
                                 values[-1] - nominal + 2 * s, color=line[0].get_color(),
                                 alpha=0.3)
        ax2.legend(loc="best", fontsize=8)
    ax2.axhline(0.0, color="0.5", lw=0.6)
    ax2.set_xlabel("round (0 = configured device; each round refines theta once)")
    ax2.set_ylabel("change from configured")
    fig.tight_layout()
    return fig
