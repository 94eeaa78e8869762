"""The hypothesis profiles (tests/hypothesis_profiles.py): by default derandomized with the
counts the tests state; under ``VILMA_HYPOTHESIS_PROFILE=randomized`` (CI's slow job) randomized,
with five times the examples even where a test sets its own ``max_examples``."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CONFTEST = "from tests import hypothesis_profiles\n\nhypothesis_profiles.load()\n"
TEST = '''
from hypothesis import given, settings, strategies as st

from tests.hypothesis_profiles import examples

CALLS = []


@settings(max_examples=examples(7))
@given(st.integers())
def test_count(x):
    CALLS.append(x)


def test_report():
    print(f"calls={len(CALLS)} derandomize={settings().derandomize}")
'''


def _run(tmp_path: Path, profile: str | None) -> tuple[int, bool]:
    (tmp_path / "conftest.py").write_text(CONFTEST)
    (tmp_path / "test_profile.py").write_text(TEST)
    env = {k: v for k, v in os.environ.items() if k != "VILMA_HYPOTHESIS_PROFILE"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    if profile is not None:
        env["VILMA_HYPOTHESIS_PROFILE"] = profile
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "-s", str(tmp_path)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    found = re.search(r"calls=(\d+) derandomize=(True|False)", done.stdout)
    assert found, done.stdout + done.stderr
    return int(found.group(1)), found.group(2) == "True"


@pytest.mark.parametrize(
    ("profile", "calls", "derandomized"), [(None, 7, True), ("randomized", 35, False)]
)
def test_profile_sets_examples_and_randomness(tmp_path, profile, calls, derandomized):
    assert _run(tmp_path, profile) == (calls, derandomized)
