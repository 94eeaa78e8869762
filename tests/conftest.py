"""Shared fixtures: small captures and clouds (their factories live in :mod:`vilma_opt.testing`)."""

from __future__ import annotations

import pytest
from hypothesis import settings

# Property tests are reproducible: the same examples on every run and in CI.
settings.register_profile("vilma", derandomize=True, deadline=None)
settings.load_profile("vilma")

from vilma_opt.model import Capture, Cloud
from vilma_opt.testing.random_data import make_cloud, make_grid_capture


@pytest.fixture
def grid_capture() -> Capture:
    return make_grid_capture()


@pytest.fixture
def cloud() -> Cloud:
    return make_cloud()
