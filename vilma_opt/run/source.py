"""A command's capture: opened, its time base checked, and watched for replacement.

``refine``, ``estimate`` and ``reconstruct`` open their capture here, so each refuses a capture
whose profile times are in the wrong unit before any work, and each notices a capture replaced
while it runs (:mod:`vilma_opt.io.fingerprint`) before it reads it again or publishes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import DeviceConfig, VilmaConfig
from ..errors import InputFileError
from ..io import open_source
from ..io.fingerprint import Fingerprint
from ..model import CaptureSource

# Real captures keep within a few per cent of the device's rate; a factor of two leaves room
# for a scanner set to half rate and for dropped profiles, while a unit error (x1000) is far off.
RATE_TOLERANCE = 2.0

# Time units a capture's times may have been written in by mistake, with their factor to seconds.
_UNIT_HINTS = (("milliseconds", 1e-3), ("microseconds", 1e-6), ("nanoseconds", 1e-9))


@dataclass(frozen=True, eq=False)
class WatchedCapture:
    """An opened capture and its fingerprint when it was opened."""

    source: CaptureSource
    fingerprint: Fingerprint

    def check_unchanged(self) -> None:
        """Raise :class:`InputFileError` if the file is no longer the one opened."""
        self.fingerprint.check()


def open_capture(path: str | Path, config: VilmaConfig) -> WatchedCapture:
    """Open ``path`` (:func:`~vilma_opt.io.open_source`), fingerprinted before it is read, and
    refuse it if its profile rate is far from the device's (:func:`check_profile_rate`)."""
    fingerprint = Fingerprint.of(path)  # before reading: a change while reading shows later
    source = open_source(path, config)
    check_profile_rate(source, path, config.device)
    return WatchedCapture(source, fingerprint)


def check_profile_rate(source: CaptureSource, path: str | Path, device: DeviceConfig) -> None:
    """Refuse a capture whose median profile rate is not within :data:`RATE_TOLERANCE` of
    ``device.profile_rate_hz``: times in milliseconds would otherwise run to the end and give a
    theta far off with no word of why."""
    t = np.asarray(source.profile_t_s, dtype=np.float64)
    if t.size < 2:
        return  # too short to tell; the stages say what they need
    dt = float(np.median(np.diff(t)))
    if not np.isfinite(dt) or dt <= 0:
        return  # times out of order: the reader's and the stages' checks name that
    rate = 1.0 / dt
    expected = device.profile_rate_hz
    if expected / RATE_TOLERANCE <= rate <= expected * RATE_TOLERANCE:
        return
    hint = next(
        (
            f": times in {unit}?"
            for unit, factor in _UNIT_HINTS
            if expected / RATE_TOLERANCE <= rate / factor <= expected * RATE_TOLERANCE
        ),
        "",
    )
    raise InputFileError(
        path,
        f"profiles every {dt:.3g} s ({rate:.3g} Hz); the device scans at {expected:g} Hz{hint} "
        "(set device.profile_rate_hz if the rate is right)",
    )
