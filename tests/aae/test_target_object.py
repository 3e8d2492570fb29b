"""A user's mesh as training sees it: vertex colours reach the training renders, millimetres become metres,
``--name`` names the object, and a mesh inside the assets folder is found again from another checkout."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from rbpose.aae.target_object import object_from_meta, resolve_object
from rbpose.aae.views import ViewRenderer, choose_geometry
from tests.scene.lmo_fixtures import l_shape, plain_box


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


def test_a_bop_model_trains_with_the_symmetry_its_dataset_states(tmp_path):
    """A mesh inside a BOP models folder takes the symmetries of the ``models_info.json`` beside it (the egg box
    of LM-O turned by 180° is the same pose); other meshes have none; a broken file is an error naming it."""
    models = tmp_path / "models"
    models.mkdir()
    for oid in (5, 10):
        (models / f"obj_{oid:06d}.ply").write_bytes(l_shape().export(file_type="ply"))
    half = np.diag([-1.0, -1.0, 1.0, 1.0])
    (models / "models_info.json").write_text(json.dumps(
        {"5": {"diameter": 150.0}, "10": {"diameter": 150.0, "symmetries_discrete": [half.reshape(-1).tolist()]}}))
    egg = resolve_object(mesh_path=models / "obj_000010.ply", units="mm")
    assert egg.symmetry["type"] == "discrete"
    np.testing.assert_allclose(np.reshape(egg.symmetry["rotations"][0], (3, 3)), half[:3, :3], atol=1e-9)
    assert resolve_object(mesh_path=models / "obj_000005.ply", units="mm").symmetry == {"type": "none"}
    (models / "part.ply").write_bytes(l_shape().export(file_type="ply"))
    assert resolve_object(mesh_path=models / "part.ply", units="mm").symmetry == {"type": "none"}
    (models / "models_info.json").write_text("{broken")
    with pytest.raises(ValueError, match="models_info.json"):
        resolve_object(mesh_path=models / "obj_000010.ply", units="mm")


def test_a_registry_object_declared_discrete_gets_the_rotations_of_its_mesh(tmp_path, caplog):
    """``rbpose object import --symmetry discrete``: the rotations are found from the mesh (a box: a half turn);
    an L-shaped part declared symmetric has none, which is said, and it trains without one."""
    from rbpose.scene.objects import import_object

    box, ell = tmp_path / "box.ply", tmp_path / "ell.ply"
    box.write_bytes(plain_box().export(file_type="ply"))
    ell.write_bytes(l_shape().export(file_type="ply"))
    import_object(box, "sym_box", units="mm", root=tmp_path / "assets", symmetry="discrete")
    import_object(ell, "sym_ell", units="mm", root=tmp_path / "assets", symmetry="discrete")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RBPOSE_ASSETS", str(tmp_path / "assets"))
        sym = resolve_object(name="sym_box").symmetry
        with caplog.at_level("WARNING", logger="rbpose.train"):
            assert resolve_object(name="sym_ell").symmetry == {"type": "none"}
    assert sym["type"] == "discrete"
    R = np.reshape(sym["rotations"][0], (3, 3))
    assert np.isclose(np.trace(R), -1.0, atol=1e-6)  # a half turn
    assert "no rotation maps its mesh onto itself" in caplog.text
