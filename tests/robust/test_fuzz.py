"""The seeded fuzz run (``python -m tests.robust.fuzz``) as tests: a few cases per format by
default, a longer run with ``pytest -m slow``. A failure names the seed and case to replay."""

from __future__ import annotations

import numpy as np
import pytest

from .corpus import FORMATS, e57_crc_kept, e57_logical, e57_physical, mutate_sample
from .fuzz import main, run_fuzz

FAST_CASES_PER_FORMAT = 6


def _assert_clean(report):
    assert not report.failures, "\n".join(str(f) for f in report.failures) + "\n" + report.summary()
    assert sum(report.outcomes.values()) == len(report.cases)


def test_fuzz_every_format_a_few_seeded_cases():
    report = run_fuzz(seed=20240, cases=FAST_CASES_PER_FORMAT * len(FORMATS))
    _assert_clean(report)
    assert set(report.by_format) == set(FORMATS)
    assert report.outcomes["input-error"] > 0


@pytest.mark.slow
def test_fuzz_long_run():
    report = run_fuzz(seed=123, cases=50 * len(FORMATS))
    _assert_clean(report)


@pytest.mark.slow
def test_fuzz_e57_with_checksums_recomputed():
    """Damage behind valid page CRCs reaches libE57's parsers and decoders themselves."""
    report = run_fuzz(seed=57, cases=400, formats=("e57", "e57-cloud"))
    _assert_clean(report)


def test_cases_are_reproducible(tmp_path, samples):
    """The same (seed, case) damages the file the same way."""
    sample = samples["las"]
    a = mutate_sample(sample, tmp_path / "a", np.random.default_rng([5, 9]))
    b = mutate_sample(sample, tmp_path / "b", np.random.default_rng([5, 9]))
    assert a[1] == b[1]
    assert (tmp_path / "a" / sample.mutable[0]).read_bytes() == (
        tmp_path / "b" / sample.mutable[0]
    ).read_bytes()


def test_e57_repaging_keeps_a_valid_file_valid(samples):
    data = (samples["e57"].root).read_bytes()
    assert e57_physical(e57_logical(data)) == data
    damaged, what = e57_crc_kept(data, np.random.default_rng(3), b"")
    assert "CRCs recomputed" in what and len(damaged) == len(data)


def test_replay_one_case_from_the_command_line(capsys):
    assert main(["--seed", "7", "--case", "3", "--format", "npz"]) == 0
    out = capsys.readouterr().out
    assert "case 3 format=npz" in out and "1 cases" in out
