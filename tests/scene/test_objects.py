"""Object registry, YCB meshes (.msh reading, texture orientation) and user mesh import."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh
from PIL import Image

from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix, project_points
from rbpose.scene.assets import ensure_assets
from rbpose.scene.objects import (
    YCB_OBJECTS,
    MeshImportError,
    UnknownObjectError,
    UntexturedMeshWarning,
    get_object,
    import_object,
    list_objects,
    load_mesh,
    read_msh,
)
from rbpose.scene.renderer import RenderMesh
from tests.scene.scene_fixtures import FACE_COLOURS, make_textured_box, rasterize_triangles


def test_lookup_by_name_id_and_prefix():
    assert get_object("006_mustard_bottle").bop_id == 5
    assert get_object(15).name == "035_power_drill"
    assert get_object("003").name == "003_cracker_box"
    assert [o.bop_id for o in list_objects()[:10]] == [1, 2, 3, 4, 5, 6, 7, 8, 9, 15]
    can = get_object("005_tomato_soup_can")
    assert can.symmetry == "continuous" and can.symmetry_axis == (0.0, 0.0, 1.0)
    assert get_object("003_cracker_box").symmetry == "none"
    assert abs(get_object(1).diameter_m - 0.172) < 1e-9


def test_unknown_object_is_a_key_error_listing_known_names():
    with pytest.raises(UnknownObjectError) as e:
        get_object("999_banana")
    assert isinstance(e.value, KeyError)
    assert "006_mustard_bottle" in str(e.value) and "999_banana" in str(e.value)
    with pytest.raises(UnknownObjectError):
        get_object(42)


def test_broken_msh_files_raise(tmp_path):
    p = tmp_path / "bad.msh"
    p.write_bytes(np.array([10, 0, 10, 5], np.int32).tobytes() + b"\0" * 12)
    with pytest.raises(MeshImportError, match="not a valid .msh"):
        read_msh(p)
    with pytest.raises(FileNotFoundError):
        read_msh(tmp_path / "missing.msh")


@pytest.fixture(scope="module")
def assets():
    return ensure_assets()


def test_ycb_table_matches_meshes_and_textures_are_not_scrambled(assets):
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    for name in YCB_OBJECTS:
        info = get_object(name)
        v, uv, f = read_msh(info.mesh_path)
        assert len(f) == 16384
        assert np.allclose(v.min(0), info.bbox_min_m, atol=2e-5)
        assert np.allclose(v.max(0) - v.min(0), info.extents_m, atol=2e-5)
        assert abs(pdist(v[ConvexHull(v).vertices]).max() - info.diameter_m) < 1e-3
        # The atlas' unused area is black. With the right v orientation (v' = 1 - v) almost no vertex
        # samples it; with the stored top-down v, 13-48 % do (measured).
        tex = np.asarray(Image.open(info.texture_path).convert("RGB").reduce(4))
        h, w = tex.shape[:2]
        x = np.clip(np.round(uv[:, 0] * (w - 1)).astype(int), 0, w - 1)
        y = np.clip(np.round((1 - uv[:, 1]) * (h - 1)).astype(int), 0, h - 1)
        black = tex[y, x].astype(int).sum(axis=1) < 15
        assert black.mean() < 0.02, name


def test_rendered_ycb_object_matches_projected_mesh(assets, renderer):
    info = get_object("006_mustard_bottle")
    mesh = RenderMesh.from_object(info, max_texture_px=512)
    K = np.array([[280.0, 0, 158.2], [0, 280.0, 121.9], [0, 0, 1]])
    T = pose_matrix(axis_angle_to_matrix(np.array([1.3, 0.4, -0.3])), [0.02, -0.01, 0.55])
    out = renderer.render([(mesh, T)], K)
    uv = project_points(mesh.vertices @ T[:3, :3].T + T[:3, 3], K)
    sil = rasterize_triangles(uv[mesh.trimesh.faces], out.mask.shape)
    m = out.mask == 1
    assert (m & sil).sum() / (m | sil).sum() > 0.99
    # lit colours of the mustard bottle are yellow: R, G high, B low
    r, g, b = out.rgb[m].mean(axis=0)
    assert r > 120 and g > 100 and b < 0.6 * g


def _export_textured_obj(folder):
    box = make_textured_box(extents=(80, 60, 100), origin=(10, -20, 30))  # millimetres
    box.export(folder / "box.obj")
    return box


def test_import_obj_with_texture_in_mm_keeps_the_mesh_frame(tmp_path, renderer):
    src = tmp_path / "src"
    src.mkdir()
    box = _export_textured_obj(src)
    assert (src / "box.obj").exists() and any(src.glob("*.png"))
    info = import_object(src / "box.obj", "my_box", units="mm", root=tmp_path / "assets")
    assert info.source == "user" and info.bop_id >= 100 and info.source_units == "mm"
    mesh = load_mesh(info)
    # never centred: the same points, scaled to metres
    assert np.allclose(np.sort(mesh.vertices, axis=0)[[0, -1]], np.sort(box.vertices / 1000, axis=0)[[0, -1]],
                       atol=1e-6)
    assert np.allclose(info.center_m, [0.010, -0.020, 0.030], atol=1e-6)
    assert abs(info.diameter_m - np.linalg.norm([0.08, 0.06, 0.1])) < 1e-6
    # listed and found by name; renders with the texture colours (the -z face faces the camera)
    assert get_object("my_box", root=tmp_path / "assets").mesh_path == info.mesh_path
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    out = renderer.render([(RenderMesh.from_object(info), pose_matrix(np.eye(3), [-0.01, 0.02, 0.5]))], K,
                          flat=True)
    centre = out.rgb[115:125, 155:165].reshape(-1, 3)
    assert np.abs(np.median(centre, axis=0) - FACE_COLOURS[5]).max() <= 4
    with pytest.raises(FileExistsError):
        import_object(src / "box.obj", "my_box", units="mm", root=tmp_path / "assets")
    import_object(src / "box.obj", "my_box", units="mm", root=tmp_path / "assets", overwrite=True)


def test_import_ply_vertex_colours_and_glb(tmp_path, renderer):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    red = np.tile([200, 30, 30, 255], (len(sphere.vertices), 1))
    sphere.visual = trimesh.visual.ColorVisuals(sphere, vertex_colors=red)
    sphere.export(tmp_path / "ball.ply")
    box = make_textured_box()
    box.export(tmp_path / "box.glb")
    root = tmp_path / "assets"
    with warnings.catch_warnings():
        warnings.simplefilter("error", UntexturedMeshWarning)
        ball = import_object(tmp_path / "ball.ply", "ball", units="m", root=root)
        glb = import_object(tmp_path / "box.glb", "glb_box", root=root)
    assert glb.bop_id == ball.bop_id + 1
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    out = renderer.render([(RenderMesh.from_object(ball), pose_matrix(np.eye(3), [0, 0, 0.4]))], K, flat=True)
    assert np.abs(np.median(out.rgb[out.mask == 1], axis=0) - [200, 30, 30]).max() <= 3
    out = renderer.render([(RenderMesh.from_object(glb), pose_matrix(np.eye(3), [0, 0, 0.4]))], K, flat=True)
    assert np.abs(np.median(out.rgb[out.mask == 1], axis=0) - FACE_COLOURS[5]).max() <= 4
    assert {o.name for o in list_objects(root)} >= {"ball", "glb_box", "006_mustard_bottle"}


def test_untextured_mesh_warns_and_renders_grey(tmp_path, renderer):
    trimesh.creation.box((0.1, 0.1, 0.1)).export(tmp_path / "plain.stl")
    with pytest.warns(UntexturedMeshWarning, match="flat grey"):
        info = import_object(tmp_path / "plain.stl", "plain", root=tmp_path / "assets")
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    out = renderer.render([(RenderMesh.from_object(info), pose_matrix(np.eye(3), [0, 0, 0.5]))], K, flat=True)
    px = out.rgb[out.mask == 1]
    assert np.all(px == px[0]) and px[0][0] == px[0][1] == px[0][2]


def test_import_errors(tmp_path):
    root = tmp_path / "assets"
    good = tmp_path / "b.ply"
    trimesh.creation.box().export(good)
    with pytest.raises(ValueError, match="unknown units"):
        import_object(good, "x", units="furlong", root=root)
    empty = tmp_path / "empty.obj"
    empty.write_text("")
    with pytest.raises(MeshImportError, match="empty"):
        import_object(empty, "x", root=root)
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x01\x02")
    with pytest.raises(MeshImportError):
        import_object(junk, "x", root=root)
    no_faces = tmp_path / "points.obj"
    no_faces.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshImportError):
        import_object(no_faces, "x", root=root)
    with pytest.raises(FileNotFoundError):
        import_object(tmp_path / "nope.obj", "x", root=root)
    with pytest.raises(MeshImportError, match="unsupported"):
        import_object(_touch(tmp_path / "m.txt"), "x", root=root)
    with pytest.raises(ValueError, match="invalid object name"):
        import_object(good, "bad name/..", root=root)
    with pytest.raises(ValueError, match="built-in"):
        import_object(good, "006_mustard_bottle", root=root)
    assert not (root / "objects" / "x").exists()


def _touch(p):
    p.write_text("x")
    return p
