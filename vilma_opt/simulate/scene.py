"""Scenes for the simulator: triangle meshes with a reflectivity per triangle and a floor model.

A scene is data. It is either a scene TOML file (the built-in ``hallway``, ``carpark``,
``carpark-empty`` and ``yard`` are ``vilma_opt/scenes/*.toml``) or a bare mesh file (``.ply``,
``.obj``, ``.stl``, ``.off``, ``.gltf``, ``.glb``).

Scene TOML, all lengths in metres, angles in degrees, scene coordinates with z up::

    name = "my-scene"
    [start]                    # where the wheel's path starts and which way it rolls
    xy_m = [0.0, 0.0]
    heading_deg = 0.0          # 0 = towards +y, counter-clockwise positive
    [floor]                    # a height field z = grade . xy + drains, triangulated at cell_m
    x_m = [-5.0, 5.0]
    y_m = [-3.0, 40.0]
    grade = [0.0, 0.0]         # dz/dx, dz/dy
    [[floor.drains]]           # smooth conic-like depressions (Wendland C2 profile)
    xy_m = [2.0, 8.0]
    depth_m = 0.05
    radius_m = 5.0
    [ceiling]
    z_m = 2.6
    [[box]]                    # on the floor unless bottom_z_m is given; repeat/step_m copy it
    xy_m = [1.0, 2.0]
    size_m = [0.6, 0.6, 2.6]
    repeat = 5
    step_m = [0.0, 7.81]
    [[car]]                    # a car-shaped solid: body, glass, wheels
    [[marking]]                # a painted strip draped on the floor
    [[wall]]                   # from_m -> to_m, thickness to the right of that direction,
    doors = [{ at_m = 3.0, width_m = 1.0, depth_m = 0.15 }]   # recesses in its face
    [[mesh]]                   # any mesh file, relative to the TOML's folder
    file = "extra.ply"

Every object takes ``reflectivity`` (0..1, the intensity model's albedo). Unknown keys are
errors, so a misspelled key never silently disappears. Without ``[ceiling]`` the scene is
open to the sky (beams that meet nothing are lost); walls then stand 3 m high unless they give
``height_m``.

A scene can build on another one::

    extends = "carpark.toml"   # relative to this file: start from that scene's tables ...
    drop = ["car"]             # ... without these (any of ceiling, box, car, marking, wall, mesh)

then this file's tables merge into the base's key by key (``[floor]`` here replaces only the
keys it gives), its arrays of tables (``[[box]]`` ...) are added to the base's, and ``name`` and
``description`` are its own (the name defaults to the file's stem). Bases can extend in turn.

The **world frame** of a simulation is the scene frame moved so that the path starts at the
origin rolling towards +y with the floor at z = 0 there (see :mod:`vilma_opt.model`). The
wheel rolls on :attr:`Scene.floor`: the analytic height field of ``[floor]`` when there is one,
otherwise the lowest surface of the mesh, sampled by casting rays upwards and splined.
"""

from __future__ import annotations

import functools
import math
import tomllib
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .._deps import import_open3d
from ..errors import ConfigError, InputFileError

MESH_SUFFIXES = {".ply", ".obj", ".stl", ".off", ".gltf", ".glb"}
SCENES_DIR = Path(__file__).resolve().parents[1] / "scenes"
_SINK_M = 0.05  # objects standing on the floor reach this far into it, so no gap shows


# ---------------------------------------------------------------------------------- floors


class Floor:
    """The surface the wheel rolls on, in world coordinates: ``z = height_m(x, y)``."""

    def height_m(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) at the given points."""
        raise NotImplementedError

    def normal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N, 3) unit upward normals."""
        gx, gy = self.gradient(np.atleast_1d(x), np.atleast_1d(y))
        n = np.column_stack([-gx, -gy, np.ones_like(gx)])
        return n / np.linalg.norm(n, axis=1, keepdims=True)


@dataclass(frozen=True)
class _Frame2D:
    """World from scene: translate the start to the origin, turn the heading to +y, drop z0."""

    start_xy: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    z0: float = 0.0

    def to_scene(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        return c * x - s * y + self.start_xy[0], s * x + c * y + self.start_xy[1]

    def vector_to_world(self, gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        return c * gx + s * gy, -s * gx + c * gy

    def points_to_world(self, xyz: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        dx = xyz[:, 0] - self.start_xy[0]
        dy = xyz[:, 1] - self.start_xy[1]
        return np.column_stack([c * dx + s * dy, -s * dx + c * dy, xyz[:, 2] - self.z0])


def _wendland(q: np.ndarray) -> np.ndarray:
    """Wendland's C2 bump (1 - q)^4 (4q + 1) on [0, 1]: flat in the middle, near-conic flanks."""
    q = np.minimum(q, 1.0)
    return (1.0 - q) ** 4 * (4.0 * q + 1.0)


@dataclass(frozen=True, eq=False)
class HeightField:
    """An analytic floor in scene coordinates: a linear grade plus drains (C2 everywhere)."""

    grade: tuple[float, float] = (0.0, 0.0)
    drains: tuple[tuple[float, float, float, float], ...] = ()  # x, y, depth, radius
    scale: float = 1.0

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = self.grade[0] * x + self.grade[1] * y
        for cx, cy, depth, radius in self.drains:
            z = z - depth * _wendland(np.hypot(x - cx, y - cy) / radius)
        return self.scale * z

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gx = np.full(np.shape(x), self.grade[0], dtype=float)
        gy = np.full(np.shape(x), self.grade[1], dtype=float)
        for cx, cy, depth, radius in self.drains:
            dx, dy = x - cx, y - cy
            q = np.minimum(np.hypot(dx, dy) / radius, 1.0)
            # d/dr of -depth*phi(r/R) is 20 depth q (1-q)^3 / R; times (dx, dy)/r.
            k = 20.0 * depth * (1.0 - q) ** 3 / radius**2
            gx, gy = gx + k * dx, gy + k * dy
        return self.scale * gx, self.scale * gy


class AnalyticFloor(Floor):
    """A :class:`HeightField` seen from the world frame (identity when ``frame`` is None)."""

    def __init__(self, field: HeightField, frame: _Frame2D | None = None):
        self.field, self.frame = field, frame or _Frame2D()

    def height_m(self, x, y):
        xs, ys = self.frame.to_scene(np.asarray(x, float), np.asarray(y, float))
        return self.field.height(xs, ys) - self.frame.z0

    def gradient(self, x, y):
        xs, ys = self.frame.to_scene(np.asarray(x, float), np.asarray(y, float))
        return self.frame.vector_to_world(*self.field.gradient(xs, ys))


class SampledFloor(Floor):
    """A mesh's lowest surface, sampled on a grid and splined (smooth normals on a triangulation)."""

    def __init__(self, x: np.ndarray, y: np.ndarray, z: np.ndarray):
        from scipy.interpolate import RectBivariateSpline

        self._spline = RectBivariateSpline(x, y, z, kx=3, ky=3, s=0)
        self.x_range = (float(x[0]), float(x[-1]))
        self.y_range = (float(y[0]), float(y[-1]))

    def height_m(self, x, y):
        return self._spline.ev(x, y)

    def gradient(self, x, y):
        return self._spline.ev(x, y, dx=1), self._spline.ev(x, y, dy=1)


# ---------------------------------------------------------------------------------- the scene


@dataclass(frozen=True, eq=False)
class Scene:
    """Triangles in the world frame, each with a reflectivity, and the floor the wheel rolls on.

    Attributes
    ----------
    vertices_xyz : (V, 3) float64, metres, world frame.
    triangles : (T, 3) int64 vertex indices.
    reflectivity : (T,) float32 albedo in [0, 1] of each triangle.
    floor : the rolling surface, world frame.
    floor_extent_xy : ((x0, x1), (y0, y1)) where the floor is defined.
    """

    name: str
    vertices_xyz: np.ndarray
    triangles: np.ndarray
    reflectivity: np.ndarray
    floor: Floor
    floor_extent_xy: tuple[tuple[float, float], tuple[float, float]]
    source: str = "<memory>"

    @functools.cached_property
    def raycaster(self) -> Any:
        """An Open3D ``RaycastingScene`` holding the mesh (one geometry; primitive ids index it)."""
        o3d = import_open3d()
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(self.vertices_xyz, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(self.triangles, dtype=np.uint32)),
        )
        return rc

    def distance_to_surface_m(self, points_xyz: np.ndarray) -> np.ndarray:
        """Unsigned distance of each point to the nearest triangle."""
        o3d = import_open3d()
        q = o3d.core.Tensor(np.ascontiguousarray(points_xyz, dtype=np.float32))
        return self.raycaster.compute_distance(q).numpy().astype(np.float64)


def builtin_scenes() -> list[str]:
    return sorted(p.stem for p in SCENES_DIR.glob("*.toml"))


def load_scene(name_or_path: str | Path, *, relief_scale: float = 1.0) -> Scene:
    """A built-in scene by name, or a scene TOML or mesh file by path.

    ``relief_scale`` multiplies the analytic floor's grade and drains (0 gives a flat floor).
    """
    path = _scene_path(name_or_path)
    if path.suffix.lower() == ".toml":
        return _scene_from_toml(path, relief_scale)
    return _scene_from_mesh_file(path)


def load_floor(
    name_or_path: str | Path, *, relief_scale: float = 1.0
) -> tuple[Floor, tuple[tuple[float, float], tuple[float, float]]]:
    """A scene's :attr:`Scene.floor` and :attr:`Scene.floor_extent_xy` without its mesh.

    What the wheel's motion needs, equal to ``load_scene``'s; cheap for scene files with a
    ``[floor]`` table (a mesh scene's floor is sampled from its mesh, so that one is built).
    """
    path = _scene_path(name_or_path)
    if path.suffix.lower() == ".toml":
        spec = _validated(path, _scene_data(path))
        if spec.floor is not None:
            field = _height_field(spec.floor, relief_scale)
            frame, floor = _analytic_floor(spec, field)
            return floor, _world_extent(frame, spec.floor.x_m, spec.floor.y_m)
    scene = load_scene(path, relief_scale=relief_scale)
    return scene.floor, scene.floor_extent_xy


def _scene_path(name_or_path: str | Path) -> Path:
    """The file of a built-in scene name or a scene path (errors name what is wrong)."""
    text = str(name_or_path)
    path = Path(text)
    suffix = path.suffix.lower()
    if suffix == ".toml" or suffix in MESH_SUFFIXES:
        if not path.is_file():
            raise InputFileError(path, "scene file not found")
        return path
    builtin = SCENES_DIR / f"{text}.toml"
    if builtin.is_file():
        return builtin
    if path.exists():
        kinds = ", ".join(sorted(MESH_SUFFIXES | {".toml"}))
        raise InputFileError(path, f"not a scene file ({suffix or 'no suffix'}); use {kinds}")
    raise ConfigError(
        f"unknown scene {text!r}: use a built-in scene ({', '.join(builtin_scenes())}) "
        "or a .toml/mesh file"
    )


# ------------------------------------------------------------------------------ TOML schema

XY = tuple[float, float]


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Repeated(_Spec):
    repeat: int = Field(1, ge=1, le=100_000)
    step_m: XY = (0.0, 0.0)


class _Start(_Spec):
    xy_m: XY = (0.0, 0.0)
    heading_deg: float = 0.0


class _Drain(_Spec):
    xy_m: XY
    depth_m: float = Field(ge=-1.0, le=1.0)
    radius_m: float = Field(gt=0.0)


class _FloorSpec(_Spec):
    x_m: XY
    y_m: XY
    cell_m: float = Field(0.25, gt=0.01, le=10.0)
    grade: XY = (0.0, 0.0)
    drains: list[_Drain] = []
    reflectivity: float = Field(0.3, ge=0.0, le=1.0)
    texture: float = Field(0.1, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _extent(self) -> _FloorSpec:
        if self.x_m[1] <= self.x_m[0] or self.y_m[1] <= self.y_m[0]:
            raise ValueError("floor x_m and y_m must be [low, high]")
        return self


class _CeilingSpec(_Spec):
    z_m: float
    cell_m: float = Field(1.0, gt=0.05)
    reflectivity: float = Field(0.5, ge=0.0, le=1.0)
    texture: float = Field(0.1, ge=0.0, le=1.0)


class _BoxSpec(_Repeated):
    xy_m: XY
    size_m: tuple[float, float, float]
    yaw_deg: float = 0.0
    above_floor_m: float = 0.0
    bottom_z_m: float | None = None
    reflectivity: float = Field(0.5, ge=0.0, le=1.0)


class _CarSpec(_Repeated):
    xy_m: XY
    yaw_deg: float = 0.0
    length_m: float = Field(4.4, gt=0.5, le=20.0)
    width_m: float = Field(1.8, gt=0.5, le=5.0)
    height_m: float = Field(1.45, gt=0.5, le=5.0)
    reflectivity: float | None = Field(None, ge=0.0, le=1.0)


class _MarkingSpec(_Repeated):
    xy_m: XY
    size_m: XY
    yaw_deg: float = 0.0
    reflectivity: float = Field(0.9, ge=0.0, le=1.0)


class _DoorSpec(_Spec):
    at_m: float = Field(ge=0.0)
    width_m: float = Field(gt=0.0)
    depth_m: float = Field(gt=0.0)
    reflectivity: float = Field(0.45, ge=0.0, le=1.0)


class _WallSpec(_Spec):
    from_m: XY
    to_m: XY
    thickness_m: float = Field(0.2, gt=0.0)
    height_m: float | None = Field(None, gt=0.0)
    reflectivity: float = Field(0.6, ge=0.0, le=1.0)
    doors: list[_DoorSpec] = []


class _MeshSpec(_Spec):
    file: str
    translate_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    scale: float = Field(1.0, gt=0.0)
    reflectivity: float | None = Field(None, ge=0.0, le=1.0)


class _SceneFile(_Spec):
    name: str = ""
    description: str = ""
    start: _Start = _Start()
    floor: _FloorSpec | None = None
    ceiling: _CeilingSpec | None = None
    box: list[_BoxSpec] = []
    car: list[_CarSpec] = []
    marking: list[_MarkingSpec] = []
    wall: list[_WallSpec] = []
    mesh: list[_MeshSpec] = []

    @model_validator(mode="after")
    def _has_floor(self) -> _SceneFile:
        if self.floor is None and not self.mesh:
            raise ValueError("a scene needs a [floor] table or at least one [[mesh]]")
        return self


def _validation_message(err: ValidationError) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "scene"
    msg = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        msg = "unknown key (check its spelling and table)"
    return f"{loc}: {msg}"


# ------------------------------------------------------------------------------ mesh pieces


class _MeshBuilder:
    """Collects triangles (scene coordinates) with a reflectivity each."""

    def __init__(self, seed: int):
        self.vertices: list[np.ndarray] = []
        self.triangles: list[np.ndarray] = []
        self.reflectivity: list[np.ndarray] = []
        self._n = 0
        self.rng = np.random.default_rng(seed)

    def add(
        self, vertices: np.ndarray, triangles: np.ndarray, reflectivity: float | np.ndarray
    ) -> None:
        triangles = np.asarray(triangles, dtype=np.int64)
        self.vertices.append(np.asarray(vertices, dtype=np.float64))
        self.triangles.append(triangles + self._n)
        self.reflectivity.append(
            np.broadcast_to(np.asarray(reflectivity, np.float32), (len(triangles),))
        )
        self._n += len(vertices)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.concatenate(self.vertices),
            np.concatenate(self.triangles),
            np.clip(np.concatenate(self.reflectivity), 0.0, 1.0).astype(np.float32),
        )

    def textured(self, base: float, n: int, texture: float) -> np.ndarray:
        return base * (1.0 + texture * self.rng.standard_normal(n))


def _grid_mesh(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A height grid z[i, j] at (x[i], y[j]) as triangles."""
    nx, ny = len(x), len(y)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    vertices = np.column_stack([xx.ravel(), yy.ravel(), z.ravel()])
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    b, c, d = a + ny, a + 1, a + ny + 1
    return vertices, np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])


def _prism(footprint_xy: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """A vertical prism over a convex counter-clockwise footprint polygon."""
    n = len(footprint_xy)
    bottom = np.column_stack([footprint_xy, np.full(n, z0)])
    top = np.column_stack([footprint_xy, np.full(n, z1)])
    tris = []
    for k in range(n):
        k1 = (k + 1) % n
        tris += [(k, k1, n + k1), (k, n + k1, n + k)]
    for k in range(1, n - 1):
        tris += [(0, k + 1, k), (n, n + k, n + k + 1)]
    return np.vstack([bottom, top]), np.array(tris)


def _rotate_xy(xy: np.ndarray, yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return xy @ np.array([[c, s], [-s, c]])


def _rect(center: np.ndarray, sx: float, sy: float, yaw_rad: float) -> np.ndarray:
    corners = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2.0
    return _rotate_xy(corners, yaw_rad) + center


def _copies(spec: _Repeated) -> list[np.ndarray]:
    base = np.asarray(spec.xy_m, float)  # type: ignore[attr-defined]
    return [base + k * np.asarray(spec.step_m) for k in range(spec.repeat)]


def _floor_under(field: HeightField | None, xy: np.ndarray) -> tuple[float, float]:
    """(lowest, mean) floor height under a footprint's corners and centre."""
    if field is None:
        return 0.0, 0.0
    pts = np.vstack([xy, xy.mean(axis=0)])
    z = field.height(pts[:, 0], pts[:, 1])
    return float(z.min()), float(z[-1])


# Car silhouette (fraction of length from the front, fraction of height), star-shaped about its
# centroid. Edges 3 and 6 (windscreen, rear window) and the side fans over edges 3..6 are glass.
_CAR_SIDE = np.array(
    [
        (0.00, 0.24),
        (0.00, 0.50),
        (0.05, 0.57),
        (0.28, 0.64),
        (0.40, 0.96),
        (0.46, 1.00),
        (0.78, 1.00),
        (0.88, 0.70),
        (1.00, 0.64),
        (1.00, 0.24),
    ]
)
_CAR_GLASS_EDGES = {3, 6}
_CAR_WINDOW_FANS = {3, 4, 5, 6}
_GLASS_REFLECTIVITY = 0.06


def _car(
    spec: _CarSpec, center: np.ndarray, z0: float, paint: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    L, W, H = spec.length_m, spec.width_m, spec.height_m
    side = np.column_stack([(_CAR_SIDE[:, 0] - 0.5) * L, _CAR_SIDE[:, 1] * H])  # (y, z)
    n = len(side)
    left = np.column_stack([np.full(n, -W / 2), side])
    right = np.column_stack([np.full(n, W / 2), side])
    centroid = side.mean(axis=0)
    verts = [left, right, [[-W / 2, *centroid]], [[W / 2, *centroid]]]
    tris, refl = [], []
    cl, cr = 2 * n, 2 * n + 1
    for k in range(n):
        k1 = (k + 1) % n
        tris += [(k, k1, n + k1), (k, n + k1, n + k), (cl, k1, k), (cr, n + k, n + k1)]
        top = _GLASS_REFLECTIVITY if k in _CAR_GLASS_EDGES else paint
        fan = _GLASS_REFLECTIVITY if k in _CAR_WINDOW_FANS else paint
        refl += [top, top, fan, fan]
    vertices = np.vstack(verts)
    tris_all, refl_all = [np.array(tris)], [np.array(refl)]
    # Wheels: 12-sided cylinders across the width.
    radius, tyre = 0.31 * H / 1.45, 0.22
    ang = np.linspace(0, 2 * np.pi, 13)[:-1]
    for wy in (-0.33 * L, 0.31 * L):
        for wx in (-(W / 2 - tyre / 2), W / 2 - tyre / 2):
            ring = np.column_stack(
                [radius * np.cos(ang) + wy, radius * np.sin(ang) + radius]
            )  # (y, z)
            base = len(vertices)
            inner = np.column_stack([np.full(12, wx - tyre / 2), ring])
            outer = np.column_stack([np.full(12, wx + tyre / 2), ring])
            vertices = np.vstack([vertices, inner, outer])
            t = []
            for k in range(12):
                k1 = (k + 1) % 12
                t += [(k, k1, 12 + k1), (k, 12 + k1, 12 + k)]
            for k in range(1, 11):
                t += [(0, k, k + 1), (12, 12 + k + 1, 12 + k)]
            tris_all.append(np.array(t) + base)
            refl_all.append(np.full(len(t), 0.05))
    xy = _rotate_xy(vertices[:, :2], math.radians(spec.yaw_deg)) + center
    out = np.column_stack([xy, vertices[:, 2] + z0])
    return out, np.concatenate(tris_all), np.concatenate(refl_all)


def _draped_strip(
    field: HeightField | None, center: np.ndarray, size: XY, yaw_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """A painted rectangle following the floor 3 mm above it."""
    sx, sy = size
    nx = max(1, math.ceil(sx / 0.5))
    ny = max(1, math.ceil(sy / 0.5))
    u = np.linspace(-sx / 2, sx / 2, nx + 1)
    v = np.linspace(-sy / 2, sy / 2, ny + 1)
    flat, tris = _grid_mesh(u, v, np.zeros((nx + 1, ny + 1)))
    xy = _rotate_xy(flat[:, :2], yaw_rad) + center
    z = (field.height(xy[:, 0], xy[:, 1]) if field is not None else np.zeros(len(xy))) + 0.003
    return np.column_stack([xy, z]), tris


def _wall_pieces(spec: _WallSpec) -> list[tuple[float, float, float, float]]:
    """(s0, s1, setback, reflectivity) pieces along a wall: solid parts and door recesses."""
    a, b = np.asarray(spec.from_m, float), np.asarray(spec.to_m, float)
    length = float(np.linalg.norm(b - a))
    pieces, s = [], 0.0
    for door in sorted(spec.doors, key=lambda d: d.at_m):
        if door.at_m < s - 1e-9 or door.at_m + door.width_m > length + 1e-9:
            raise ValueError(
                f"door at {door.at_m} m does not fit the {length:.2f} m wall or overlaps another"
            )
        if door.depth_m >= spec.thickness_m:
            raise ValueError(f"door depth {door.depth_m} m must be less than the wall thickness")
        if door.at_m > s:
            pieces.append((s, door.at_m, 0.0, spec.reflectivity))
        pieces.append((door.at_m, door.at_m + door.width_m, door.depth_m, door.reflectivity))
        s = door.at_m + door.width_m
    if s < length:
        pieces.append((s, length, 0.0, spec.reflectivity))
    return pieces


# ------------------------------------------------------------------------------ assembling


_OBJECT_LISTS = ("box", "car", "marking", "wall", "mesh")
_DROPPABLE = ("ceiling", *_OBJECT_LISTS)


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputFileError(path, f"not valid TOML ({' '.join(str(exc).split())})") from None
    except OSError as exc:
        raise InputFileError(path, f"cannot read the scene ({exc.strerror})") from None


def _scene_data(path: Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The scene file's tables with its ``extends`` base merged in (module docstring)."""
    data = _read_toml(path)
    base_name = data.pop("extends", None)
    drop = data.pop("drop", [])
    if not isinstance(drop, list) or not all(isinstance(d, str) for d in drop):
        raise InputFileError(path, "invalid scene: drop: give a list of table names")
    if base_name is None:
        if drop:
            raise InputFileError(path, "invalid scene: drop: only with extends")
        return data
    if not isinstance(base_name, str) or not base_name.strip():
        raise InputFileError(path, "invalid scene: extends: give a scene .toml file")
    unknown = sorted(set(drop) - set(_DROPPABLE))
    if unknown:
        raise InputFileError(
            path, f"invalid scene: drop: {', '.join(unknown)} (use any of {', '.join(_DROPPABLE)})"
        )
    base_path = (path.parent / base_name).resolve()
    here = path.resolve()
    if base_path == here or base_path in chain:
        raise InputFileError(path, f"invalid scene: extends {base_name} extends this file again")
    if not base_path.is_file():
        raise InputFileError(path, f"invalid scene: extends: {base_path} not found")
    base = _scene_data(base_path, (*chain, here))
    for mesh in base.get("mesh", []):  # the base's mesh files stay relative to the base
        if isinstance(mesh, dict) and isinstance(mesh.get("file"), str):
            mesh["file"] = str(base_path.parent / mesh["file"])
    for key in (*drop, "name", "description"):
        base.pop(key, None)
    for key, value in data.items():
        old = base.get(key)
        if key in _OBJECT_LISTS and isinstance(old, list) and isinstance(value, list):
            base[key] = old + value
        elif isinstance(old, dict) and isinstance(value, dict):
            base[key] = {**old, **value}
        else:
            base[key] = value
    return base


def _validated(path: Path, data: dict[str, Any]) -> _SceneFile:
    try:
        return _SceneFile.model_validate(data)
    except ValidationError as exc:
        raise InputFileError(path, f"invalid scene: {_validation_message(exc)}") from None


def _scene_from_toml(path: Path, relief_scale: float) -> Scene:
    spec = _validated(path, _scene_data(path))
    try:
        return _build(spec, path, relief_scale)
    except ValueError as exc:
        raise InputFileError(path, f"invalid scene: {exc}") from None


def _height_field(f: _FloorSpec, relief_scale: float) -> HeightField:
    return HeightField(
        grade=f.grade,
        drains=tuple((d.xy_m[0], d.xy_m[1], d.depth_m, d.radius_m) for d in f.drains),
        scale=relief_scale,
    )


def _analytic_floor(spec: _SceneFile, field: HeightField) -> tuple[_Frame2D, AnalyticFloor]:
    """World from scene (the start at the origin, on the floor) and the floor seen from it."""
    start = spec.start.xy_m
    z0 = float(field.height(np.array(start[0]), np.array(start[1])))
    frame = _Frame2D(start, math.radians(spec.start.heading_deg), z0)
    return frame, AnalyticFloor(field, frame)


def _build(spec: _SceneFile, path: Path, relief_scale: float) -> Scene:
    name = spec.name or path.stem
    mb = _MeshBuilder(seed=zlib.crc32(name.encode()))
    field = None
    if spec.floor is not None:
        f = spec.floor
        field = _height_field(f, relief_scale)
        x = np.linspace(*f.x_m, max(2, round((f.x_m[1] - f.x_m[0]) / f.cell_m) + 1))
        y = np.linspace(*f.y_m, max(2, round((f.y_m[1] - f.y_m[0]) / f.cell_m) + 1))
        xx, yy = np.meshgrid(x, y, indexing="ij")
        v, t = _grid_mesh(x, y, field.height(xx, yy))
        mb.add(v, t, mb.textured(f.reflectivity, len(t), f.texture))
    top = spec.ceiling.z_m if spec.ceiling is not None else None
    _add_objects(mb, spec, field, top)
    for m in spec.mesh:
        v, t, r = _read_mesh(path.parent / m.file, m.reflectivity, where=path)
        xy = _rotate_xy(v[:, :2] * m.scale, math.radians(m.yaw_deg))
        v = np.column_stack([xy, v[:, 2] * m.scale]) + np.asarray(m.translate_m)
        mb.add(v, t, r)
    if spec.ceiling is not None:
        c = spec.ceiling
        (x0, x1), (y0, y1) = _extent(spec, mb)
        x = np.linspace(x0, x1, max(2, math.ceil((x1 - x0) / c.cell_m) + 1))
        y = np.linspace(y0, y1, max(2, math.ceil((y1 - y0) / c.cell_m) + 1))
        v, t = _grid_mesh(x, y, np.full((len(x), len(y)), c.z_m))
        mb.add(v, t, mb.textured(c.reflectivity, len(t), c.texture))
    vertices, triangles, reflectivity = mb.arrays()
    start = spec.start.xy_m
    heading = math.radians(spec.start.heading_deg)
    floor: Floor
    if field is not None:
        frame, floor = _analytic_floor(spec, field)
        vertices = frame.points_to_world(vertices)
        extent = _world_extent(frame, spec.floor.x_m, spec.floor.y_m)  # type: ignore[union-attr]
    else:
        vertices, floor, extent = _sampled_floor(vertices, triangles, start, heading, where=path)
    return Scene(
        name=name,
        vertices_xyz=vertices,
        triangles=triangles,
        reflectivity=reflectivity,
        floor=floor,
        floor_extent_xy=extent,
        source=str(path),
    )


def _add_objects(
    mb: _MeshBuilder, spec: _SceneFile, field: HeightField | None, top: float | None
) -> None:
    for box in spec.box:
        for center in _copies(box):
            foot = _rect(center, box.size_m[0], box.size_m[1], math.radians(box.yaw_deg))
            if box.bottom_z_m is not None:
                z0, z1 = box.bottom_z_m, box.bottom_z_m + box.size_m[2]
            else:
                low, mid = _floor_under(field, foot)
                z0 = mid + box.above_floor_m if box.above_floor_m > 0 else low - _SINK_M
                z1 = mid + box.above_floor_m + box.size_m[2]
            mb.add(*_prism(foot, z0, z1), box.reflectivity)
    for k, car in enumerate(spec.car):
        for j, center in enumerate(_copies(car)):
            paint = car.reflectivity
            if paint is None:
                paint = float(
                    np.random.default_rng([k, j, 7]).choice([0.08, 0.2, 0.35, 0.55, 0.75, 0.85])
                )
            foot = _rect(center, car.width_m, car.length_m, math.radians(car.yaw_deg))
            _, mid = _floor_under(field, foot)
            mb.add(*_car(car, center, mid, paint))
    for mark in spec.marking:
        for center in _copies(mark):
            v, t = _draped_strip(field, center, mark.size_m, math.radians(mark.yaw_deg))
            mb.add(v, t, mark.reflectivity)
    for wall in spec.wall:
        a, b = np.asarray(wall.from_m, float), np.asarray(wall.to_m, float)
        length = float(np.linalg.norm(b - a))
        if length <= 0:
            raise ValueError(f"wall from {wall.from_m} to {wall.to_m} has no length")
        d = (b - a) / length
        right = np.array([d[1], -d[0]])
        for s0, s1, setback, refl in _wall_pieces(wall):
            near0, near1 = a + s0 * d + setback * right, a + s1 * d + setback * right
            far0, far1 = (
                a + s0 * d + wall.thickness_m * right,
                a + s1 * d + wall.thickness_m * right,
            )
            foot = np.array([near0, far0, far1, near1])
            if _signed_area(foot) < 0:
                foot = foot[::-1]
            low, mid = _floor_under(field, foot)
            height = wall.height_m if wall.height_m is not None else None
            z1 = (
                mid + height
                if height is not None
                else (top + _SINK_M if top is not None else mid + 3.0)
            )
            mb.add(*_prism(foot, low - _SINK_M, z1), refl)


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _extent(spec: _SceneFile, mb: _MeshBuilder) -> tuple[XY, XY]:
    if spec.floor is not None:
        return spec.floor.x_m, spec.floor.y_m
    v = np.concatenate(mb.vertices)
    return (float(v[:, 0].min()), float(v[:, 0].max())), (
        float(v[:, 1].min()),
        float(v[:, 1].max()),
    )


def _world_extent(frame: _Frame2D, x_m: XY, y_m: XY) -> tuple[XY, XY]:
    corners = np.array([[x, y, 0.0] for x in x_m for y in y_m])
    w = frame.points_to_world(corners)
    return (float(w[:, 0].min()), float(w[:, 0].max())), (
        float(w[:, 1].min()),
        float(w[:, 1].max()),
    )


# ------------------------------------------------------------------------------ mesh files


def _read_mesh(
    path: Path, reflectivity: float | None, *, where: Path
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not path.exists():
        raise InputFileError(where, f"mesh file {path} not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputFileError(path, f"not a mesh file; use {', '.join(sorted(MESH_SUFFIXES))}")
    o3d = import_open3d()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    mesh = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(mesh.vertices, dtype=np.float64)
    t = np.asarray(mesh.triangles, dtype=np.int64)
    if len(t) == 0 or len(v) == 0:
        raise InputFileError(
            path, "holds no triangles (a scene mesh needs faces; a point cloud is not a scene)"
        )
    if not np.all(np.isfinite(v)):
        raise InputFileError(path, "mesh vertices contain NaN or infinity")
    if reflectivity is not None:
        r = np.full(len(t), reflectivity, np.float32)
    elif mesh.has_vertex_colors():
        grey = np.asarray(mesh.vertex_colors).mean(axis=1)
        r = grey[t].mean(axis=1).astype(np.float32)
    else:
        r = np.full(len(t), 0.5, np.float32)
    return v, t, r


def _scene_from_mesh_file(path: Path) -> Scene:
    """A bare mesh: the wheel starts 1 m in from the low-y end, centred in x, rolling towards +y."""
    v, t, r = _read_mesh(path, None, where=path)
    lo, hi = v.min(axis=0), v.max(axis=0)
    start = (float((lo[0] + hi[0]) / 2), float(min(lo[1] + 1.0, (lo[1] + hi[1]) / 2)))
    vertices, floor, extent = _sampled_floor(v, t, start, 0.0, where=path)
    return Scene(
        name=path.stem,
        vertices_xyz=vertices,
        triangles=t,
        reflectivity=r,
        floor=floor,
        floor_extent_xy=extent,
        source=str(path),
    )


def _lowest_surface(
    vertices: np.ndarray, triangles: np.ndarray, x: np.ndarray, y: np.ndarray
) -> np.ndarray:
    """Height of the first surface met casting upwards from below the mesh at each (x, y)."""
    o3d = import_open3d()
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32))
    )
    z_below = float(vertices[:, 2].min()) - 1.0
    xx, yy = np.meshgrid(x, y, indexing="ij")
    n = xx.size
    rays = np.zeros((n, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = xx.ravel(), yy.ravel(), z_below, 1.0
    hit = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    return (z_below + hit).reshape(xx.shape)


def _sampled_floor(
    vertices: np.ndarray, triangles: np.ndarray, start: XY, heading: float, *, where: Path
) -> tuple[np.ndarray, Floor, tuple[XY, XY]]:
    from scipy import ndimage

    frame0 = _Frame2D(start, heading, 0.0)
    world = frame0.points_to_world(vertices)
    lo, hi = world.min(axis=0), world.max(axis=0)
    step = max(0.1, float(max(hi[0] - lo[0], hi[1] - lo[1])) / 1500.0)
    x = np.arange(lo[0], hi[0] + step, step)
    y = np.arange(lo[1], hi[1] + step, step)
    if len(x) < 4 or len(y) < 4:
        raise InputFileError(where, "the scene is too small to roll on (under 0.4 m across)")
    z = _lowest_surface(world, triangles, x, y)
    missing = ~np.isfinite(z)
    if missing.all():
        raise InputFileError(where, "no floor found: casting upwards met no surface")
    if missing.any():
        idx = ndimage.distance_transform_edt(missing, return_distances=False, return_indices=True)
        z = z[tuple(idx)]
    floor = SampledFloor(x, y, z)
    z0 = float(floor.height_m(0.0, 0.0))
    world[:, 2] -= z0
    floor = SampledFloor(x, y, z - z0)
    return world, floor, ((float(x[0]), float(x[-1])), (float(y[0]), float(y[-1])))
