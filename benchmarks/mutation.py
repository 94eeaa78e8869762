"""Mutation testing of the core: how much of what the core computes the tests actually guard.

    python -m benchmarks.mutation                   # every suite: run mutmut (resumes), report
    python -m benchmarks.mutation --suite estimate  # one suite
    python -m benchmarks.mutation --report          # report the last runs without running
    python -m benchmarks.mutation NAME...           # re-run these mutants (e.g. the survivors)

mutmut (https://github.com/boxed/mutmut, configured in pyproject.toml ``[tool.mutmut]``) copies
the package to ``mutants/``, makes every small change it knows to the core modules (an operator,
a constant, a comparison, an argument dropped: one *mutant* each) and runs the tests that cover
the changed function. A mutant that no test notices *survived*: a bug of that shape would pass CI.

One suite per module group, each against the tests that target it (``SUITES``), because a
survivor runs every selected test that covers its function: against the whole unit suite a
refine survivor costs ~30 s of tests and the core ~10 CPU-hours. Each suite runs in a copy of
the checkout (``.mutation/SUITE``) with its own ``[tool.mutmut]``; pyproject.toml's section is
the shared settings (and, for a bare ``mutmut run``, every core module against every unit test).

Every survivor must be accounted for: killed by a test, or argued equivalent in one line in
``benchmarks/mutation_equivalent/*.txt`` (``MUTANT: why no result can change``). The report
(``benchmarks/results/mutation.md`` and ``.json``) gives, per module, the mutants, the killed
ones, the argued ones and the score ``caught / (all - argued)`` (a timeout counts as caught: the
mutant hung the tests; a mutant the run has not reached counts against it), then every survivor
not argued, with its diff, and every argument. An argument naming a mutant that no longer
survives is listed as stale.
"""

from __future__ import annotations

import argparse
import fnmatch
import importlib.metadata
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EQUIVALENT_DIR = ROOT / "benchmarks" / "mutation_equivalent"
RESULTS = ROOT / "benchmarks" / "results"
CAUGHT = ("killed", "timeout")
NOT_RUN = "not checked"  # mutmut's status of a mutant the run has not reached (yet)
SUITES = {  # name: (modules mutated, the tests that target them)
    "estimate": (["vilma_opt/estimate.py"], ["tests/test_estimate.py"]),
    "reconstruct": (
        ["vilma_opt/reconstruct.py"],
        ["tests/test_reconstruct.py", "tests/robust/test_properties.py", "tests/test_model.py"],
    ),
    "filtering": (
        ["vilma_opt/filtering/outliers.py", "vilma_opt/filtering/moments.py"],
        ["tests/filtering"],
    ),
    "refine-observe": (["vilma_opt/refine/observe.py"], ["tests/refine"]),
    "refine": (
        [f"vilma_opt/refine/{m}.py" for m in ("api", "events", "problem", "solvers")],
        ["tests/refine"],
    ),
    "slope": (["vilma_opt/slope/*"], ["tests/slope"]),
}


def in_suite(mutant: str, suite: str) -> bool:
    """Whether a mutant's name (or a glob of names) falls in one of the suite's modules."""
    module = module_of(mutant)
    for path in SUITES[suite][0]:
        pattern = path.removesuffix(".py").replace("/", ".")
        if fnmatch.fnmatch(module, pattern) or module.startswith(pattern.rstrip("*")):
            return True
    return False


def suite_root(suite: str) -> Path:
    """The copy of the checkout a suite runs in (its mutmut state lives there)."""
    return ROOT / ".mutation" / suite


def prepare_suite(suite: str) -> Path:
    """Make or refresh the suite's copy: vilma_opt/, tests/, benchmarks/ and pyproject.toml, its
    ``[tool.mutmut]`` narrowed to the suite's modules and tests (mutmut re-runs what changed)."""
    root = suite_root(suite)
    modules, tests = SUITES[suite]
    root.mkdir(parents=True, exist_ok=True)
    for name in ("vilma_opt", "tests", "benchmarks"):
        shutil.copytree(
            ROOT / name,
            root / name,
            dirs_exist_ok=True,
            ignore=shutil.ignore_patterns("__pycache__"),
        )
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    text = re.sub(
        r"only_mutate = \[.*?\]", f"only_mutate = {json.dumps(modules)}", text, flags=re.S
    )
    text = re.sub(
        r"pytest_add_cli_args_test_selection = \[.*?\]",
        f"pytest_add_cli_args_test_selection = {json.dumps(tests)}",
        text,
        flags=re.S,
    )
    (root / "pyproject.toml").write_text(text, encoding="utf-8")
    return root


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


def _row(c: Counter) -> dict:
    """A report row from the counts of mutmut's statuses (and "mutants", "argued"); the score is
    caught / (mutants - argued), 1 when nothing is left to catch."""
    caught = sum(c[s] for s in CAUGHT)
    denominator = c["mutants"] - c["argued"]
    return {
        "mutants": c["mutants"],
        "killed": c["killed"],
        "timeout": c["timeout"],
        "survived": c["survived"],
        "no_tests": c["no tests"],
        "not_run": c[NOT_RUN],
        "other": c["mutants"] - caught - c["survived"] - c["no tests"] - c[NOT_RUN],
        "argued": c["argued"],
        "score": caught / denominator if denominator else 1.0,
    }


def summarise(status: dict[str, str], equivalent: dict[str, str]) -> dict:
    """Per-module counts and score, the unexplained survivors and the stale arguments."""
    modules: dict[str, Counter] = defaultdict(Counter)
    for name, st in status.items():
        c = modules[module_of(name)]
        c["mutants"] += 1
        c[st] += 1
        if st not in CAUGHT and name in equivalent:
            c["argued"] += 1
    unexplained = sorted(n for n, st in status.items() if _unexplained(n, st, equivalent))
    stale = sorted(n for n in equivalent if status.get(n) in CAUGHT or n not in status)
    return {
        "modules": {mod: _row(c) for mod, c in sorted(modules.items())},
        "total": _row(sum(modules.values(), Counter())),
        "unexplained": unexplained,
        "stale": stale,
    }


def _unexplained(name: str, status: str, equivalent: dict[str, str]) -> bool:
    """A mutant the run reached that no test caught and no argument explains."""
    return status not in CAUGHT + (NOT_RUN,) and name not in equivalent


def _mutmut_state(root: Path, equivalent: dict[str, str]) -> tuple[dict[str, str], dict[str, str]]:
    """``{mutant: status}`` of a suite's last run, and the diff of every survivor not argued."""
    if not (root / "mutants").is_dir():
        return {}, {}
    os.chdir(root)  # mutmut reads pyproject.toml and mutants/ from the working directory
    import mutmut.configuration
    from mutmut.mutation.data import SourceFileMutationData
    from mutmut.mutation.diff_apply import get_diff_for_mutant
    from mutmut.stats import status_by_exit_code
    from mutmut.utils.file_utils import walk_mutatable_files

    mutmut.configuration.reset_config()  # one process may read several suites
    status, diffs = {}, {}
    for path in walk_mutatable_files():
        m = SourceFileMutationData(path=path)
        m.load()
        for name, code in m.exit_code_by_key.items():
            status[name] = status_by_exit_code[code]
            if _unexplained(name, status[name], equivalent):
                diffs[name] = get_diff_for_mutant(name, path=path)
    os.chdir(ROOT)
    return status, diffs


def _changed_lines(diff: str) -> str:
    lines = [
        ln[1:].strip()
        for ln in diff.splitlines()
        if ln[:1] in "+-" and ln[:3] not in ("+++", "---")
    ]
    return "  →  ".join(lines) if len(lines) <= 2 else " / ".join(lines)


def _percent(score: float) -> str:
    """A score rounded down to 0.1 %: 100.0 % only when every mutant is caught or argued."""
    return f"{math.floor(1000 * score) / 10:.1f} %"


def write_report(
    summary: dict, diffs: dict[str, str], equivalent: dict[str, str], meta: dict
) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    t = summary["total"]
    lines = [
        "# Mutation testing of the core",
        "",
        f"`python -m benchmarks.mutation` (mutmut {meta['mutmut']}) on {meta['date']} (commit "
        f"{meta['commit']}); mutmut's time by suite on 2 cores: "
        + ", ".join(f"{k} {v / 60:.0f} min" for k, v in meta["run_s_by_suite"].items())
        + " (a suite never run has no rows). Modules and tests: `SUITES` in "
        "benchmarks/mutation.py. A mutant is caught when a test fails (or hangs: timeout); "
        "*argued* survivors are equivalent mutants, each with its one-line reason below; the "
        "score is caught / (mutants − argued).",
        "",
        "| module | mutants | killed | timeout | survived | no tests | not run | argued | score |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for mod, r in summary["modules"].items():
        lines.append(
            f"| `{mod}` | {r['mutants']} | {r['killed']} | {r['timeout']} | {r['survived']} | "
            f"{r['no_tests']} | {r['not_run']} | {r['argued']} | {_percent(r['score'])} |"
        )
    lines.append(
        f"| **all** | {t['mutants']} | {t['killed']} | {t['timeout']} | {t['survived']} | "
        f"{t['no_tests']} | {t['not_run']} | {t['argued']} | **{_percent(t['score'])}** |"
    )
    lines += ["", f"## Survivors not accounted for ({len(summary['unexplained'])})", ""]
    lines += [f"- `{n}`: `{_changed_lines(diffs[n])}`" for n in summary["unexplained"]]
    if summary["stale"]:
        lines += ["", f"## Stale arguments ({len(summary['stale'])}): no longer survivors", ""]
        lines += [f"- `{n}`" for n in summary["stale"]]
    lines += ["", "## Argued equivalent", ""]
    lines += [f"- `{n}`: {r}" for n, r in sorted(equivalent.items()) if n not in summary["stale"]]
    (RESULTS / "mutation.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    payload = meta | summary | {"diffs": diffs}
    (RESULTS / "mutation.json").write_text(json.dumps(payload, indent=1) + "\n", encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report", action="store_true", help="report the last run, do not run")
    ap.add_argument(
        "--suite", choices=sorted(SUITES), action="append", help="suites to run (default: all)"
    )
    ap.add_argument("--max-children", type=int, default=os.cpu_count() or 1)
    ap.add_argument("mutants", nargs="*", help="only these mutants (mutmut's names or globs)")
    args = ap.parse_args(argv)

    previous = RESULTS / "mutation.json"
    run_s = dict.fromkeys(SUITES, 0.0)
    if previous.is_file():  # each suite's mutmut time so far (its runs resume), not the report's
        earlier = json.loads(previous.read_text(encoding="utf-8")).get("run_s_by_suite", {})
        run_s |= {k: v for k, v in earlier.items() if k in SUITES}
    for suite in [] if args.report else args.suite or list(SUITES):
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "mutmut", "run", "--max-children", str(args.max_children)]
        names = [n for n in args.mutants if in_suite(n, suite)]
        if args.mutants and not names:
            continue
        subprocess.run([*cmd, *names], cwd=prepare_suite(suite), check=True)
        run_s[suite] = run_s.get(suite, 0.0) + time.perf_counter() - t0
    equivalent = read_equivalents()
    status, diffs = {}, {}
    for suite in SUITES:
        suite_status, suite_diffs = _mutmut_state(suite_root(suite), equivalent)
        status |= suite_status
        diffs |= suite_diffs
    summary = summarise(status, equivalent)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    meta = {
        "mutmut": importlib.metadata.version("mutmut"),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": commit,
        "run_s_by_suite": run_s,
    }
    write_report(summary, diffs, equivalent, meta)
    t = summary["total"]
    print(
        f"{t['mutants']} mutants: score {_percent(t['score'])}, "
        f"{len(summary['unexplained'])} survivors not accounted for -> {RESULTS / 'mutation.md'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
