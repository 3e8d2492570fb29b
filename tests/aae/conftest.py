"""Shared fixtures of the aae tests: a small textured box mesh (made with trimesh, no download needed)."""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402


def make_textured_box(extents=(0.06, 0.09, 0.13), seed: int = 0):
    """A box (metres) whose six faces carry different coloured patterns (a texture atlas), so that every
    rotation looks different. The mesh origin is offset from the box centre like the YCB scans."""
    import trimesh
    from PIL import Image

    rng = np.random.default_rng(seed)
    box = trimesh.creation.box(extents=extents)
    box.apply_translation([0.01, -0.02, extents[2] / 2])  # origin near the bottom, off-centre
    box.unmerge_vertices()
    # Texture atlas: 3 x 2 cells of 32 px, each a base colour with stripes and blobs.
    atlas = np.zeros((64, 96, 3), np.uint8)
    base = np.array([[220, 40, 40], [40, 200, 40], [40, 60, 220], [230, 210, 40], [200, 40, 200], [40, 210, 210]])
    for c in range(6):
        r0, c0 = (c // 3) * 32, (c % 3) * 32
        cell = np.tile(base[c], (32, 32, 1)).astype(np.int32)
        cell[:, : 4 + 4 * c] = 255 - cell[:, : 4 + 4 * c]  # a stripe whose width identifies the face
        cell[4:12, 20:28] = rng.integers(0, 255, 3)
        atlas[r0:r0 + 32, c0:c0 + 32] = np.clip(cell, 0, 255)
    normals = box.face_normals
    uv = np.zeros((len(box.vertices), 2))
    lo, hi = box.bounds
    for f, n in zip(box.faces, normals, strict=True):
        ax = int(np.argmax(np.abs(n)))
        cell = 2 * ax + (1 if n[ax] > 0 else 0)
        a, b = [i for i in range(3) if i != ax]
        for vi in f:
            p = box.vertices[vi]
            s = (p[a] - lo[a]) / (hi[a] - lo[a])
            t = (p[b] - lo[b]) / (hi[b] - lo[b])
            col, row = cell % 3, cell // 3
            uv[vi] = [(col + 0.1 + 0.8 * s) / 3.0, 1.0 - (row + 0.1 + 0.8 * t) / 2.0]
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(atlas))
    return box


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
