"""The benchmark suite: heuristic versus optimised theta against the peers, and what every stage costs.

    python -m benchmarks.run            # full: about 30-40 min on a 2-core machine
    python -m benchmarks.run --quick    # a few minutes: one seed, short captures, small sizes
    vilma-opt bench [--quick]           # the same, from the CLI

Writes ``benchmarks/results/accuracy.md`` and ``cost.md`` (tables), ``accuracy.json`` and
``cost.json`` (every measurement), and the PNG plots beside them, each stamped with the machine,
the package versions and the date. Everything is seeded (``--seed``): the same seed gives the
same captures, the same synthetic problems and the same subsets. Not part of the test run.

Suites: ``accuracy`` (``benchmarks/accuracy.py``: every theta method on the same simulated
captures; the refine runs go through ``vilma_opt.run.batch`` on a local Dask cluster), ``stress``
(``benchmarks/stress.py``: 200 random captures with real-scanner noise, reported as
distributions: median, p95, worst, share over 2 mrad; and 30 sloped ones through ``--model
slope-heading`` too; 40 and 10 with ``--quick``), ``stages`` and
``solver`` (``benchmarks/cost.py``: every pipeline stage at 30 s, 10 min and 1 h, and the refine
solver alone against the peers from 10^3 to 3*10^5 profiles).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import accuracy, cost, report, stress

HERE = Path(__file__).resolve().parent

SUITES = ("accuracy", "stress", "stages", "solver")


def log(message: str) -> None:
    print(message, flush=True)


def run_accuracy(args) -> tuple[list, dict | None]:
    """Simulate the captures, refine them with every variant as one ``vilma_opt.run.batch`` run, score:
    all three on one local Dask cluster of ``--jobs`` worker processes."""
    from vilma_opt.run.cluster import batch_client

    cases = accuracy.cases(quick=args.quick, seed=args.seed)
    example = next(i for i, c in enumerate(cases) if c.scene_label == "car park, sloped")
    log(f"accuracy: {len(cases)} captures on {args.jobs} Dask worker(s)")
    rows, examples = [], None
    with (
        tempfile.TemporaryDirectory(prefix="vilma-accuracy-") as tmp,
        batch_client(workers=args.jobs) as client,
    ):
        t0 = time.perf_counter()
        captures = client.gather(client.map(accuracy.prepare_case, cases, folder=tmp, pure=False))
        log(f"  simulated {len(cases)} captures in {time.perf_counter() - t0:.0f} s")
        t0 = time.perf_counter()
        refined = accuracy.refine_all(cases, captures, tmp, client, log=log)
        log(
            f"  refined them with {len(accuracy.REFINE_VARIANTS)} variants in {time.perf_counter() - t0:.0f} s"
        )
        futures = [
            client.submit(
                accuracy.score_case, c, tmp, refined[i], keep_series=(i == example), pure=False
            )
            for i, c in enumerate(cases)
        ]
        for i, (case, fut) in enumerate(zip(cases, futures)):
            out = fut.result()
            rows.extend(out["rows"])
            if out["series"]:
                examples = {
                    "title": f"{case.scene_label}, {case.duration_s:g} s, {1e3 * case.noise_m:g} mm noise, "
                    f"seed {case.seed}",
                    "series": out["series"],
                }
            best = {r["method"]: r.get("theta_rms_mrad") for r in out["rows"]}
            log(
                f"  [{i + 1}/{len(cases)}] {case.scene_label}, {1e3 * case.noise_m:g} mm, seed {case.seed}, "
                f"{case.duration_s:g} s: paper {best.get(accuracy.PAPER, float('nan')):.1f} mrad, refine "
                f"{best.get(report.DEFAULT_REFINE, float('nan')):.2f} mrad"
            )
    return rows, examples


def run_stages(args) -> list:
    records = []
    with tempfile.TemporaryDirectory(prefix="vilma-bench-") as tmp:
        for k, length in enumerate(cost.lengths(quick=args.quick)):
            log(f"stages: {length.label} at {length.beams} beams")
            records.append(cost.run_stages(length, Path(tmp) / f"len{k}", seed=args.seed, log=log))
    return records


def run_solver(args) -> list:
    sizes = [1000, 3000, 10000, 30000] if args.quick else [1000, 3000, 10000, 30000, 100000, 300000]
    log(f"solver: {', '.join(f'{n:,}' for n in sizes)} profiles")
    cost.run_solver_scaling(
        [300], cap_s=1e9, seed=args.seed, log=lambda _m: None
    )  # imports, JIT, first calls
    return cost.run_solver_scaling(
        sizes, cap_s=15.0 if args.quick else 90.0, seed=args.seed, log=log
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="One seed, short captures, small sizes (minutes)."
    )
    parser.add_argument("--seed", type=int, default=0, help="Seed of every capture and problem.")
    parser.add_argument(
        "--jobs", type=int, default=2, help="Worker processes for the accuracy suite."
    )
    parser.add_argument(
        "--only", choices=SUITES, action="append", help="Run only this suite (repeatable)."
    )
    parser.add_argument("--out", type=Path, default=HERE / "results", help="Results folder.")
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="Rebuild the tables and plots from the JSON files.",
    )
    args = parser.parse_args(argv)
    suites = args.only or list(SUITES)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        return rebuild_reports(args.out, quick=args.quick)
    info = report.machine()
    command = (
        "python -m benchmarks.run"
        + (" --quick" if args.quick else "")
        + (f" --seed {args.seed}" if args.seed else "")
    )
    start = time.perf_counter()
    acc_summary = None
    if "accuracy" in suites:
        rows, examples = run_accuracy(args)
        acc_summary = report.accuracy_summary(rows)
        header = report.machine_lines(info, command=command, seconds=time.perf_counter() - start)
        (args.out / "accuracy.json").write_text(
            json.dumps({"machine": info, "header": header, "rows": rows}, indent=1, default=str)
        )
        (args.out / "accuracy.md").write_text(
            report.accuracy_markdown(rows, acc_summary, header, quick=args.quick)
        )
        report.plot_accuracy(rows, acc_summary, examples, args.out)
    elif (args.out / "accuracy.json").exists():
        acc_summary = report.accuracy_summary(
            json.loads((args.out / "accuracy.json").read_text())["rows"]
        )
    if "stress" in suites:
        n, n_slope = (40, 10) if args.quick else (200, 30)
        log(
            f"stress: {n} random captures, and {n_slope} sloped ones with --model slope-heading, on {args.jobs} processes"
        )
        stress.main(
            [
                "--captures",
                str(n),
                "--seed",
                str(args.seed),
                "--jobs",
                str(args.jobs),
                "--out",
                str(args.out / "stress"),
            ]
        )
        stress.main(
            [
                "--captures",
                str(n_slope),
                "--floor",
                "sloped",
                "--seed",
                str(args.seed + 1000),
                "--jobs",
                str(args.jobs),
                "--slope",
                "--out",
                str(args.out / "stress_slope"),
            ]
        )
    if "stages" in suites or "solver" in suites:
        t0 = time.perf_counter()
        old = _previous_cost(args.out)
        records = run_stages(args) if "stages" in suites else old.get("stages", [])
        solver_rows = run_solver(args) if "solver" in suites else old.get("solver", [])
        summary = report.cost_summary(records, solver_rows)
        header = report.machine_lines(info, command=command, seconds=time.perf_counter() - t0)
        (args.out / "cost.json").write_text(
            json.dumps(
                {"machine": info, "header": header, "stages": records, "solver": solver_rows},
                indent=1,
                default=str,
            )
        )
        (args.out / "cost.md").write_text(
            report.cost_markdown(
                records, solver_rows, summary, header, acc_summary, quick=args.quick
            )
        )
        report.plot_cost(records, solver_rows, summary, args.out)
    log(f"done in {(time.perf_counter() - start) / 60:.1f} min -> {args.out}")
    return 0


def rebuild_reports(out: Path, *, quick: bool) -> int:
    """Tables and plots again from accuracy.json and cost.json (the example plot needs a run)."""
    acc_summary = None
    if (out / "accuracy.json").exists():
        data = json.loads((out / "accuracy.json").read_text())
        acc_summary = report.accuracy_summary(data["rows"])
        header = data.get("header") or _old_header(out / "accuracy.md")
        (out / "accuracy.md").write_text(
            report.accuracy_markdown(data["rows"], acc_summary, header, quick=quick)
        )
        report.plot_accuracy(data["rows"], acc_summary, None, out)
    if (out / "cost.json").exists():
        data = json.loads((out / "cost.json").read_text())
        summary = report.cost_summary(data["stages"], data["solver"])
        header = data.get("header") or _old_header(out / "cost.md")
        (out / "cost.md").write_text(
            report.cost_markdown(
                data["stages"], data["solver"], summary, header, acc_summary, quick=quick
            )
        )
        report.plot_cost(data["stages"], data["solver"], summary, out)
    log(f"tables and plots rebuilt in {out}")
    return 0


def _old_header(md: Path) -> list[str]:
    """The machine lines of a table written before the JSON kept them (lines 3-5)."""
    return md.read_text().splitlines()[2:5] if md.exists() else ["(machine unknown)"]


def _previous_cost(out: Path) -> dict:
    path = out / "cost.json"
    return json.loads(path.read_text()) if path.exists() else {}


if __name__ == "__main__":
    sys.exit(main())
