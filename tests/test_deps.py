"""open3d imports through the package's own path on a machine without system libusb."""

from __future__ import annotations

import subprocess
import sys


def test_open3d_imports_through_package_path():
    code = (
        "from vilma_opt._deps import import_open3d; o3d = import_open3d(); "
        "import numpy as np; "
        "s = o3d.t.geometry.RaycastingScene(); print(o3d.__version__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().split(".")[0].isdigit()


def test_help_does_not_import_heavy_libraries():
    code = (
        "import sys; from vilma_opt.cli.main import app; "
        "heavy = [m for m in ('open3d', 'casadi', 'laspy', 'pye57', 'rosbags', 'kiss_icp', 'matplotlib', 'scipy', 'dask', 'distributed') "
        "if m in sys.modules]; print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
