"""Markdown tables and PNG plots of the benchmark results, and the machine they ran on."""

from __future__ import annotations

import datetime as dt
import math
import os
import platform
import subprocess
from collections import defaultdict
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.accuracy import ORACLE, PAPER, PAPER_CAL, REFINE_VARIANTS, SCENES, TRUTH
from benchmarks.cost import FULL_BEAMS, PIPELINE, SCALED_BEAMS, growth_exponent

DEFAULT_REFINE = next(iter(REFINE_VARIANTS))
PACKAGES = (
    "vilma-opt",
    "numpy",
    "scipy",
    "casadi",
    "open3d",
    "cvxpy",
    "clarabel",
    "trendfilter",
    "pydantic",
)
EQUAL_ACCURACY = (
    1.5  # a peer within this factor of the refine's theta RMS counts as equally accurate
)


# ------------------------------------------------------------------------------ the machine


def machine() -> dict[str, Any]:
    info: dict[str, Any] = {
        "date_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cores": len(os.sched_getaffinity(0)),
        "cpu": _cpu_model(),
        "memory_gb": _memory_gb(),
        "load_average_1min": os.getloadavg()[0],
        "versions": {p: _version(p) for p in PACKAGES},
    }
    try:
        info["commit"] = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        info["commit"] = "unknown"
    return info


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _memory_gb() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                return round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    return float("nan")


def _version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine_lines(info: dict[str, Any], *, command: str, seconds: float) -> list[str]:
    versions = ", ".join(f"{k} {v}" for k, v in info["versions"].items())
    return [
        f"Run `{command}` on {info['date_utc']} (commit {info['commit']}), {seconds / 60:.1f} min.",
        f"Machine: {info['cpu']}, {info['cores']} cores, {info['memory_gb']} GB, {info['platform']}, "
        f"Python {info['python']}; 1-min load average at the start {info['load_average_1min']:.1f} "
        "(other work on the machine slows every timing).",
        f"Versions: {versions}.",
    ]


# ------------------------------------------------------------------------------ accuracy


def _median(values) -> float:
    v = [x for x in values if x is not None and isinstance(x, (int, float)) and math.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


def _fmt(x: float, digits: int = 1) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    if abs(x) >= 100:
        return f"{x:.0f}"
    return f"{x:.{digits}f}" if abs(x) >= 1 else f"{x:.2g}"


def _by(rows, *keys):
    out = defaultdict(list)
    for r in rows:
        out[tuple(r[k] for k in keys)].append(r)
    return out


def methods_in(rows) -> list[str]:
    seen: list[str] = []
    for r in rows:
        if r["method"] not in seen:
            seen.append(r["method"])
    return seen


def accuracy_summary(rows) -> dict[str, Any]:
    """Medians per (method, scene) and the headline ratios."""
    groups = _by(rows, "method", "scene_label")
    med = {
        key: {m: _median(r.get(m) for r in rs) for m in _metric_names()}
        for key, rs in groups.items()
    }
    ratios: dict[str, dict[str, float]] = {}
    for scene in SCENES:
        per_case = _by(
            [r for r in rows if r["scene_label"] == scene], "noise_m", "seed", "duration_s"
        )
        gain_paper, gain_cal, gain_peer = [], [], []
        for rs in per_case.values():
            by_method = {r["method"]: r.get("theta_rms_mrad") for r in rs}
            ours = by_method.get(DEFAULT_REFINE)
            peers = [v for m, v in by_method.items() if _is_peer(m) and v is not None]
            if ours:
                if by_method.get(PAPER):
                    gain_paper.append(by_method[PAPER] / ours)
                if by_method.get(PAPER_CAL):
                    gain_cal.append(by_method[PAPER_CAL] / ours)
                if peers:
                    gain_peer.append(min(peers) / ours)
        ratios[scene] = {
            "over_paper": _median(gain_paper),
            "over_paper_calibrated": _median(gain_cal),
            "over_best_peer": _median(gain_peer),
        }
    return {"median": med, "ratios": ratios}


def _metric_names():
    return (
        "theta_rms_mrad",
        "theta_p95_mrad",
        "theta_max_mrad",
        "world_theta_rms_mrad",
        "world_theta_p95_mrad",
        "along_track_rms_mm",
        "along_track_max_mm",
        "drift_10m_rms_mm",
        "drift_10m_max_mm",
        "cloud_median_mm",
        "cloud_p95_mm",
        "pillar_rms_mm",
        "pillar_pairs",
        "seconds",
    )


def _is_peer(method: str) -> bool:
    return method not in (PAPER, PAPER_CAL, ORACLE, TRUTH) and not method.startswith("refine")


def accuracy_markdown(rows, summary, header: list[str], *, quick: bool) -> str:
    med = summary["median"]
    methods = methods_in(rows)
    n_cases = len(_by(rows, "scene_label", "noise_m", "seed", "duration_s"))
    seeds = sorted({r["seed"] for r in rows})
    noises = sorted({r["noise_m"] for r in rows})
    durations = sorted({r["duration_s"] for r in rows})
    lines = [
        "# Accuracy: the paper's heuristic, the CasADi refinement and the peers on the same captures",
        "",
        *header,
        "",
        f"{n_cases} simulated captures{' (quick mode)' if quick else ''}: scenes {', '.join(SCENES)}; range noise "
        f"{', '.join(f'{1e3 * n:g} mm' for n in noises)}; seeds {', '.join(map(str, seeds))}; lengths "
        f"{', '.join(f'{d:g} s' for d in durations)}; 1067 beams per profile at 95 Hz, pushes and an off-centre mass. "
        "Every cell is the median over the captures of that scene. theta errors are against the floor-relative truth "
        "(what the floor shows and what the distance rolled is tied to). The heuristic runs twice: with the paper's "
        "R2 = 0.42 m, and with R2 calibrated on the capture (the median down-channel range of the first 20 profiles, "
        "the wheel upright at rest; ~0.427 m for the simulated device, whose 7 mm difference Eq. 6's arccos turns "
        "into 0.25 rad at the vertical). The refine starts from the published one, as `vilma-opt refine` does. The "
        "peers smooth the calibrated heuristic's raw per-profile theta (Eq. 7 with phase tracking, before its noise "
        "treatment; on the development capture each did better on it than on the treated series or the nominal "
        "R2) and end with the monotone clamp; their smoothness is "
        "fixed by a rule (`benchmarks/peers.py`), never tuned on the truth, except the oracle row, which picks "
        "the Whittaker smoother's best jerk scale on the truth of each capture: the best any setting reaches.",
        "",
        "## theta error, RMS / p95 (mrad)",
        "",
        "| method | " + " | ".join(SCENES) + " |",
        "|---|" + "---|" * len(SCENES),
    ]
    for m in methods:
        if m == TRUTH:
            continue
        cells = [
            f"{_fmt(med.get((m, s), {}).get('theta_rms_mrad'))} / {_fmt(med.get((m, s), {}).get('theta_p95_mrad'))}"
            for s in SCENES
        ]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Headline ratios (median over captures of the per-capture ratio of theta RMS):",
        "",
    ]
    for s, r in summary["ratios"].items():
        lines.append(
            f"* {s}: the default refine is {_fmt(r['over_paper'])}x more accurate than the paper's "
            f"heuristic as published, {_fmt(r['over_paper_calibrated'])}x than the heuristic with R2 "
            f"calibrated, and {_fmt(r['over_best_peer'])}x than the best peer on that capture."
        )
    for scene in SCENES:
        lines += ["", *_scene_table(med, methods, scene)]
    lines += ["", *_by_condition(rows, noises, durations)]
    lines += [
        "",
        "![theta RMS per method](accuracy_theta.png)",
        "",
        "![error over time](accuracy_example.png)",
        "",
    ]
    return "\n".join(lines)


def _scene_table(med, methods, scene) -> list[str]:
    sloped = "sloped" in scene
    cols = [
        ("theta RMS / p95 / max (mrad)", ("theta_rms_mrad", "theta_p95_mrad", "theta_max_mrad")),
        *(
            [("world theta RMS / p95 (mrad)", ("world_theta_rms_mrad", "world_theta_p95_mrad"))]
            if sloped
            else []
        ),
        ("along-track RMS / max (mm)", ("along_track_rms_mm", "along_track_max_mm")),
        ("drift per 10 m RMS / max (mm)", ("drift_10m_rms_mm", "drift_10m_max_mm")),
        ("cloud to truth median / p95 (mm)", ("cloud_median_mm", "cloud_p95_mm")),
        *(
            [("pillar distance RMS error (mm) [pairs]", ("pillar_rms_mm", "pillar_pairs"))]
            if scene.startswith("car")
            else []
        ),
        ("seconds", ("seconds",)),
    ]
    out = [
        f"## {scene}",
        "",
        "| method | " + " | ".join(c[0] for c in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for m in methods:
        vals = med.get((m, scene))
        if vals is None:
            continue
        cells = []
        for title, keys in cols:
            if "pairs" in title:
                cells.append(f"{_fmt(vals['pillar_rms_mm'])} [{_fmt(vals['pillar_pairs'], 0)}]")
            else:
                cells.append(" / ".join(_fmt(vals[k]) for k in keys))
        out.append(f"| {m} | " + " | ".join(cells) + " |")
    out += [
        "",
        "Drift needs 10 m rolled (the 30 s captures); pillar pairs need two pillars of a row in the cloud "
        "(30 s car-park captures, first seed, lowest noise; the truth cloud is the reference, both cropped to "
        "|x| < 5 m). Seconds: the refine's own time (the estimate before it takes about 0.1 s), a peer's "
        "smoothing time; the refine runs four solves (a stiff first pass and three floor re-extractions).",
    ]
    return out


def _by_condition(rows, noises, durations) -> list[str]:
    show = [PAPER, PAPER_CAL, DEFAULT_REFINE, *[m for m in methods_in(rows) if _is_peer(m)]]
    groups = _by(rows, "method", "noise_m", "duration_s")
    conds = [(n, d) for n in noises for d in durations]
    out = [
        "## theta RMS (mrad) by range noise and length, all scenes",
        "",
        "| method | " + " | ".join(f"{1e3 * n:g} mm, {d:g} s" for n, d in conds) + " |",
        "|---|" + "---|" * len(conds),
    ]
    for m in show:
        cells = [
            _fmt(_median(r.get("theta_rms_mrad") for r in groups.get((m, n, d), [])))
            for n, d in conds
        ]
        out.append(f"| {m} | " + " | ".join(cells) + " |")
    failures = [r for r in rows if not str(r.get("status", "ok")).startswith(("ok", "converged"))]
    out += ["", f"Runs not converged or failed: {len(failures)} of {len(rows)}."]
    for r in failures[:20]:
        out.append(
            f"* {r['method']} on {r['scene_label']}, noise {1e3 * r['noise_m']:g} mm, seed {r['seed']}, "
            f"{r['duration_s']:g} s: {r['status']}"
        )
    return out


def plot_accuracy(rows, summary, examples, out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    med = summary["median"]
    methods = [m for m in methods_in(rows) if m != TRUTH]
    fig, ax = plt.subplots(figsize=(11, 5.5))
    width = 0.8 / len(SCENES)
    x = np.arange(len(methods))
    for k, scene in enumerate(SCENES):
        y = [med.get((m, scene), {}).get("theta_rms_mrad", np.nan) for m in methods]
        ax.bar(x + (k - 1) * width, y, width, label=scene)
    ax.set_yscale("log")
    ax.set_xticks(
        x,
        [m.replace(": ", ":\n").replace(", smoothness", ",\nsmoothness") for m in methods],
        rotation=35,
        ha="right",
        fontsize=7,
    )
    ax.set_ylabel("theta RMS error (mrad), median over captures")
    ax.set_title("theta error against the floor-relative truth")
    ax.grid(axis="y", which="both", alpha=0.3)
    ax.set_ylim(top=ax.get_ylim()[1] * 4)  # headroom for the legend
    ax.legend(ncol=len(SCENES), loc="upper center")
    fig.tight_layout()
    fig.savefig(out_dir / "accuracy_theta.png", dpi=110)
    plt.close(fig)
    if examples:
        fig, ax = plt.subplots(figsize=(11, 4.5))
        for name, (t, e) in examples["series"].items():
            ax.plot(t, 1e3 * np.asarray(e), lw=0.9, label=name)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("theta error (mrad)")
        ax.set_title(f"theta error over time: {examples['title']}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out_dir / "accuracy_example.png", dpi=110)
        plt.close(fig)


# ------------------------------------------------------------------------------ cost


def _stage(rec, stage, key="seconds"):
    s = rec["stages"].get(stage, {})
    return s.get(key) if "error" not in s else None


def cost_summary(records, solver_rows) -> dict[str, Any]:
    scaled = [r for r in records if r["beams"] == SCALED_BEAMS]
    full = next((r for r in records if r["beams"] != SCALED_BEAMS), None)
    base = next((r for r in scaled if r["duration_s"] == (full or {}).get("duration_s")), None)
    exps = {
        st: growth_exponent([r["duration_s"] for r in scaled], [_stage(r, st) for r in scaled])
        for st in PIPELINE
    }
    last = {
        st: growth_exponent(
            [r["duration_s"] for r in scaled[-2:]], [_stage(r, st) for r in scaled[-2:]]
        )
        for st in PIPELINE
    }
    factor = {}
    if full and base:
        for st in PIPELINE:
            a, b = _stage(full, st), _stage(base, st)
            factor[st] = a / b if a and b else None
        o_full = full["stages"].get("refine", {}).get("seconds_inside", {}).get("observe")
        o_base = base["stages"].get("refine", {}).get("seconds_inside", {}).get("observe")
        observe_factor = o_full / o_base if o_full and o_base else None
    else:
        observe_factor = None
    solver_exps = {}
    for m in methods_in(solver_rows):
        pts = [
            (r["profiles"], r["seconds"])
            for r in solver_rows
            if r["method"] == m and r.get("seconds")
        ]
        solver_exps[m] = growth_exponent(
            [p[0] for p in pts if p[0] >= 3000], [p[1] for p in pts if p[0] >= 3000]
        )
    return {
        "exponents": exps,
        "last_exponents": last,
        "full_factor": factor,
        "observe_factor": observe_factor,
        "solver_exponents": solver_exps,
        "full": full,
        "scaled": scaled,
    }


def cost_markdown(records, solver_rows, summary, header, accuracy, *, quick: bool) -> str:
    full, scaled = summary["full"], summary["scaled"]
    cols = ([full] if full else []) + scaled
    lines = [
        "# Cost: every stage as captures grow, and the refine solver against the peers",
        "",
        *header,
        "",
        "Each capture is simulated in the stretched hallway (`benchmarks/scenes.py`, a push every 12 s) and each "
        "stage runs in its own process (`benchmarks/stage.py`): seconds of the stage itself (loading its input "
        "not counted) and the process's peak resident memory (imports and input included). "
        f"**Scaled:** the series over capture length runs at {SCALED_BEAMS} beams per profile (1/64 of the "
        f"Faro's {FULL_BEAMS}); a 1 h capture at full resolution would hold 2.9 G returns (70 GB). The 30 s "
        f"capture also runs at {full['beams'] if full else SCALED_BEAMS} beams; the table after the first "
        "gives the long captures at that resolution: every stage's time times the ratio of the two 30 s runs. "
        "Fixed costs (process start, the TLS reference's size in compare, file headers) "
        "flatten the short end; the exponent between the two longest captures is the growth that matters.",
        "",
        "## seconds (peak memory GB) per stage",
        "",
        "| stage | "
        + " | ".join(f"{r['label']} @ {r['beams']} beams" for r in cols)
        + f" | growth exponent vs length (all {SCALED_BEAMS}-beam runs / two longest) |",
        "|---|" + "---|" * (len(cols) + 1),
    ]
    for st in ("simulate", *PIPELINE):
        cells = []
        for r in cols:
            s = r["stages"].get(st, {})
            cells.append(
                "failed"
                if "error" in s
                else (f"{s['seconds']:.2f} ({s['peak_rss_gb']:.2f})" if s else "-")
            )
        e, e2 = summary["exponents"].get(st), summary["last_exponents"].get(st)
        lines.append(
            f"| {st} | " + " | ".join(cells) + f" | {_fmt(e, 2) if e is not None else '-'} / "
            f"{_fmt(e2, 2) if e2 is not None else '-'} |"
        )
    totals = [sum(_stage(r, st) or 0 for st in PIPELINE) for r in cols]
    lines.append("| **pipeline total** | " + " | ".join(f"**{t:.1f}**" for t in totals) + " | |")
    if full and summary["full_factor"]:
        lines += ["", *_extrapolated(summary, scaled)]
    lines += [
        "",
        *_facts(cols),
        "",
        *_solver_table(solver_rows, summary, quick=quick),
        "",
        *_speed_ratio(accuracy, solver_rows),
        "",
        "![stage cost](cost_stages.png)",
        "",
        "![solver cost](cost_solver.png)",
        "",
    ]
    return "\n".join(lines)


def _extrapolated(summary, scaled) -> list[str]:
    f, full = summary["full_factor"], summary["full"]
    out = [
        f"## at {full['beams']} beams per profile, seconds: measured at 30 s, extrapolated beyond",
        "",
        "| stage | " + " | ".join(r["label"] for r in scaled) + " |",
        "|---|" + "---|" * len(scaled),
    ]
    total = [0.0] * len(scaled)
    for st in PIPELINE:
        cells = []
        for k, r in enumerate(scaled):
            if r["duration_s"] == full["duration_s"]:
                v, mark = _stage(full, st), ""
            else:
                v, mark = _scaled_up(r, st, summary), " *"
            total[k] += v or 0.0
            cells.append(_fmt(v) + mark)
        out.append(f"| {st} | " + " | ".join(cells) + " |")
    out.append("| **total** | " + " | ".join(f"**{_fmt(t)}**" for t in total) + " |")
    factors = ", ".join(f"{st} x{_fmt(v)}" for st, v in f.items() if v and st != "refine")
    obs = summary.get("observe_factor")
    out += [
        "",
        f"\\* extrapolated: the {SCALED_BEAMS}-beam time times the ratio of the two 30 s runs ({factors}); "
        f"for refine only its floor extraction (observe) is scaled (x{_fmt(obs)}), its solves are per profile "
        "and kept as measured. That assumes the resolution costs the same factor at every length (a slight "
        "underestimate for the filter, whose k-d tree grows as n log n). At full resolution a 1 h cloud "
        "(2.9 G points, about 140 GB as a Cloud) would not fit in this machine's memory: those stages would "
        "have to stream.",
    ]
    return out


def _scaled_up(record, stage, summary) -> float | None:
    """A 134-beam stage time at full resolution (see the footnote of the table)."""
    v, factor = _stage(record, stage), summary["full_factor"].get(stage)
    if v is None or not factor:
        return None
    if stage != "refine":
        return v * factor
    inside = record["stages"]["refine"].get("seconds_inside", {})
    observe = inside.get("observe", 0.0)
    return v - observe + observe * (summary.get("observe_factor") or factor)


def _facts(cols) -> list[str]:
    out = [
        "| capture | profiles | valid returns | rolled | refine windows | refine theta RMS |",
        "|---|---|---|---|---|---|",
    ]
    for r in cols:
        sim, ref = r["stages"].get("simulate", {}), r["stages"].get("refine", {})
        out.append(
            f"| {r['label']} @ {r['beams']} | {sim.get('profiles', 0):,} | {sim.get('valid_points', 0):,} | "
            f"{_fmt(sim.get('rolled_m', float('nan')))} m | {ref.get('windows', '-')} | "
            f"{_fmt(ref.get('theta_rms_mrad', float('nan')), 2)} mrad |"
        )
    out += [
        "",
        "The long captures stop between pushes (one every 12 s), and the off-centre mass often stops the "
        "wheel climbing with its scan plane near parallel to the floor: no floor is in view for seconds, the "
        "refine's theta there follows its prior alone (errors up to 0.2 rad, the solver at max_iterations; in the "
        "run of 2026-12-13, 7 % of the 1 h capture's profiles, 85 % of them at rest with |cos theta| ~ 0.1, "
        "and 1.6 mrad RMS elsewhere). That, not the solver, sets a long capture's theta RMS when it is far "
        "above the 30 s one; the paper's heuristic is blind there too.",
    ]
    return out


def _solver_table(rows, summary, *, quick: bool) -> list[str]:
    sizes = sorted({r["profiles"] for r in rows})
    out = [
        "## the refine solver alone against the peers: seconds at P profiles",
        "",
        "| method | " + " | ".join(f"{n:,}" for n in sizes) + " | growth exponent |",
        "|---|" + "---|" * (len(sizes) + 1),
    ]
    for m in methods_in(rows):
        cells = []
        for n in sizes:
            r = next((x for x in rows if x["method"] == m and x["profiles"] == n), None)
            cells.append(
                "skipped"
                if r is None or r.get("skipped")
                else (f"{r['seconds']:.2f}" if r.get("seconds") is not None else "failed")
            )
        e = summary["solver_exponents"].get(m)
        out.append(f"| {m} | " + " | ".join(cells) + f" | {_fmt(e, 2) if e is not None else '-'} |")
    out += [
        "",
        "Synthetic floor observations, two per profile (see `benchmarks/cost.py`); the refine solver is one "
        "windowed solve (30,000-profile windows) from a guess 30 mrad off, the peers smooth a raw theta with 20 mrad "
        "noise and the no-floor gaps. Exponents: least-squares slope of log time on log profiles from 3,000 "
        "profiles up. 'skipped': the last time grown at the measured rate would pass the cap "
        f"({'15' if quick else '90'} s).",
    ]
    return out


def _speed_ratio(accuracy, solver_rows) -> list[str]:
    """Speed against the fastest peer of equal accuracy (accuracy suite's captures)."""
    if not accuracy:
        return []
    med = accuracy["median"]
    ours = {s: med.get((DEFAULT_REFINE, s), {}) for s in SCENES}
    peers = sorted({m for (m, _s) in med if _is_peer(m)})
    equal = [
        p
        for p in peers
        if all(
            med.get((p, s), {}).get("theta_rms_mrad", np.inf)
            <= EQUAL_ACCURACY * ours[s].get("theta_rms_mrad", np.nan)
            for s in SCENES
        )
    ]
    t_ours = _median(ours[s].get("seconds") for s in SCENES)
    out = ["## speed against the fastest peer of equal accuracy", ""]
    if equal:
        fastest = min(equal, key=lambda p: _median(med[(p, s)]["seconds"] for s in SCENES))
        t_peer = _median(med[(fastest, s)]["seconds"] for s in SCENES)
        out.append(
            f"The fastest peer within {EQUAL_ACCURACY}x of the refine's theta RMS is {fastest}: "
            f"{_fmt(t_peer, 2)} s against the refine's {_fmt(t_ours, 2)} s per capture."
        )
        return out
    timed = {p: _median(med[(p, s)].get("seconds") for s in SCENES) for p in peers}
    fastest = min(timed, key=timed.get)
    best = min(peers, key=lambda p: _median(med[(p, s)]["theta_rms_mrad"] for s in SCENES))
    acc = lambda p: _median(
        med[(p, s)]["theta_rms_mrad"] / ours[s]["theta_rms_mrad"] for s in SCENES
    )
    out.append(
        f"No peer comes within {EQUAL_ACCURACY}x of the refine's theta RMS on any scene, so there is no peer of "
        f"equal accuracy to race. Per capture (median over the accuracy suite) the refine takes "
        f"{_fmt(t_ours, 2)} s; the fastest peer, {fastest}, takes {_fmt(timed[fastest], 3)} s "
        f"({_fmt(t_ours / max(timed[fastest], 1e-9))}x faster) at {_fmt(acc(fastest))}x the refine's theta RMS"
        + (
            "; it is also the most accurate peer."
            if best == fastest
            else f"; the most accurate peer, {best}, takes {_fmt(timed[best], 2)} s at {_fmt(acc(best))}x its RMS."
        )
    )
    return out


def plot_cost(records, solver_rows, summary, out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scaled, full = summary["scaled"], summary["full"]
    fig, ax = plt.subplots(figsize=(9, 5.5))
    x = [r["duration_s"] for r in scaled]
    for st in PIPELINE:
        y = [_stage(r, st) for r in scaled]
        e = summary["exponents"].get(st)
        (line,) = ax.plot(
            x,
            [v if v else np.nan for v in y],
            "o-",
            label=f"{st} (exponent {_fmt(e, 2) if e else '-'})",
        )
        if full and _stage(full, st):
            ax.plot(
                [full["duration_s"]],
                [_stage(full, st)],
                "s",
                color=line.get_color(),
                mfc="none",
                ms=9,
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("capture length (s)")
    ax.set_ylabel("stage wall time (s)")
    ax.set_title(
        f"stage cost at {SCALED_BEAMS} beams per profile (open squares: 30 s at full resolution)"
    )
    ax.grid(which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "cost_stages.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 5.5))
    for m in methods_in(solver_rows):
        pts = [
            (r["profiles"], r["seconds"])
            for r in solver_rows
            if r["method"] == m and r.get("seconds")
        ]
        e = summary["solver_exponents"].get(m)
        ax.plot(
            [p[0] for p in pts],
            [p[1] for p in pts],
            "o-",
            label=f"{m} (exponent {_fmt(e, 2) if e else '-'})",
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("profiles")
    ax.set_ylabel("wall time (s)")
    ax.set_title("refine solver alone against the peers")
    ax.grid(which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "cost_solver.png", dpi=110)
    plt.close(fig)
