"""E57 files written through libE57 directly, the way another tool would, for tests of the reader
that do not go through :mod:`vilma_opt.io.e57`'s writer."""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
from pye57 import libe57


def write_raw_e57(path: Path, scans: list[dict]) -> None:
    """Write E57 scans through libE57 directly, the way another tool would.

    Each scan is a dict of point fields (float arrays become double FloatNodes, integer arrays
    IntegerNodes) plus optional keys ``_pose`` ((w, x, y, z), (tx, ty, tz)), ``_index_bounds``
    (cmin, cmax, rmin, rmax) and ``_description``.
    """
    imf = libe57.ImageFile(str(path), "w")
    root = imf.root()
    imf.extensionsAdd("", libe57.E57_V1_0_URI)
    root.set("formatName", libe57.StringNode(imf, "ASTM E57 3D Imaging Data File"))
    root.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
    root.set("versionMajor", libe57.IntegerNode(imf, 1))
    root.set("versionMinor", libe57.IntegerNode(imf, 0))
    data3d = libe57.VectorNode(imf, True)
    root.set("data3D", data3d)
    for spec in scans:
        fields = {k: v for k, v in spec.items() if not k.startswith("_")}
        node = libe57.StructureNode(imf)
        node.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
        if "_description" in spec:
            node.set("description", libe57.StringNode(imf, spec["_description"]))
        if "_pose" in spec:
            (qw, qx, qy, qz), (tx, ty, tz) = spec["_pose"]
            pose, rot, tra = (libe57.StructureNode(imf) for _ in range(3))
            for c, v in zip("wxyz", (qw, qx, qy, qz)):
                rot.set(c, libe57.FloatNode(imf, float(v)))
            for c, v in zip("xyz", (tx, ty, tz)):
                tra.set(c, libe57.FloatNode(imf, float(v)))
            pose.set("rotation", rot)
            pose.set("translation", tra)
            node.set("pose", pose)
        if "_index_bounds" in spec:
            bounds = libe57.StructureNode(imf)
            names = ("columnMinimum", "columnMaximum", "rowMinimum", "rowMaximum")
            for name, value in zip(names, spec["_index_bounds"]):
                bounds.set(name, libe57.IntegerNode(imf, int(value)))
            node.set("indexBounds", bounds)
        proto = libe57.StructureNode(imf)
        arrays = {}
        for name, values in fields.items():
            values = np.asarray(values)
            if values.dtype.kind in "iub":
                arrays[name] = values.astype(np.longlong)
                lo, hi = (int(values.min()), int(values.max())) if values.size else (0, 0)
                proto.set(name, libe57.IntegerNode(imf, lo, lo, hi))
            else:
                arrays[name] = values.astype(np.float64)
                proto.set(name, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE))
        points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
        node.set("points", points)
        data3d.append(node)
        n = len(next(iter(arrays.values())))
        if n:
            buffers = libe57.VectorSourceDestBuffer()
            for name, array in arrays.items():
                buffers.append(libe57.SourceDestBuffer(imf, name, array, n, True, True))
            writer = points.writer(buffers)
            writer.write(n)
            writer.close()
    imf.close()


def planar_xyz(angle: np.ndarray, range_m: np.ndarray) -> dict:
    return {
        "cartesianX": range_m * np.sin(angle),
        "cartesianY": np.zeros_like(angle),
        "cartesianZ": range_m * np.cos(angle),
    }


def grid_indices(n_profiles: int, n_beams: int, first_column: int = 0) -> dict:
    """columnIndex (profile) and rowIndex (beam) of a full grid, profile by profile."""
    return {
        "columnIndex": np.repeat(np.arange(n_profiles), n_beams) + first_column,
        "rowIndex": np.tile(np.arange(n_beams), n_profiles),
    }
