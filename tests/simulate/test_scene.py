"""Scenes: the built-in car park and hallway, user meshes and TOML files, and bad files."""

from __future__ import annotations

import numpy as np
import pytest

from vilma_opt._deps import import_open3d
from vilma_opt.errors import ConfigError, InputFileError
from vilma_opt.simulate import builtin_scenes, load_scene
from vilma_opt.simulate.scene import load_floor
from vilma_opt.simulate.sensor import cast
from vilma_opt.testing.simulated import QUIET, SMALL_TLS, carpark, config, hallway, run


def _first_hits(scene, origin, direction, n=12):
    """Successive surface crossings along a ray (restarting just past each hit)."""
    hits, o = [], np.asarray(origin, float)
    d = np.asarray(direction, float)
    for _ in range(n):
        rays = np.array([[*o, *d]], np.float32)
        t = float(cast(scene, rays)[0][0])
        if not np.isfinite(t):
            break
        hits.append(float(np.dot(o + t * d - origin, d)))
        o = o + (t + 1e-3) * d
    return np.array(hits)


def test_builtin_scenes():
    assert {"carpark", "hallway"} <= set(builtin_scenes())
    for scene in (carpark(), hallway()):
        assert len(scene.triangles) > 1000
        assert scene.floor.height_m(0.0, 0.0) == pytest.approx(0.0, abs=1e-12)


def test_carpark_pillar_faces_are_7_81_m_apart():
    """A ray along the pillar row meets the faces whose normals point the same way 7.81 m apart."""
    hits = _first_hits(carpark(), (3.55, -5.0, 1.0), (0.0, 1.0, 0.0))
    entering = hits[0::2]  # each pillar: entry face, exit face
    np.testing.assert_allclose(np.diff(entering[:5]), 7.81, atol=1e-4)
    np.testing.assert_allclose(hits[1::2][:5] - entering[:5], 0.6, atol=1e-4)


def test_carpark_floor_slopes_like_the_paper():
    """Along the aisle the floor changes by about 5 cm over 3-9 m; relief 0 makes it flat."""
    floor = carpark().floor
    y = np.linspace(0.0, 35.0, 3501)
    z = floor.height_m(np.zeros_like(y), y)
    assert 0.03 < np.ptp(z) < 0.12
    window = int(6.0 / 0.01)
    changes = np.array([np.ptp(z[k : k + window]) for k in range(0, len(z) - window, 100)])
    assert 0.02 < np.median(changes) < 0.08
    flat = load_scene("carpark", relief_scale=0.0)
    assert np.all(flat.floor.height_m(np.zeros_like(y), y) == 0.0)
    paint = flat.vertices_xyz[flat.triangles[flat.reflectivity > 0.87]]
    assert np.abs(paint[..., 2]).max() < 0.01  # the bay lines lie on the (now flat) floor


def _room_mesh():
    o3d = import_open3d()
    room = o3d.geometry.TriangleMesh.create_box(4.0, 12.0, 2.5).translate((-2.0, -1.0, -0.5))
    room.paint_uniform_color((0.6, 0.6, 0.6))
    pillar = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 3.0).translate((0.8, 4.0, -0.5))
    pillar.paint_uniform_color((0.9, 0.9, 0.9))
    return room + pillar


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_scene_from_a_user_mesh_file(tmp_path, suffix):
    """A bare mesh is a scene: the wheel starts 1 m in from its low-y end on its lowest surface."""
    o3d = import_open3d()
    path = tmp_path / f"room{suffix}"
    assert o3d.io.write_triangle_mesh(str(path), _room_mesh())
    scene = load_scene(path)
    assert scene.floor.height_m(0.0, 0.0) == pytest.approx(0.0, abs=1e-6)
    # The mesh was moved so the start is the origin: the room's floor is z = 0, its walls at x = +-2.
    assert scene.vertices_xyz[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    sim = run(*QUIET, "simulate.duration_s=2.0", "device.beams_per_profile=400", scene=scene)
    d = scene.distance_to_surface_m(sim.truth_cloud.points_xyz)
    assert np.max(d) < 1e-4
    r0 = config().device.rolling_radius_m
    s = sim.motion.state(np.linspace(0, 2, 50))
    np.testing.assert_allclose(s.centre_xyz[:, 2], r0, atol=1e-6)


def test_scene_from_a_user_toml_with_a_mesh(tmp_path):
    o3d = import_open3d()
    assert o3d.io.write_triangle_mesh(
        str(tmp_path / "pillar.obj"), o3d.geometry.TriangleMesh.create_box(0.5, 0.5, 2.0)
    )
    (tmp_path / "mine.toml").write_text(
        'name = "mine"\n[start]\nxy_m = [10.0, 5.0]\nheading_deg = 90.0\n'
        "[floor]\nx_m = [-20.0, 20.0]\ny_m = [-20.0, 20.0]\ncell_m = 0.5\n"
        "[ceiling]\nz_m = 3.0\n"
        '[[mesh]]\nfile = "pillar.obj"\ntranslate_m = [0.0, 4.75, 0.0]\nreflectivity = 0.8\n'
        "[[box]]\nxy_m = [5.0, 5.0]\nsize_m = [1.0, 1.0, 1.0]\n"
    )
    scene = load_scene(tmp_path / "mine.toml")
    assert scene.name == "mine"
    # Heading 90 deg: the scene's -x direction becomes the world's +y; the start is the origin.
    hits = _first_hits(scene, (0.0, 0.0, 0.5), (0.0, 1.0, 0.0), n=3)
    np.testing.assert_allclose(hits, [4.5, 5.5, 9.5], atol=1e-4)  # the box, then the mesh pillar
    sim = run("simulate.duration_s=1.0", "device.beams_per_profile=300", *SMALL_TLS, scene=scene)
    assert sim.capture.n_valid > 0


def test_bad_scene_files_give_one_line_errors_naming_the_file(tmp_path):
    bad_key = tmp_path / "typo.toml"
    bad_key.write_text("[floor]\nx_m = [-1.0, 1.0]\ny_m = [-1.0, 1.0]\nreflectivty = 0.3\n")
    with pytest.raises(
        InputFileError, match=r"typo\.toml: invalid scene: floor\.reflectivty: unknown key"
    ) as err:
        load_scene(bad_key)
    assert "\n" not in str(err.value)
    broken = tmp_path / "broken.toml"
    broken.write_text("[floor\n")
    with pytest.raises(InputFileError, match=r"broken\.toml: not valid TOML"):
        load_scene(broken)
    empty = tmp_path / "empty.toml"
    empty.write_text('name = "nothing"\n')
    with pytest.raises(
        InputFileError, match=r"empty\.toml: .*needs a \[floor\] table or at least one \[\[mesh\]\]"
    ):
        load_scene(empty)
    missing_mesh = tmp_path / "ref.toml"
    missing_mesh.write_text('[[mesh]]\nfile = "nowhere.ply"\n')
    with pytest.raises(InputFileError, match=r"ref\.toml: mesh file .*nowhere\.ply not found"):
        load_scene(missing_mesh)
    o3d = import_open3d()
    points = tmp_path / "points.ply"
    pcd = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.random.default_rng(0).random((50, 3)))
    )
    assert o3d.io.write_point_cloud(str(points), pcd)
    with pytest.raises(InputFileError, match=r"points\.ply: holds no triangles"):
        load_scene(points)
    with pytest.raises(InputFileError, match=r"gone\.ply: scene file not found"):
        load_scene(tmp_path / "gone.ply")
    with pytest.raises(ConfigError, match=r"unknown scene 'garage'.*carpark"):
        load_scene("garage")
    bad_door = tmp_path / "door.toml"
    bad_door.write_text(
        "[floor]\nx_m = [-1.0, 1.0]\ny_m = [-1.0, 1.0]\n"
        "[[wall]]\nfrom_m = [0.0, 0.0]\nto_m = [0.0, 2.0]\ndoors = [{ at_m = 1.5, width_m = 1.0, depth_m = 0.1 }]\n"
    )
    with pytest.raises(
        InputFileError, match=r"door\.toml: invalid scene: door at 1\.5 m does not fit"
    ):
        load_scene(bad_door)


def test_builtin_scenes_include_the_empty_car_park_and_the_yard():
    assert {"carpark", "carpark-empty", "hallway", "yard"} <= set(builtin_scenes())


def test_empty_car_park_is_the_car_park_without_its_cars():
    """carpark-empty extends carpark.toml and drops the cars: a ray across a bay that meets a
    car in the car park meets the wall behind it instead; the pillars, the floor and everything
    else are the same."""
    full, empty = carpark(), load_scene("carpark-empty")
    assert empty.name == "carpark-empty"
    assert 0 < len(full.triangles) - len(empty.triangles) < 0.2 * len(full.triangles)
    assert empty.floor_extent_xy == full.floor_extent_xy
    x, y = np.linspace(-10, 10, 21), np.linspace(-5, 45, 21)
    np.testing.assert_array_equal(empty.floor.height_m(x, y), full.floor.height_m(x, y))
    across = ((0.0, 4.5, 0.8), (1.0, 0.0, 0.0))  # along x through the first car of a bay row
    assert _first_hits(full, *across, n=1)[0] < 7.0
    assert _first_hits(empty, *across, n=1)[0] > 14.0
    pillars = _first_hits(empty, (3.55, -5.0, 1.0), (0.0, 1.0, 0.0))
    np.testing.assert_allclose(np.diff(pillars[0::2][:5]), 7.81, atol=1e-4)


def test_scene_extends_merges_tables_and_drops_objects(tmp_path):
    (tmp_path / "base.toml").write_text(
        'name = "base"\n[floor]\nx_m = [-3.0, 3.0]\ny_m = [-1.0, 10.0]\nreflectivity = 0.3\n'
        "[ceiling]\nz_m = 2.5\n"
        "[[box]]\nxy_m = [0.0, 5.0]\nsize_m = [0.5, 0.5, 1.0]\n"
        "[[car]]\nxy_m = [2.0, 4.0]\n"
    )
    (tmp_path / "child.toml").write_text(
        'extends = "base.toml"\ndrop = ["car", "ceiling"]\n'
        "[floor]\nreflectivity = 0.8\n"
        "[[box]]\nxy_m = [0.0, 8.0]\nsize_m = [0.5, 0.5, 1.0]\n"
    )
    child = load_scene(tmp_path / "child.toml")
    assert child.name == "child"  # the name is not inherited
    hits = _first_hits(child, (0.0, 0.0, 0.5), (0.0, 1.0, 0.0), n=4)
    np.testing.assert_allclose(hits[[0, 2]], [4.75, 7.75], atol=1e-4)  # both boxes
    assert np.isinf(cast(child, np.array([[0, 0, 1.0, 0, 0, 1]], np.float32))[0][0])  # no ceiling
    assert np.isinf(cast(child, np.array([[0, 4, 0.5, 1, 0, 0]], np.float32))[0][0])  # no car
    flat = np.abs(child.vertices_xyz[child.triangles][:, :, 2]).max(axis=1) < 1e-9
    assert np.median(child.reflectivity[flat]) == pytest.approx(0.8, rel=0.1)  # [floor] merged
    (tmp_path / "bad.toml").write_text('extends = "base.toml"\ndrop = ["cars"]\n')
    with pytest.raises(InputFileError, match=r"bad\.toml: invalid scene: drop: cars"):
        load_scene(tmp_path / "bad.toml")
    (tmp_path / "loop.toml").write_text('extends = "loop.toml"\n')
    with pytest.raises(InputFileError, match="extends this file again"):
        load_scene(tmp_path / "loop.toml")
    (tmp_path / "orphan.toml").write_text('extends = "nowhere.toml"\n')
    with pytest.raises(InputFileError, match=r"orphan\.toml: invalid scene: extends: .*nowhere"):
        load_scene(tmp_path / "orphan.toml")


def test_yard_is_open_to_the_sky():
    """The yard has no ceiling: beams up into the sky are lost, the floor and the facade return;
    its floor is about 20 m x 60 m and gently sloped; a capture there works."""
    yard = load_scene("yard")
    (x0, x1), (y0, y1) = yard.floor_extent_xy
    assert 18 < x1 - x0 < 26 and 55 < y1 - y0 < 70
    z = yard.floor.height_m(np.array([-5.0, 5.0, 0.0]), np.array([10.0, 10.0, 40.0]))
    assert 0.02 < np.ptp(z) < 0.5
    up = np.array([[0.0, 5.0, 1.0, 0.0, 0.0, 1.0], [0.0, 5.0, 1.0, -1.0, 0.0, 0.0]], np.float32)
    t_hit = cast(yard, up)[0]
    assert np.isinf(t_hit[0]) and 7.5 < t_hit[1] < 8.5  # sky; the facade 8 m to the left
    sim = run(*QUIET, "simulate.duration_s=2.0", "device.beams_per_profile=300", scene=yard)
    cap = sim.capture
    zenith = np.abs(cap.angle_rad[0]) < 0.3
    assert not cap.valid[0, zenith].any()  # upright at the start: the up channel sees sky
    assert 0.3 < cap.valid.mean() < 0.9
    d = yard.distance_to_surface_m(sim.truth_cloud.points_xyz)
    assert np.max(d) < 1e-4


def test_load_floor_equals_the_scene_floor():
    for name in ("carpark", "yard"):
        scene = load_scene(name, relief_scale=0.7)
        floor, extent = load_floor(name, relief_scale=0.7)
        x, y = np.linspace(-4, 4, 9), np.linspace(0, 40, 9)
        np.testing.assert_array_equal(floor.height_m(x, y), scene.floor.height_m(x, y))
        assert extent == scene.floor_extent_xy
