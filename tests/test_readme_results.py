"""The README's measured tables equal the benchmark results they quote.

A table in README.md that reports measurements is preceded by a comment naming the files it comes
from, ``<!-- results: benchmarks/results/a.md benchmarks/results/a.json -->``. Every number in
such a table's cells (the first column, which names the row, aside) must be a number of those
files as the README rounds it (``87`` matches ``87.3``, ``1:52,489`` matches ``52489``), or
the same in thousands, millions, billions or minutes (``1.17 G`` points, ``2.83 km``, ``25 min``
match 1165895079, 2830.37 and 1514 s). A README
number that no result holds (a table edited by hand, or a benchmark re-run whose numbers moved)
fails here, with the table's line and the number.

Rows whose first cell says ``target`` hold the issue's targets, not results, and are skipped.
"""

from __future__ import annotations

import re
from decimal import ROUND_HALF_EVEN, ROUND_HALF_UP, Decimal
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
_SOURCE = re.compile(r"<!--\s*results:\s*(.+?)\s*-->")
_NUMBER = re.compile(r"(?<![\w.])-?\d{1,3}(?:,\d{3})+(?:\.\d+)?(?![\w])|(?<![\w.,])-?\d+(?:\.\d+)?")


def _numbers(text: str) -> list[str]:
    """The numbers written in ``text``, thousands separators removed (``1:52,489`` -> 1, 52489)."""
    return [m.group(0).replace(",", "") for m in _NUMBER.finditer(text)]


def readme_tables(text: str) -> list[tuple[int, list[Path], list[list[str]]]]:
    """(line of the header, source files, body rows as cells) of every table with a source."""
    lines = text.splitlines()
    tables = []
    sources: list[Path] | None = None
    i = 0
    while i < len(lines):
        line = lines[i]
        match = _SOURCE.search(line)
        if match:
            sources = [ROOT / p for p in match.group(1).split()]
        elif line.startswith("|") and sources is not None:
            start = i
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(lines[i])
                i += 1
            body = [_cells(r) for r in rows[2:]]  # header and |---| aside
            tables.append((start + 1, sources, body))
            sources = None
            continue
        elif line.startswith("#"):
            sources = None  # a source names the next table of its own section only
        i += 1
    return tables


def _cells(row: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", row.strip().strip("|"))]


def _matches(written: str, values: list[Decimal]) -> bool:
    """True when some result value, rounded as the README writes ``written``, equals it."""
    target = Decimal(written)
    quantum = Decimal(1).scaleb(target.as_tuple().exponent)
    for v in values:
        for mode in (ROUND_HALF_UP, ROUND_HALF_EVEN):
            if v.quantize(quantum, rounding=mode) == target:
                return True

    return False


_UNITS = (Decimal(1), Decimal(1000), Decimal(10**6), Decimal(10**9), Decimal(60))


def _result_values(paths: list[Path]) -> list[Decimal]:
    """Every number of the result files, also in thousands, millions, billions and minutes."""
    values = []
    for p in paths:
        for n in _numbers(p.read_text(encoding="utf-8")):
            values.extend(Decimal(n) / unit for unit in _UNITS)
    return values


def test_results_tables_are_annotated():
    """The README quotes its benchmark results in tables that name their source (at least the
    accuracy, robust-theta, slope, calibration, long-capture and cost tables)."""
    tables = readme_tables(README.read_text(encoding="utf-8"))
    assert len(tables) >= 6, [t[0] for t in tables]
    for line, sources, body in tables:
        assert body, f"README.md:{line}: an annotated table without rows"
        for p in sources:
            assert p.is_file(), f"README.md:{line}: the source {p.relative_to(ROOT)} does not exist"


@pytest.mark.parametrize(
    "table", readme_tables(README.read_text(encoding="utf-8")), ids=lambda t: f"line{t[0]}"
)
def test_readme_table_numbers_are_the_results(table):
    line, sources, body = table
    values = _result_values(sources)
    missing = []
    for row in body:
        if "target" in row[0].lower():
            continue
        for cell in row[1:]:
            for n in _numbers(cell):
                if not _matches(n, values):
                    missing.append(f"{n} (row {row[0][:40]!r})")
    names = ", ".join(p.name for p in sources)
    assert not missing, f"README.md:{line}: numbers not in {names}: " + "; ".join(missing)


def test_the_check_catches_a_number_that_no_result_holds(tmp_path):
    """The comparison itself: a table quoting 87 from a result of 87.3 passes, 88 does not, and a
    thousands separator is read as one number."""
    result = tmp_path / "r.md"
    result.write_text("| a | 87.3 / 219.6 | 1:52489 |\n", encoding="utf-8")
    values = _result_values([result])
    assert _matches("87", values) and _matches("220", values) and _matches("52489", values)
    assert not _matches("88", values) and not _matches("87.4", values)
    assert _matches("52.5", values)  # 52489 in thousands
    assert not _matches("53", values)
    assert _numbers("1:52,489 / 0.5") == ["1", "52489", "0.5"]
