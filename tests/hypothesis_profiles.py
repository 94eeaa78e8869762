"""The suite's hypothesis profiles, chosen by ``VILMA_HYPOTHESIS_PROFILE`` (loaded by
``tests/conftest.py``).

``vilma`` (the default, CI's default job): derandomized, the same examples on every run, so a
red suite is reproducible. ``randomized`` (CI's slow job): new examples on every run, five times as
many, and the blob that replays a failure (``@reproduce_failure``) printed with it. A test that
sets its own ``max_examples`` writes it as ``examples(n)`` so that it scales with the profile.
"""

from __future__ import annotations

import os

from hypothesis import settings

PROFILE_ENV = "VILMA_HYPOTHESIS_PROFILE"
_DEFAULT = settings.get_profile("default").max_examples

settings.register_profile("vilma", derandomize=True, deadline=None)
settings.register_profile(
    "randomized", derandomize=False, max_examples=5 * _DEFAULT, deadline=None, print_blob=True
)


def load() -> None:
    settings.load_profile(os.environ.get(PROFILE_ENV, "vilma"))


def examples(n: int) -> int:
    """``n`` examples under the default profile, scaled as the loaded profile's ``max_examples``
    (five times under ``randomized``)."""
    return max(1, n * settings().max_examples // _DEFAULT)
