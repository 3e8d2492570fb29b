"""A tiny real training run (textured box made with trimesh): loss, folder contents, reload, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from aae_fixtures import tiny_config

from rbpose.aae.codebook import RotationCodebook
from rbpose.aae.codebook_build import encode_grid_views
from rbpose.aae.model import load_encoder
from rbpose.aae.model_folder import geometry_from_meta, load_model
from rbpose.aae.target_object import object_from_meta
from rbpose.aae.train import train
from rbpose.aae.views import ViewRenderer


def test_loss_decreases(tiny_run):
    _, result = tiny_run
    losses = result.losses
    assert len(losses) == 30
    assert np.mean(losses[-5:]) < 0.9 * np.mean(losses[:5]), (losses[:5], losses[-5:])


def test_folder_is_complete_and_described(tiny_run):
    _, result = tiny_run
    out = result.out_dir
    for name in ("model.json", "encoder.pt", "decoder.pt", "codebook.npz", "codebook.json", "preview.png",
                 "checkpoint.pt", "cache/views.npz"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "model.json").read_text())
    assert meta["profile"] == "fast" and meta["input_size"] == 64 and meta["filters"] == [32, 64, 64, 128]
    assert meta["object"]["name"] == "tbox" and meta["geometry"]["crop_side_px"] > 0
    assert (out / "encoder.pt").stat().st_size < 3_000_000  # fp16 weights
    cb = RotationCodebook.load(out)
    assert cb.encoder_sha256 == meta["encoder_sha256"] and cb.spacing_deg == 30.0
    assert cb.codes.dtype == np.float16 and cb.neighbours.shape[1] == 26


def test_saved_model_reloads_bit_identically(tiny_run):
    _, result = tiny_run
    a, b = load_model(result.out_dir), load_model(result.out_dir)
    crops = np.random.default_rng(1).integers(0, 256, (7, 64, 64, 3), dtype=np.uint8)
    assert torch.equal(a.encoder.encode(crops), b.encoder.encode(crops))
    # Re-rendering and re-encoding the codebook views reproduces the stored codes exactly.
    meta = a.meta
    target = object_from_meta(meta["object"])
    vr = ViewRenderer(target.render_mesh, geometry_from_meta(meta))
    try:
        q, codes = encode_grid_views(vr, load_encoder(result.out_dir), a.codebook.spacing_deg, progress=False)
    finally:
        vr.close()
    assert np.array_equal(q, a.codebook.quaternions)
    assert np.array_equal(codes.astype(np.float16), a.codebook.codes)


def test_resume_continues_exactly(tmp_path, box_mesh_file, tiny_run):
    """15 iterations, then a resumed run up to 30, give the same losses as 30 in one go (same seed)."""
    _, full = tiny_run
    first = train(tiny_config(box_mesh_file, iters=15, build_codebook=False), tmp_path, progress=False)
    assert first.status == "done" and first.iteration == 15
    second = train(tiny_config(box_mesh_file, iters=30, build_codebook=False), tmp_path, resume=True,
                   progress=False)
    assert second.iteration == 30
    assert np.allclose(second.losses, full.losses, rtol=1e-5), (second.losses[14:18], full.losses[14:18])


def test_relit_inputs_are_cached_recorded_and_a_checkpoint_keeps_its_setting(tmp_path, box_mesh_file):
    """With relit renders the run caches them and records the setting; a checkpoint made with them refuses to
    continue without them (the resumed run would train on other inputs)."""
    run = train(tiny_config(box_mesh_file, iters=6, build_codebook=False, relit_per_view=1), tmp_path,
                progress=False)
    assert run.status == "done" and np.isfinite(run.losses).all()
    with np.load(tmp_path / "cache" / "relit.npz") as z:
        assert z["relit"].shape == (64, 1, 64, 64, 3)
    meta = json.loads((tmp_path / "model.json").read_text())
    assert meta["training"]["relit_per_view"] == 1 and meta["training"]["p_relit"] == 0.75
    with pytest.raises(ValueError, match="relit_per_view"):
        train(tiny_config(box_mesh_file, iters=12, build_codebook=False), tmp_path, resume=True, progress=False)
