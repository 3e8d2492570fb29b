"""Test helpers for the scene tests: a tiny generated textured box (no download needed)."""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import trimesh
from PIL import Image

# one distinct colour per box face (+x, -x, +y, -y, +z, -z), RGB 0-255
FACE_COLOURS = np.array(
    [[220, 40, 40], [40, 200, 40], [40, 40, 220], [220, 220, 40], [40, 220, 220], [220, 40, 220]], np.uint8
)


def make_textured_box(extents=(0.08, 0.06, 0.1), origin=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """A box (metres) whose six faces show six flat colours through a texture atlas (2x3 tiles).

    The box spans ``origin + [-e/2, e/2]`` in its own frame, so the mesh frame is offset from its centre
    when ``origin`` is non-zero (like the YCB scans).
    """
    e = np.asarray(extents, dtype=np.float64) / 2
    o = np.asarray(origin, dtype=np.float64)
    verts, faces, uvs = [], [], []
    tile = 64
    img = np.zeros((2 * tile, 3 * tile, 3), np.uint8)
    for k, (axis, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)]):
        a1, a2 = [i for i in range(3) if i != axis]
        corners = []
        for s1, s2 in [(-1, -1), (1, -1), (1, 1), (-1, 1)]:
            p = np.zeros(3)
            p[axis] = sign * e[axis]
            p[a1] = s1 * e[a1]
            p[a2] = s2 * e[a2]
            corners.append(p + o)
        row, col = divmod(k, 3)
        img[row * tile : (row + 1) * tile, col * tile : (col + 1) * tile] = FACE_COLOURS[k]
        # uv: OpenGL convention (v up), tile centre region to avoid bleeding between tiles
        u0, u1 = (col * tile + 8) / (3 * tile), ((col + 1) * tile - 8) / (3 * tile)
        v_top = 1 - (row * tile + 8) / (2 * tile)
        v_bot = 1 - ((row + 1) * tile - 8) / (2 * tile)
        base = len(verts)
        verts += corners
        uvs += [(u0, v_bot), (u1, v_bot), (u1, v_top), (u0, v_top)]
        n = np.zeros(3)
        n[axis] = sign
        tri = [(0, 1, 2), (0, 2, 3)]
        c = np.asarray(corners)
        if np.dot(np.cross(c[1] - c[0], c[2] - c[0]), n) < 0:
            tri = [(0, 2, 1), (0, 3, 2)]
        faces += [(base + a, base + b, base + cc) for a, b, cc in tri]
    visual = trimesh.visual.TextureVisuals(uv=np.asarray(uvs), image=Image.fromarray(img))
    return trimesh.Trimesh(np.asarray(verts), np.asarray(faces), visual=visual, process=False)


def _edge(p: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Signed area telling on which side of the edge p0 -> p1 each point (..., 2) lies."""
    return (p1[0] - p0[0]) * (p[..., 1] - p0[1]) - (p1[1] - p0[1]) * (p[..., 0] - p0[0])


def rasterize_triangles(tris: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Boolean (H, W) image: pixel centres (integer coordinates) inside any of the 2D triangles (T, 3, 2).

    An independent reference for the renderer's silhouettes (OpenGL also samples coverage at pixel centres).
    """
    h, w = hw
    out = np.zeros(hw, bool)
    for a, b, c in np.asarray(tris, dtype=np.float64):
        x0, y0 = np.maximum(np.floor(np.minimum(np.minimum(a, b), c)), 0).astype(int)
        x1, y1 = np.minimum(np.ceil(np.maximum(np.maximum(a, b), c)), [w - 1, h - 1]).astype(int)
        if x1 < x0 or y1 < y0:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        p = np.stack([xs, ys], axis=-1).astype(np.float64)

        e0, e1, e2 = _edge(p, a, b), _edge(p, b, c), _edge(p, c, a)
        inside = ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
        out[y0 : y1 + 1, x0 : x1 + 1] |= inside
    return out
