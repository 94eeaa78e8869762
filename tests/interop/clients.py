"""The outside clients the interop tests read our files with, and how a test asks for one.

A client that is not installed skips its tests with the client's name, except where
``VILMA_REQUIRE_CLIENTS=1`` (CI, which installs them): there a missing client is a failure,
never a silent skip (:mod:`tests.optional`).
"""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ..optional import missing as _missing

#: Debian packages of the command-line clients (``.ci/run`` installs them).
DEBIAN_PACKAGES = {"CloudCompare": "cloudcompare", "pcl_voxel_grid": "pcl-tools"}
#: pip packages of the Python clients' console scripts.
PIP_SCRIPTS = {"evo_ape": "evo", "evo_rpe": "evo"}


def require_program(name: str) -> str:
    """The path of command-line client ``name`` (CloudCompare, pcl_voxel_grid, evo_ape, ...):
    on PATH, or beside this Python (a pip-installed script of a venv that is not activated)."""
    path = shutil.which(name) or shutil.which(name, path=str(Path(sys.executable).parent))
    if path is None:
        if name in PIP_SCRIPTS:
            _missing(name, f"pip install {PIP_SCRIPTS[name]} (in .[dev])")
        package = DEBIAN_PACKAGES.get(name, "pcl-tools" if name.startswith("pcl_") else name)
        _missing(name, f"apt-get install {package}")
    return path


def require_module(name: str):
    """Python client ``name`` (pye57, laspy, laszip, evo, open3d, pypcd4), imported."""
    try:
        return importlib.import_module(name)
    except ImportError:
        _missing(f"Python module {name}", "pip install -e '.[dev]'")


def run_client(args: list[str | Path], *, client: str, cwd: Path | None = None,
               timeout: float = 120) -> subprocess.CompletedProcess:
    """Run an outside program headless; a non-zero exit fails the test naming the client."""
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    done = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)
    if done.returncode != 0:
        pytest.fail(f"{client} failed (exit {done.returncode}): "
                    f"{(done.stderr or done.stdout).strip()[-800:]}", pytrace=False)
    return done


def cloudcompare(args: list[str | Path], cwd: Path) -> subprocess.CompletedProcess:
    """``CloudCompare -SILENT -AUTO_SAVE OFF ARGS...`` headless (Qt offscreen)."""
    exe = require_program("CloudCompare")
    return run_client([exe, "-SILENT", "-AUTO_SAVE", "OFF", *args], client="CloudCompare",
                      cwd=cwd)
