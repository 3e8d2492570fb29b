"""Shared fixtures of the aae tests: a small textured box mesh (no download needed) and a tiny trained model."""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402
from aae_fixtures import make_textured_box, tiny_config  # noqa: E402


@pytest.fixture(scope="session")
def textured_box():
    return make_textured_box()


@pytest.fixture(scope="session")
def box_mesh_file(tmp_path_factory, textured_box):
    path = tmp_path_factory.mktemp("mesh") / "tbox.glb"
    textured_box.export(path)
    return path


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    yield


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, box_mesh_file):
    """A tiny training run on the textured box (30 iterations, batch 16, 64 views, 30° codebook)."""
    from rbpose.aae.train import train

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("tiny_model")
    cfg = tiny_config(box_mesh_file, iters=30)
    result = train(cfg, out, progress=False)
    assert result.status == "done"
    return cfg, result
