"""Mutation testing of the core: how much of what the core computes the tests actually guard.

    python -m benchmarks.mutation            # run mutmut (resumes; only changed code re-runs), report
    python -m benchmarks.mutation --report   # report the last run without running

mutmut (https://github.com/boxed/mutmut, configured in pyproject.toml ``[tool.mutmut]``) copies
the package to ``mutants/``, makes every small change it knows to the core modules (an operator,
a constant, a comparison, an argument dropped: one *mutant* each) and runs the tests that cover
the changed function. A mutant that no test notices *survived*: a bug of that shape would pass CI.

Every survivor must be accounted for: killed by a test, or argued equivalent in one line in
``benchmarks/mutation_equivalent/*.txt`` (``MUTANT: why no result can change``). The report
(``benchmarks/results/mutation.md`` and ``.json``) gives, per module, the mutants, the killed
ones, the argued ones and the score ``caught / (all - argued)`` (a timeout counts as caught: the
mutant hung the tests), then every survivor not argued, with its diff, and every argument. An
argument naming a mutant that no longer survives is listed as stale.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EQUIVALENT_DIR = ROOT / "benchmarks" / "mutation_equivalent"
RESULTS = ROOT / "benchmarks" / "results"
CAUGHT = ("killed", "timeout")


def module_of(mutant: str) -> str:
    """``vilma_opt.refine.observe.x_floor__mutmut_3`` -> ``vilma_opt.refine.observe``."""
    return mutant.split(".x_")[0].split(".xǁ")[0]


def read_equivalents(folder: Path = EQUIVALENT_DIR) -> dict[str, str]:
    """``{mutant: reason}`` from every ``*.txt`` of ``folder`` (``#`` starts a comment line)."""
    out: dict[str, str] = {}
    for path in sorted(folder.glob("*.txt")):
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            name, sep, reason = line.partition(":")
            if not sep or not reason.strip():
                raise ValueError(f"{path}:{n}: expected 'MUTANT: reason', got {line!r}")
            if name.strip() in out:
                raise ValueError(f"{path}:{n}: {name.strip()} argued twice")
            out[name.strip()] = reason.strip()
    return out


def summarise(status: dict[str, str], equivalent: dict[str, str]) -> dict:
    """Per-module counts and score, the unexplained survivors and the stale arguments."""
    modules: dict[str, Counter] = defaultdict(Counter)
    for name, st in status.items():
        c = modules[module_of(name)]
        c["mutants"] += 1
        c[st] += 1
        if st not in CAUGHT and name in equivalent:
            c["argued"] += 1
    rows = {}
    for mod, c in sorted(modules.items()):
        caught = sum(c[s] for s in CAUGHT)
        denominator = c["mutants"] - c["argued"]
        rows[mod] = {
            "mutants": c["mutants"],
            "killed": c["killed"],
            "timeout": c["timeout"],
            "survived": c["survived"],
            "no_tests": c["no tests"],
            "other": c["mutants"] - caught - c["survived"] - c["no tests"],
            "argued": c["argued"],
            "score": caught / denominator if denominator else 1.0,
        }
    total = Counter()
    for r in rows.values():
        total.update({k: v for k, v in r.items() if k != "score"})
    caught = total["killed"] + total["timeout"]
    denominator = total["mutants"] - total["argued"]
    unexplained = sorted(n for n, st in status.items() if st not in CAUGHT and n not in equivalent)
    stale = sorted(n for n in equivalent if status.get(n) in CAUGHT or n not in status)
    return {
        "modules": rows,
        "total": dict(total) | {"score": caught / denominator if denominator else 1.0},
        "unexplained": unexplained,
        "stale": stale,
    }


def _mutmut_state() -> tuple[dict[str, str], callable]:
    """``{mutant: status}`` of the last run, and a function giving a mutant's diff."""
    os.chdir(ROOT)  # mutmut reads pyproject.toml and mutants/ from the working directory
    from mutmut.mutation.data import SourceFileMutationData
    from mutmut.mutation.diff_apply import get_diff_for_mutant
    from mutmut.stats import status_by_exit_code
    from mutmut.utils.file_utils import walk_mutatable_files

    status = {}
    for path in walk_mutatable_files():
        m = SourceFileMutationData(path=path)
        m.load()
        for name, code in m.exit_code_by_key.items():
            status[name] = status_by_exit_code[code]
    return status, get_diff_for_mutant


def _changed_lines(diff: str) -> str:
    lines = [ln[1:].strip() for ln in diff.splitlines() if ln[:1] in "+-" and ln[:3] not in ("+++", "---")]
    return "  →  ".join(lines) if len(lines) <= 2 else " / ".join(lines)


def write_report(summary: dict, diffs: dict[str, str], equivalent: dict[str, str], meta: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    t = summary["total"]
    lines = [
        "# Mutation testing of the core",
        "",
        f"`python -m benchmarks.mutation` (mutmut {meta['mutmut']}) on {meta['date']} (commit "
        f"{meta['commit']}), {meta['run_s'] / 60:.0f} min of mutmut on 2 cores. Modules and tests: "
        "pyproject.toml `[tool.mutmut]`. A mutant is caught when a test fails (or hangs: timeout); "
        "*argued* survivors are equivalent mutants, each with its one-line reason below; the score "
        "is caught / (mutants − argued).",
        "",
        "| module | mutants | killed | timeout | survived | no tests | argued | score |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for mod, r in summary["modules"].items():
        lines.append(
            f"| `{mod}` | {r['mutants']} | {r['killed']} | {r['timeout']} | {r['survived']} | "
            f"{r['no_tests']} | {r['argued']} | {100 * r['score']:.1f} % |"
        )
    lines.append(
        f"| **all** | {t['mutants']} | {t['killed']} | {t['timeout']} | {t['survived']} | "
        f"{t['no_tests']} | {t['argued']} | **{100 * t['score']:.1f} %** |"
    )
    lines += ["", f"## Survivors not accounted for ({len(summary['unexplained'])})", ""]
    lines += [f"- `{n}`: `{_changed_lines(diffs.get(n, ''))}`" for n in summary["unexplained"]]
    if summary["stale"]:
        lines += ["", f"## Stale arguments ({len(summary['stale'])}): no longer survivors", ""]
        lines += [f"- `{n}`" for n in summary["stale"]]
    lines += ["", "## Argued equivalent", ""]
    lines += [f"- `{n}`: {r}" for n, r in sorted(equivalent.items()) if n not in summary["stale"]]
    (RESULTS / "mutation.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    payload = meta | summary | {"diffs": {n: diffs.get(n, "") for n in summary["unexplained"]}}
    (RESULTS / "mutation.json").write_text(json.dumps(payload, indent=1) + "\n", encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report", action="store_true", help="report the last run, do not run")
    ap.add_argument("--max-children", type=int, default=os.cpu_count() or 1)
    ap.add_argument("mutants", nargs="*", help="only these mutants (mutmut's names or globs)")
    args = ap.parse_args(argv)


    t0 = time.perf_counter()
    if not args.report:
        cmd = [sys.executable, "-m", "mutmut", "run", "--max-children", str(args.max_children)]
        subprocess.run([*cmd, *args.mutants], cwd=ROOT, check=True)
    run_s = time.perf_counter() - t0
    if args.report and (RESULTS / "mutation.json").is_file():  # the run's time, not the report's
        run_s = json.loads((RESULTS / "mutation.json").read_text(encoding="utf-8"))["run_s"]
    status, diff_of = _mutmut_state()
    equivalent = read_equivalents()
    summary = summarise(status, equivalent)
    diffs = {n: diff_of(n) for n in summary["unexplained"]}
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    meta = {
        "mutmut": importlib.metadata.version("mutmut"),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": commit,
        "run_s": run_s,
    }
    write_report(summary, diffs, equivalent, meta)
    t = summary["total"]
    print(
        f"{t['mutants']} mutants: score {100 * t['score']:.1f} %, "
        f"{len(summary['unexplained'])} survivors not accounted for -> {RESULTS / 'mutation.md'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
