"""A user's mesh as training sees it: vertex colours reach the training renders, millimetres become metres,
``--name`` names the object, and a mesh inside the assets folder is found again from another checkout."""

from __future__ import annotations

import json
import shutil

import numpy as np

from rbpose.aae.target_object import object_from_meta, resolve_object
from rbpose.aae.views import ViewRenderer, choose_geometry
from tests.scene.lmo_fixtures import l_shape


def test_vertex_colours_reach_the_training_renders(tmp_path):
    path = tmp_path / "obj_000001.ply"
    path.write_bytes(l_shape(40.0, colour=(200, 30, 30)).export(file_type="ply"))
    target = resolve_object(mesh_path=path, units="mm", mesh_name="red_part")
    assert target.name == "red_part"
    assert 0.1 < target.diameter_m < 0.2  # 120 x 100 x 40 mm: mm became metres
    geometry = choose_geometry(target.vertices, target.diameter_m, 64)
    vr = ViewRenderer(target.render_mesh, geometry)
    try:
        rgba = vr.render(np.eye(3))
    finally:
        vr.close()
    on = rgba[..., 3] > 0
    mean = rgba[..., :3][on].astype(float).mean(axis=0)
    assert on.mean() > 0.1
    assert mean[0] > 2 * mean[1] and mean[0] > 2 * mean[2], mean  # red (lit), not the untextured grey


def test_a_mesh_in_the_assets_folder_is_found_from_its_relative_path(tmp_path, monkeypatch):
    old, new = tmp_path / "old_assets", tmp_path / "new_assets"
    (old / "lmo" / "models").mkdir(parents=True)
    mesh = old / "lmo" / "models" / "obj_000005.ply"
    mesh.write_bytes(l_shape().export(file_type="ply"))
    monkeypatch.setenv("RBPOSE_ASSETS", str(old))
    target = resolve_object(mesh_path=mesh, units="mm", mesh_name="lmo_can")
    assert target.source["asset"] == "lmo/models/obj_000005.ply"
    meta = json.loads(json.dumps({**target.to_json(), "source": target.source}))
    shutil.move(str(old), str(new))  # another machine: the absolute path is gone
    monkeypatch.setenv("RBPOSE_ASSETS", str(new))
    again = object_from_meta(meta)
    assert again.name == "lmo_can" and np.allclose(again.vertices, target.vertices)
