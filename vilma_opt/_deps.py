"""Imports of heavy optional-at-start-up libraries, done where they are used.

open3d 0.20's Linux wheel links against ``libusb-1.0.so.0``, which a fresh Debian machine does not
have. The PyPI package ``libusb-package`` ships that library (its SONAME is ``libusb-1.0.so.0``);
loading it with ``RTLD_GLOBAL`` before open3d makes the dynamic linker resolve open3d's
dependency to it, so ``pip install`` alone gives a working open3d, no ``apt-get`` needed.
"""

from __future__ import annotations

import ctypes
import functools
from types import ModuleType


@functools.cache
def import_open3d() -> ModuleType:
    """Return the ``open3d`` module, preloading the bundled libusb when the system lacks it."""
    _ensure_libusb()
    import open3d

    return open3d


def _ensure_libusb() -> None:
    # A failed ``import open3d`` leaves half-imported submodules behind, so check first.
    try:
        ctypes.CDLL("libusb-1.0.so.0", mode=ctypes.RTLD_GLOBAL)
        return
    except OSError:
        pass
    try:
        import libusb_package
    except ImportError:  # pragma: no cover - libusb-package is a dependency on Linux
        return

    path = libusb_package.get_library_path()
    if path is None:  # pragma: no cover - only on platforms the package does not ship
        raise ImportError("open3d needs libusb-1.0.so.0; install it (apt-get install libusb-1.0-0)")
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
