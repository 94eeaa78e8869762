"""The missing-optional-dependency rule (tests/optional.py): a skip where a developer lacks a
client or peer, a failure where ``VILMA_REQUIRE_CLIENTS=1`` (CI), for ``missing`` and for
``pytest.importorskip`` in a test or at module level; other skips stay skips."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree

ROOT = Path(__file__).resolve().parents[1]

FILES = {
    "conftest.py": "from tests.optional import pytest_make_collect_report, "
    "pytest_runtest_makereport  # noqa: F401\n",
    "test_in_body.py": "import pytest\n\ndef test_a():\n"
    "    pytest.importorskip('vilma_no_such_module')\n",
    "test_module_level.py": "import pytest\n\npytest.importorskip('vilma_no_such_module')\n\n"
    "def test_b():\n    pass\n",
    "test_missing.py": "from tests.optional import missing\n\ndef test_c():\n"
    "    missing('the frobnicator', 'apt-get install frobnicator')\n",
    "test_other_skip.py": "import pytest\n\ndef test_d():\n    pytest.skip('no /dev/zero')\n",
}


def _outcomes(tmp_path: Path, require: str | None) -> dict[str, str]:
    for name, text in FILES.items():
        (tmp_path / name).write_text(text)
    env = {k: v for k, v in os.environ.items() if k != "VILMA_REQUIRE_CLIENTS"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    if require is not None:
        env["VILMA_REQUIRE_CLIENTS"] = require
    report = tmp_path / "report.xml"
    subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q",
         "--continue-on-collection-errors", f"--junitxml={report}", str(tmp_path)],
        cwd=tmp_path, env=env, capture_output=True, timeout=120, check=False,
    )  # fmt: skip
    # a test's outcome: its junit <testcase>'s child (none when it passed); a module that
    # fails to collect is a <testcase> named after the module
    return {
        (case.get("classname") or case.get("name")): next((c.tag for c in case), "passed")
        for case in ElementTree.parse(report).iter("testcase")
    }


def test_missing_dependencies_skip_for_a_developer(tmp_path):
    assert _outcomes(tmp_path, None) == {
        "test_in_body": "skipped",
        "test_module_level": "skipped",
        "test_missing": "skipped",
        "test_other_skip": "skipped",
    }


def test_missing_dependencies_fail_in_ci(tmp_path):
    assert _outcomes(tmp_path, "1") == {
        "test_in_body": "failure",
        "test_module_level": "error",  # a module that cannot be collected
        "test_missing": "failure",
        "test_other_skip": "skipped",  # not a missing dependency
    }
