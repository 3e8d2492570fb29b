"""Discrete symmetries found from a mesh's geometry."""

from __future__ import annotations

import json

import numpy as np

from rbpose.scene.symmetries import SYMMETRY_MAX_SURFACE_DISTANCE, discrete_symmetries
from tests.scene.lmo_fixtures import l_shape, plain_box


def test_symmetries_are_found_on_a_box_and_not_on_an_l_shape():
    """A box: the half turns about its three axes (a group of four); an L-shaped part: none."""
    box, ell = plain_box(), l_shape()
    syms, evidence = discrete_symmetries(box, float(np.linalg.norm(box.extents)))
    assert len(syms) == 3 and evidence[0]["mean_surface_distance_fraction"] < 0.01
    angles = [np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))) for T in syms]
    np.testing.assert_allclose(angles, 180.0, atol=1e-6)
    for T in syms:  # each maps the box's vertices onto its vertices
        moved = box.vertices @ T[:3, :3].T + T[:3, 3]
        assert np.abs(np.sort(moved, axis=0) - np.sort(box.vertices, axis=0)).max() < 1e-6
    syms, evidence = discrete_symmetries(ell, float(np.linalg.norm(ell.extents)))
    assert syms == [] and evidence[0]["mean_surface_distance_fraction"] > 2 * SYMMETRY_MAX_SURFACE_DISTANCE


def test_a_cube_has_the_24_rotations_of_its_group():
    import trimesh

    cube = trimesh.creation.box(extents=(50.0, 50.0, 50.0)).subdivide().subdivide()
    syms, _ = discrete_symmetries(cube, float(np.linalg.norm(cube.extents)))
    assert len(syms) == 23
    for T in syms:
        moved = cube.vertices @ T[:3, :3].T + T[:3, 3]
        assert np.abs(np.sort(moved, axis=0) - np.sort(cube.vertices, axis=0)).max() < 1e-6


def test_a_dataset_written_for_a_discrete_object_states_its_symmetry(tmp_path):
    """``rbpose synth`` of a registry object declared discretely symmetric: its ``models_info.json`` lists the
    rotations (mm), so evaluation scores it with ADD-S and MSSD over them."""
    from rbpose.scene.bop import write_models
    from rbpose.scene.objects import import_object

    mesh = tmp_path / "box.ply"
    mesh.write_bytes(plain_box().export(file_type="ply"))
    info = import_object(mesh, "sym_box", units="mm", root=tmp_path / "assets", symmetry="discrete", bop_id=150)
    models = write_models(tmp_path / "ds", [info])
    entry = json.loads((models / "models_info.json").read_text())["150"]
    T = np.reshape(entry["symmetries_discrete"][0], (4, 4))
    assert np.isclose(np.trace(T[:3, :3]), -1.0, atol=1e-6)  # a half turn
