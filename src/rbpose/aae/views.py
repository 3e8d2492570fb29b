"""Rendered object views in the codebook geometry, the in-plane warp, and the training-view cache.

Codebook geometry (docs/algorithm.md §4, docs/CONTRACTS.md): the object's reference point ``center_m`` (its
bounding-box centre, object frame; YCB meshes have their origin near the bottom, up to 12 cm away) at
t = (0, 0, d_render), i.e. ``T_cam_obj = [R | (0, 0, d) − R · center_m]``, seen by a camera of focal
``f_ref``, a square crop of side ``crop_side_px`` centred on the principal point, resized to ``input_size``.
We render that crop directly: an image of ``render_size = render_scale · input_size`` pixels with focal
``f_ref · render_size / crop_side_px`` and principal point at the image centre ((R − 1) / 2, pixel centres at
integers), then area-downsample to ``input_size`` (anti-aliased). Output pixel j of the crop samples
``u = cx − s/2 + (j + 0.5) · s / S``, the convention of ``rbpose.gpu_worker.crops``.

Views are RGBA uint8 (S, S, 4): RGB on black (premultiplied by coverage), alpha = object coverage.

In-plane rotations ``Rz(γ) @ R`` of an object on the optical axis are image rotations about the principal
point (:func:`inplane_warp`), so each viewing direction is rendered once; the crop is large enough that the
object stays inside its inscribed circle under any in-plane rotation.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from rbpose.aae.augment import geometric_jitter
from rbpose.aae.so3_grid import view_rotation
from rbpose.common.geometry import pose_matrix

__all__ = [
    "ViewGeometry",
    "choose_geometry",
    "ViewRenderer",
    "inplane_warp",
    "TrainingViews",
    "load_or_render_training_views",
    "random_view_lights",
    "load_or_render_relit_views",
    "VIEWS_CACHE",
    "RELIT_CACHE",
]

VIEWS_CACHE = "cache/views.npz"


@dataclass(frozen=True)
class ViewGeometry:
    """Codebook / training view geometry: distances in metres, focal and crop side in pixels."""

    d_render_m: float
    f_ref_px: float
    crop_side_px: float
    input_size: int
    render_scale: int = 2
    center_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (self.d_render_m > 0 and self.f_ref_px > 0 and self.crop_side_px > 0):
            raise ValueError(f"view geometry needs positive d_render, f_ref, crop side, got {self}")
        if self.input_size < 8 or self.render_scale < 1:
            raise ValueError(f"bad input_size / render_scale in {self}")

    @property
    def render_size(self) -> int:
        return self.input_size * self.render_scale

    def render_K(self, crop_scale: float = 1.0) -> np.ndarray:
        """(3, 3) intrinsics rendering the crop (side ``crop_scale · crop_side_px``) at ``render_size``."""
        r = self.render_size
        f = self.f_ref_px * r / (self.crop_side_px * crop_scale)
        c = (r - 1) / 2.0
        return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])

    def pose(self, R: np.ndarray) -> np.ndarray:
        """``T_cam_obj`` (4, 4) of the view with rotation ``R`` (3, 3): ``center_m`` at (0, 0, d_render)."""
        R = np.asarray(R, dtype=np.float64)
        return pose_matrix(R, np.array([0.0, 0.0, self.d_render_m]) - R @ np.asarray(self.center_m))

    def to_json(self) -> dict:
        d = asdict(self)
        d["center_m"] = list(self.center_m)
        return d

    @classmethod
    def from_json(cls, d: dict) -> ViewGeometry:
        return cls(float(d["d_render_m"]), float(d["f_ref_px"]), float(d["crop_side_px"]), int(d["input_size"]),
                   int(d.get("render_scale", 2)), tuple(float(x) for x in d.get("center_m", (0, 0, 0))))


def choose_geometry(vertices_m: np.ndarray, diameter_m: float, input_size: int, f_ref_px: float = 500.0,
                    margin: float = 1.08, render_scale: int = 2,
                    center_m: np.ndarray | None = None) -> ViewGeometry:
    """Per-object geometry from its mesh.

    ``center_m`` (3,): the reference point put on the optical axis (default: the vertices' bounding-box
    centre). ``d_render = clip(5 · diameter, 0.5, 2.75)`` m rounded to 5 cm; the crop side is the diameter of
    the image circle containing every vertex under any rotation about ``center_m`` (radius r_max at distance
    d: image radius ``f · r / sqrt(d² − r²)``), times ``margin`` — about 1.1–1.2 × the projected diameter.
    """
    v = np.asarray(vertices_m, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise ValueError(f"vertices must be a finite (V, 3) array in metres, got {v.shape}")
    if not (diameter_m > 0):
        raise ValueError(f"diameter must be positive, got {diameter_m}")
    c = 0.5 * (v.min(0) + v.max(0)) if center_m is None else np.asarray(center_m, dtype=np.float64)
    r_max = float(np.linalg.norm(v - c, axis=1).max())
    d = round(float(np.clip(round(5.0 * diameter_m / 0.05) * 0.05, 0.5, 2.75)), 3)
    d = max(d, 2.0 * r_max)  # keep the camera well outside the object
    radius_px = f_ref_px * r_max / math.sqrt(d * d - r_max * r_max)
    crop = round(2.0 * radius_px * margin, 1)
    return ViewGeometry(d, float(f_ref_px), float(crop), int(input_size), int(render_scale),
                        tuple(float(x) for x in c))


def _area_down(img: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if img.shape[0] == size:
        return img
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


class ViewRenderer:
    """Renders RGBA views (S, S, 4) uint8 of one mesh in a :class:`ViewGeometry`.

    ``mesh``: a ``rbpose.scene.renderer.RenderMesh``. The renderer's default lights (ambient + a light along
    the optical axis) are invariant under in-plane rotations, which keeps the in-plane warp exact.
    """

    def __init__(self, mesh, geometry: ViewGeometry, renderer=None) -> None:
        from rbpose.scene.renderer import Renderer

        self.mesh = mesh
        self.geometry = geometry
        r = geometry.render_size
        self._own = renderer is None
        self.renderer = Renderer(r, r, msaa=False) if renderer is None else renderer

    def render(self, R: np.ndarray, crop_scale: float = 1.0, lights=None) -> np.ndarray:
        """RGBA view (S, S, 4) uint8 of the object with rotation ``R`` (3, 3), ``center_m`` at (0, 0, d);
        ``lights``: a ``rbpose.scene.renderer.Lights`` (default: the renderer's, which codebooks use)."""
        g = self.geometry
        T = g.pose(R)
        r = g.render_size
        out = self.renderer.render([(self.mesh, T)], g.render_K(crop_scale), width=r, height=r, lights=lights)
        alpha = (out.depth > 0).astype(np.float32)
        rgb = out.rgb.astype(np.float32) * alpha[..., None]
        rgba = np.concatenate([rgb, alpha[..., None] * 255.0], axis=2)
        rgba = _area_down(rgba, g.input_size)
        return np.clip(np.rint(rgba), 0, 255).astype(np.uint8)

    def render_many(self, rotations: np.ndarray, crop_scale: float = 1.0, progress: bool = False,
                    desc: str = "render views") -> np.ndarray:
        """RGBA views (N, S, S, 4) uint8 of rotations (N, 3, 3)."""
        from tqdm import tqdm

        rotations = np.asarray(rotations, dtype=np.float64)
        s = self.geometry.input_size
        out = np.empty((len(rotations), s, s, 4), np.uint8)
        for i in tqdm(range(len(rotations)), desc=desc, disable=not progress, unit="view", leave=False):
            out[i] = self.render(rotations[i], crop_scale)
        return out

    def close(self) -> None:
        if self._own:
            self.renderer.close()


def inplane_warp(views: torch.Tensor, gamma_deg: torch.Tensor, scale: torch.Tensor | None = None,
                 shift: torch.Tensor | None = None) -> torch.Tensor:
    """Warp float views (B, C, S, S) to the view of ``Rz(γ) @ R``: in-plane rotation by ``gamma_deg`` (B,)
    about the crop centre, plus an optional crop re-scale / shift (:func:`rbpose.aae.augment.crop_affine`)."""
    b = views.shape[0]
    scale = torch.ones(b) if scale is None else scale
    shift = torch.zeros(b, 2) if shift is None else shift
    return geometric_jitter(views, scale, shift, gamma_deg)


@dataclass
class TrainingViews:
    """Clean views at random viewing directions (in-plane angle 0): ``views`` (N, S, S, 4) uint8 RGBA,
    ``rotations`` (N, 3, 3) their ``R_view``, ``geometry``. In-plane rotation is added while training."""

    views: np.ndarray
    rotations: np.ndarray
    geometry: ViewGeometry


def load_or_render_training_views(out_dir: str | os.PathLike, view_renderer: ViewRenderer, n_views: int,
                                  seed: int, progress: bool = True) -> TrainingViews:
    """The training-view cache ``<out_dir>/cache/views.npz``, rendered (and saved) when missing or stale.

    Viewing directions are uniform on the sphere (seeded); a cache with the same geometry, count, seed and
    renderer colour revision is reused, so a resumed run does not re-render.
    """
    from rbpose.scene.renderer import COLOUR_REVISION

    path = Path(out_dir) / VIEWS_CACHE
    g = view_renderer.geometry
    key = np.array([g.d_render_m, g.f_ref_px, g.crop_side_px, g.input_size, g.render_scale, *g.center_m,
                    n_views, seed, COLOUR_REVISION])
    cached = _load_keyed(path, key, ("views", "rotations"))
    if cached is not None:
        return TrainingViews(cached["views"], cached["rotations"], g)
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n_views, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rotations = view_rotation(d)
    views = view_renderer.render_many(rotations, progress=progress, desc="render training views")
    _save_keyed(path, key, views=views, rotations=rotations.astype(np.float32))
    return TrainingViews(views, rotations.astype(np.float32), g)


RELIT_CACHE = "cache/relit.npz"
LIGHT_REVISION = 1
"""Bumped when :func:`random_view_lights` changes (the relit cache is keyed by it)."""


def random_view_lights(rng: np.random.Generator):
    """A random lighting for a training input (docs/algorithm.md §3): grey ambient U(0.05, 0.5) and a
    directional light of intensity U(1.5, 4) travelling at up to 80° from the optical axis (cos uniform, any
    azimuth), on 30 % of the draws a second one of U(0.5, 1.5). The codebook's views keep the renderer's
    default (ambient 0.5, 2 along the axis): a real scene is lit from wherever its lamps are, not from the
    camera, and its shading (bright tops, dark undersides, highlights) is what the encoder must see through."""
    from rbpose.scene.renderer import Light, Lights

    def one(lo: float, hi: float) -> Light:
        c = rng.uniform(math.cos(math.radians(80.0)), 1.0)
        phi = rng.uniform(0.0, 2.0 * math.pi)
        s = math.sqrt(max(0.0, 1.0 - c * c))
        return Light(direction=(s * math.cos(phi), s * math.sin(phi), c), intensity=float(rng.uniform(lo, hi)))

    lights = [one(1.5, 4.0)]
    if rng.random() < 0.3:
        lights.append(one(0.5, 1.5))
    a = float(rng.uniform(0.05, 0.5))
    return Lights(ambient=(a, a, a), lights=tuple(lights))


def load_or_render_relit_views(out_dir: str | os.PathLike, view_renderer: ViewRenderer, views: TrainingViews,
                               per_view: int, seed: int, progress: bool = True) -> np.ndarray:
    """``per_view`` randomly lit renders of each training view (:func:`random_view_lights`), RGB
    premultiplied by coverage like the views: (N, K, S, S, 3) uint8, cached in ``<out_dir>/cache/relit.npz``
    (keyed by the views, ``per_view``, seed and light revision). The silhouette is the view's own (same pose),
    so a relit render replaces only the input's colours; the target stays the codebook-lit view."""
    from tqdm import tqdm

    from rbpose.scene.renderer import COLOUR_REVISION

    path = Path(out_dir) / RELIT_CACHE
    n = len(views.rotations)
    key = np.array([n, per_view, seed, LIGHT_REVISION, COLOUR_REVISION,
                    float(np.asarray(views.rotations, np.float64).sum()), float(views.views[..., 3].mean())])
    cached = _load_keyed(path, key, ("relit",))
    if cached is not None:
        return cached["relit"]
    rng = np.random.default_rng([seed, 17])
    s = views.geometry.input_size
    relit = np.empty((n, per_view, s, s, 3), np.uint8)
    for i in tqdm(range(n), desc="render relit views", disable=not progress, unit="view", leave=False):
        for k in range(per_view):
            R = views.rotations[i].astype(np.float64)
            relit[i, k] = view_renderer.render(R, lights=random_view_lights(rng))[..., :3]
    _save_keyed(path, key, relit=relit)
    return relit


def _load_keyed(path: Path, key: np.ndarray, names: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    """The arrays ``names`` of the cache ``path`` when its stored ``key`` matches, else None (missing, stale or
    corrupt: rendered again)."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            if z["key"].shape == key.shape and np.allclose(z["key"], key):
                return {n: z[n] for n in names}
    except (OSError, ValueError, KeyError, EOFError):
        pass
    return None


def _save_keyed(path: Path, key: np.ndarray, **arrays: np.ndarray) -> None:
    """Write a cache with its ``key`` atomically (a partial file never replaces a good one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".part.npz")
    np.savez(tmp, key=key, **arrays)
    os.replace(tmp, path)
