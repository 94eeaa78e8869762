"""Shared fixtures: small captures and clouds (their factories live in :mod:`vilma_opt.testing`)."""

from __future__ import annotations

import pytest

from vilma_opt.model import Capture, Cloud
from vilma_opt.testing.random_data import make_cloud, make_grid_capture

from . import hypothesis_profiles

# A test skipped for a missing optional dependency fails where VILMA_REQUIRE_CLIENTS=1 (CI).
from .optional import pytest_make_collect_report, pytest_runtest_makereport  # noqa: F401

# Property tests are reproducible by default (VILMA_HYPOTHESIS_PROFILE=randomized in CI's slow job).
hypothesis_profiles.load()


@pytest.fixture
def grid_capture() -> Capture:
    return make_grid_capture()


@pytest.fixture
def cloud() -> Cloud:
    return make_cloud()


@pytest.fixture(scope="session")
def comparison():
    """(cloud points, Comparison): a synthetic car park against its resurvey, moved
    (vilma_opt.testing.compare_scene; M3C2 off): pillar pairs, drift, distances."""
    from vilma_opt.compare import compare_clouds
    from vilma_opt.compare.geometry import apply_transform
    from vilma_opt.config import CompareConfig
    from vilma_opt.testing import compare_scene as scene

    cloud = scene.carpark(seed=1)
    reference = apply_transform(scene.rigid(35.0, 0.2, (12.0, -5.0, 1.5)), scene.carpark(seed=2))
    result = compare_clouds(
        Cloud.from_points(cloud), Cloud.from_points(reference), CompareConfig(m3c2=False)
    )
    return cloud, result
