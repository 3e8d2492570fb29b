"""Helpers of the aae tests (importable by name: ``from aae_fixtures import ...``)."""

from __future__ import annotations

import numpy as np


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


def tiny_config(mesh_file, iters: int, **kw):
    from rbpose.aae.train import TrainConfig

    return TrainConfig(mesh_path=str(mesh_file), units="m", profile="fast", iters=iters, batch_size=16,
                       n_views=64, seed=3, checkpoint_every=10, spacing_deg=30.0, threads=1, **kw)
