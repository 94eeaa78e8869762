"""Optional dependencies of the tests (the dev extra's clients and peers, Debian's CloudCompare and
PCL tools): how a test asks for one that may be absent.

Absent, the test skips, naming what to install, except where ``VILMA_REQUIRE_CLIENTS=1`` (CI,
which installs them all): there a missing dependency is a failure, never a silent skip.
``tests/conftest.py`` holds ``pytest.importorskip`` to the same rule.
"""

from __future__ import annotations

import os
from typing import NoReturn

import pytest

REQUIRE_ENV = "VILMA_REQUIRE_CLIENTS"


def required() -> bool:
    """Whether a missing optional dependency fails the test (CI) rather than skipping it."""
    return os.environ.get(REQUIRE_ENV) == "1"


def missing(what: str, how: str) -> NoReturn:
    """Skip (or, where required, fail) the running test: ``what`` is not installed."""
    message = f"{what} is not installed ({how})"
    if required():
        pytest.fail(f"optional dependency missing ({REQUIRE_ENV}=1): {message}", pytrace=False)
    pytest.skip(message)


# ---- pytest.importorskip under the same rule (hooks, imported by tests/conftest.py)

_IMPORTORSKIP = "could not import "  # how pytest.importorskip words its skip


def _fail_missing_import(report) -> None:
    if not (report.skipped and required()):
        return
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    if reason.removeprefix("Skipped: ").startswith(_IMPORTORSKIP):
        report.outcome = "failed"
        report.longrepr = f"optional dependency missing ({REQUIRE_ENV}=1): {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_missing_import(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    """A module-level ``pytest.importorskip`` skips the whole module at collection."""
    outcome = yield
    _fail_missing_import(outcome.get_result())
