"""A model folder that ships only its encoder gets its codebook built once, on first use, in the codebook
cache, and the same codebook as a folder that ships one; a retrained encoder never meets the old codebook."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from rbpose.aae.codebook import CODEBOOK_JSON, CODEBOOK_NPZ, ModelFolderError, RotationCodebook, codebook_location
from rbpose.aae.codebook_build import ensure_codebook
from rbpose.aae.model_folder import load_model


@pytest.fixture()
def encoder_only(tmp_path, tiny_run, monkeypatch):
    """A copy of the tiny model without its codebook, and an empty assets folder for the cache."""
    _, result = tiny_run
    folder = tmp_path / "box_model"
    shutil.copytree(result.out_dir, folder, ignore=shutil.ignore_patterns("cache", "checkpoint.pt", "codebook.*"))
    monkeypatch.setenv("RBPOSE_ASSETS", str(tmp_path / "assets"))
    return folder, result.out_dir


def test_a_folder_without_codebook_gets_one_built_once_in_the_cache(encoder_only):
    folder, shipped = encoder_only
    where = codebook_location(folder)
    assert where.parent == (folder.parent / "assets" / "codebooks") and not where.exists()
    with pytest.raises(ModelFolderError, match="no codebook"):
        RotationCodebook.load(folder)  # the numpy-only loader (filter process) does not build

    cb = load_model(folder).codebook
    assert (where / CODEBOOK_NPZ).is_file() and not (folder / CODEBOOK_NPZ).exists()
    ref = RotationCodebook.load(shipped)
    assert cb.size == ref.size and cb.encoder_sha256 == ref.encoder_sha256
    assert np.array_equal(cb.quaternions, ref.quaternions) and np.array_equal(cb.neighbours, ref.neighbours)
    assert np.abs(cb.codes.astype(np.float32) - ref.codes.astype(np.float32)).max() < 2e-3

    stamp = (where / CODEBOOK_NPZ).stat().st_mtime_ns
    assert RotationCodebook.load(folder).size == cb.size  # now the numpy loader finds it
    ensure_codebook(folder, progress=False)
    assert (where / CODEBOOK_NPZ).stat().st_mtime_ns == stamp  # not rebuilt


def test_another_encoder_gets_another_cache_entry(encoder_only):
    folder, _ = encoder_only
    first = codebook_location(folder)
    meta = json.loads((folder / "model.json").read_text())
    meta["encoder_sha256"] = "0" * 64
    (folder / "model.json").write_text(json.dumps(meta))
    assert codebook_location(folder) != first


def test_a_folder_that_ships_its_codebook_is_read_in_place(tiny_run):
    _, result = tiny_run
    assert codebook_location(result.out_dir) == result.out_dir
    assert (result.out_dir / CODEBOOK_JSON).is_file()


def test_a_damaged_cache_entry_is_rebuilt(encoder_only):
    folder, _ = encoder_only
    size = load_model(folder).codebook.size
    where = codebook_location(folder)
    (where / CODEBOOK_NPZ).write_bytes(b"not an npz")  # e.g. a disk filled up while it was written
    with pytest.raises(ModelFolderError, match="truncated or not an npz"):
        RotationCodebook.load(folder)
    assert load_model(folder).codebook.size == size
    assert RotationCodebook.load(folder).size == size


def test_a_vertex_coloured_model_trained_on_lifted_colours_is_warned_about(tmp_path, caplog):
    """Revision 1 of the renderer lifted vertex colours: a model trained on those renders gets a codebook its
    encoder never saw, and the build says so; a revision-2 model, or a textured mesh, builds silently."""
    from types import SimpleNamespace

    import trimesh

    from rbpose.aae.codebook_build import _warn_if_colours_changed
    from rbpose.scene.renderer import COLOUR_REVISION, RenderMesh
    from tests.scene.scene_fixtures import make_textured_box

    ball = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    ball.visual = trimesh.visual.ColorVisuals(ball, vertex_colors=np.tile([150, 55, 56, 255], (len(ball.vertices), 1)))
    coloured = SimpleNamespace(render_mesh=RenderMesh.from_trimesh(ball))
    textured = SimpleNamespace(render_mesh=RenderMesh.from_trimesh(make_textured_box()))
    old, new = {"train_stats": {}}, {"train_stats": {"render_colour_revision": COLOUR_REVISION}}
    with caplog.at_level("WARNING", logger="rbpose.codebook"):
        _warn_if_colours_changed(new, coloured, tmp_path)
        _warn_if_colours_changed(old, textured, tmp_path)
        assert not caplog.records
        _warn_if_colours_changed(old, coloured, tmp_path)
    assert len(caplog.records) == 1 and "colour revision 1" in caplog.text and "retrain" in caplog.text
