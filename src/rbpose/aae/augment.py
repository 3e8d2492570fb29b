"""Training augmentations of the Augmented Auto-Encoder, vectorised in torch over a batch (docs/algorithm.md §3).

Split by what they must change (the thesis' depth fix):

- **geometric** RoI jitter (scale, shift) — applied identically to the input and the target, so the code
  stays sensitive to a wrongly scaled / shifted crop (the crop-scale depth cue);
- **photometric and occlusion** — input only: real backgrounds behind the object, occluders (random convex
  polygons and ellipses filled with image patches or flat colours) and coarse dropout together covering at
  most ``max_occlusion`` of the object, brightness / contrast / gain, hue / saturation, Gaussian blur, noise.

Images are float (B, 3, S, S) in [0, 1]; object views come with an alpha (B, 1, S, S) in [0, 1] and their RGB
premultiplied by alpha (black background).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "AugmentConfig",
    "BackgroundPool",
    "crop_affine",
    "geometric_jitter",
    "random_occlusion_masks",
    "photometric",
    "gaussian_blur",
    "augment_batch",
]


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation ranges. Scales are crop-side factors (>1: larger crop, smaller object)."""

    scale_min: float = 0.8
    scale_max: float = 1.25
    shift_frac: float = 0.08  # max centre shift, fraction of the crop side
    p_occlusion: float = 0.5
    min_occlusion: float = 0.05  # the per-image occlusion budget is drawn in [min, max] ...
    max_occlusion: float = 0.3  # ... as a fraction of the object's area
    n_occluders: int = 3
    p_dropout: float = 0.3
    brightness: float = 0.15
    contrast: tuple[float, float] = (0.6, 1.4)
    # Exposure: the renderer's light is one fixed choice, a real camera's exposure and white balance are not
    # (about ±1 stop). Was (0.6, 1.4) for the YCB models; LM-O's real frames show the development objects at
    # 0.45-0.65 of the render's brightness (scene/lmo.py data, `docs/algorithm.md` §3).
    gain: tuple[float, float] = (0.45, 1.5)
    gain_per_channel: float = 0.15  # extra per-channel gain ±, on 30 % of the images (coloured light)
    hue_deg: float = 12.0
    saturation: tuple[float, float] = (0.6, 1.4)
    p_blur: float = 0.4
    blur_sigma: tuple[float, float] = (0.3, 1.3)
    noise_sigma: float = 0.04

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def no_geometry(cls) -> AugmentConfig:
        """Same photometric ranges, geometric jitter off (scale 1, no shift)."""
        return cls(scale_min=1.0, scale_max=1.0, shift_frac=0.0)


def _uniform(n: int, lo: float, hi: float, g: torch.Generator) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)


class BackgroundPool:
    """A pool of background patches (P, 3, S, S) uint8 cut at random scales from real images.

    Built from image files (e.g. :func:`rbpose.scene.assets.background_images`); when there are none, from
    random smooth noise textures. ``sample(n, g)`` draws n patches as float (n, 3, S, S) in [0, 1].
    """

    def __init__(self, patches: torch.Tensor, source: str) -> None:
        if patches.ndim != 4 or patches.shape[1] != 3 or patches.dtype != torch.uint8:
            raise ValueError(f"patches must be (P, 3, S, S) uint8, got {tuple(patches.shape)} {patches.dtype}")
        self.patches = patches
        self.source = source

    @property
    def size(self) -> int:
        return int(self.patches.shape[2])

    @classmethod
    def from_images(cls, paths: Sequence[str | Path], size: int, per_image: int = 48, seed: int = 0,
                    ) -> BackgroundPool:
        """Random square crops (side 10–100 % of the short side), resized to ``size``, random flips."""
        import cv2

        rng = np.random.default_rng(seed)
        out = []
        for p in paths:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                continue
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            h, w = img.shape[:2]
            short = min(h, w)
            for _ in range(per_image):
                side = int(rng.uniform(0.1, 1.0) * short)
                side = max(side, 8)
                y0 = int(rng.integers(0, h - side + 1))
                x0 = int(rng.integers(0, w - side + 1))
                patch = cv2.resize(img[y0:y0 + side, x0:x0 + side], (size, size), interpolation=cv2.INTER_AREA)
                if rng.random() < 0.5:
                    patch = patch[:, ::-1]
                if rng.random() < 0.5:
                    patch = patch[::-1]
                out.append(np.ascontiguousarray(patch))
        if not out:
            return cls.noise(size, seed=seed)
        arr = torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).contiguous()
        return cls(arr, f"{len(paths)} images")

    @classmethod
    def noise(cls, size: int, n: int = 1024, seed: int = 0) -> BackgroundPool:
        """Random smooth colour noise textures (fallback when no background images are available)."""
        g = torch.Generator().manual_seed(seed)
        pats = []
        for res in (2, 4, 8, 16):
            low = torch.rand(n // 4, 3, res, res, generator=g)
            up = F.interpolate(low, size=(size, size), mode="bilinear", align_corners=False)
            up = up + 0.08 * torch.randn(up.shape, generator=g)
            pats.append(up.clamp(0, 1))
        arr = (torch.cat(pats) * 255).round().to(torch.uint8)
        return cls(arr, "noise textures")

    def sample(self, n: int, g: torch.Generator) -> torch.Tensor:
        idx = torch.randint(0, self.patches.shape[0], (n,), generator=g)
        return self.patches[idx].float().div_(255.0)


def crop_affine(scale: torch.Tensor, shift: torch.Tensor, gamma_deg: torch.Tensor | None = None) -> torch.Tensor:
    """``affine_grid`` matrices (B, 2, 3) re-cropping views (B,): object rotated in-plane by ``gamma_deg``
    (the view of ``Rz(γ) @ R``: positive γ turns image x towards image y), crop side × ``scale``, crop centre
    moved by ``shift`` (B, 2) fractions of the crop side (+x right, +y down).

    Normalised coordinates have y down like pixels, so the image rotation is ``Rz`` itself; output point p
    samples the source at ``Rot(−γ) (scale · p + 2 · shift)``.
    """
    b = scale.shape[0]
    g = torch.zeros(b, dtype=torch.float64) if gamma_deg is None else torch.deg2rad(gamma_deg.to(torch.float64))
    c, s = torch.cos(g), torch.sin(g)
    inv = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)  # (B, 2, 2) = Rot(−γ)
    lin = inv * scale.to(torch.float64).view(-1, 1, 1)
    off = torch.einsum("bij,bj->bi", inv, 2.0 * shift.to(torch.float64))
    return torch.cat([lin, off.unsqueeze(-1)], -1).float()


def geometric_jitter(images: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor,
                     gamma_deg: torch.Tensor | None = None) -> torch.Tensor:
    """Re-crop images (B, C, S, S): in-plane rotation ``gamma_deg`` (B,) about the centre, crop side ×
    ``scale`` (B,), centre moved by ``shift`` (B, 2) (fractions of the crop side, +x right, +y down), see
    :func:`crop_affine`. Outside the image is 0. Bilinear, pixel-centre consistent (align_corners=False)."""
    theta = crop_affine(scale, shift, gamma_deg).to(images.dtype)
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def random_occlusion_masks(alpha: torch.Tensor, max_fraction: torch.Tensor, g: torch.Generator,
                           n_shapes: int = 3) -> torch.Tensor:
    """Occluder masks (B, 1, S, S) in {0, 1}: up to ``n_shapes`` random convex polygons / ellipses each,
    dropping shapes from the last until the occluded part of the object (``alpha`` (B, 1, S, S)) is at most
    ``max_fraction`` (B,) of its area."""
    b, _, s_full, _ = alpha.shape
    # Shapes are drawn on a grid of at most 32² and upsampled bilinearly (then thresholded): 4× cheaper at 64².
    s = min(s_full, 32)
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, s), torch.linspace(-1, 1, s), indexing="ij")
    pts = torch.stack([xs, ys], -1).view(1, 1, s * s, 2)  # (1, 1, P, 2)
    j = n_shapes
    centre = (torch.rand(b, j, 1, 2, generator=g) * 1.4 - 0.7)
    rel = pts - centre  # (B, J, P, 2)
    # Convex polygons: intersection of E half-planes with jittered evenly spread normals.
    e = 6
    n_edges = torch.randint(3, e + 1, (b, j, 1), generator=g)
    k = torch.arange(e).view(1, 1, e)
    base = torch.rand(b, j, 1, generator=g) * 2 * math.pi
    ang = base + 2 * math.pi * k / n_edges + (torch.rand(b, j, e, generator=g) - 0.5) * 0.6
    normals = torch.stack([torch.cos(ang), torch.sin(ang)], -1)  # (B, J, E, 2)
    dist = 0.1 + 0.4 * torch.rand(b, j, e, generator=g)
    proj = torch.einsum("bjpc,bjec->bjpe", rel, normals)
    active = (k < n_edges)
    poly = ((proj < dist.unsqueeze(2)) | ~active.unsqueeze(2)).all(-1)  # (B, J, P)
    # Ellipses.
    rot = torch.rand(b, j, 1, generator=g) * math.pi
    c, si = torch.cos(rot), torch.sin(rot)
    u = rel[..., 0] * c + rel[..., 1] * si
    v = -rel[..., 0] * si + rel[..., 1] * c
    rx = 0.08 + 0.35 * torch.rand(b, j, 1, generator=g)
    ry = 0.08 + 0.35 * torch.rand(b, j, 1, generator=g)
    ell = (u / rx) ** 2 + (v / ry) ** 2 < 1.0
    is_poly = torch.rand(b, j, 1, generator=g) < 0.6
    shapes = torch.where(is_poly, poly, ell).float().view(b, j, s, s)
    if s != s_full:
        shapes = (F.interpolate(shapes, size=(s_full, s_full), mode="bilinear", align_corners=False) > 0.5).float()
    s = s_full
    obj = alpha.view(b, s, s)
    area = obj.sum((1, 2)).clamp_min(1e-6)
    mask = torch.zeros(b, s, s)
    for i in range(j):  # accept each shape only while the union keeps within the budget
        cand = torch.maximum(mask, shapes[:, i])
        frac = (cand * obj).sum((1, 2)) / area
        ok = (frac <= max_fraction).float().view(b, 1, 1)
        mask = ok * cand + (1 - ok) * mask
    return mask.unsqueeze(1)


def _rgb_hue_matrix(hue_rad: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotations of RGB space about the grey axis by ``hue_rad`` (B,)."""
    c, s = torch.cos(hue_rad), torch.sin(hue_rad)
    k = 1.0 / 3.0
    sq = math.sqrt(1.0 / 3.0)
    m = torch.empty(hue_rad.shape[0], 3, 3)
    a = c + (1 - c) * k
    b_ = k * (1 - c) - sq * s
    d = k * (1 - c) + sq * s
    m[:, 0, 0], m[:, 0, 1], m[:, 0, 2] = a, b_, d
    m[:, 1, 0], m[:, 1, 1], m[:, 1, 2] = d, a, b_
    m[:, 2, 0], m[:, 2, 1], m[:, 2, 2] = b_, d, a
    return m


def gaussian_blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Per-image Gaussian blur of (B, C, H, W) with ``sigma`` (B,) px (0 = unchanged); separable 5-tap."""
    b, ch, h, w = x.shape
    r = 2
    t = torch.arange(-r, r + 1, dtype=x.dtype)
    ker = torch.exp(-(t.view(1, -1) ** 2) / (2 * sigma.clamp_min(1e-3).view(-1, 1) ** 2))
    ker = ker / ker.sum(1, keepdim=True)  # (B, 5)
    ker = ker.repeat_interleave(ch, 0)  # (B·C, 5)
    y = x.reshape(1, b * ch, h, w)
    y = F.conv2d(F.pad(y, (r, r, 0, 0), mode="replicate"), ker.view(b * ch, 1, 1, 5), groups=b * ch)
    y = F.conv2d(F.pad(y, (0, 0, r, r), mode="replicate"), ker.view(b * ch, 1, 5, 1), groups=b * ch)
    return y.view(b, ch, h, w)


def photometric(x: torch.Tensor, cfg: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """Lighting, colour, blur and noise jitter of images (B, 3, S, S) in [0, 1] (returns a new tensor)."""
    b = x.shape[0]
    # Hue rotation and saturation (HSV jitter done in RGB space: rotation about / scaling off the grey axis).
    hue = torch.deg2rad(_uniform(b, -cfg.hue_deg, cfg.hue_deg, g))
    b_, c_, h_, w_ = x.shape
    x = torch.bmm(_rgb_hue_matrix(hue), x.reshape(b_, c_, h_ * w_)).view(b_, c_, h_, w_)
    grey = x.mean(1, keepdim=True)
    sat = _uniform(b, *cfg.saturation, g).view(b, 1, 1, 1)
    x = grey + sat * (x - grey)
    # Lighting: gain (per image, sometimes per channel), contrast about the mean, brightness offset.
    gain = _uniform(b, *cfg.gain, g).view(b, 1, 1, 1)
    per_ch = (torch.rand(b, 1, 1, 1, generator=g) < 0.3).float()
    gain = gain * (1 + per_ch * (torch.rand(b, 3, 1, 1, generator=g) - 0.5) * 2 * cfg.gain_per_channel)
    x = x * gain
    mean = x.mean((1, 2, 3), keepdim=True)
    con = _uniform(b, *cfg.contrast, g).view(b, 1, 1, 1)
    x = mean + con * (x - mean)
    x = x + _uniform(b, -cfg.brightness, cfg.brightness, g).view(b, 1, 1, 1)
    x = x.clamp(0, 1)
    # Blur.
    blur_on = torch.rand(b, generator=g) < cfg.p_blur
    if bool(blur_on.any()):
        sig = _uniform(b, *cfg.blur_sigma, g)
        xb = gaussian_blur(x, sig)
        x = torch.where(blur_on.view(b, 1, 1, 1), xb, x)
    # Sensor noise.
    sigma = _uniform(b, 0.0, cfg.noise_sigma, g).view(b, 1, 1, 1)
    x = x + sigma * torch.randn(x.shape, generator=g)
    return x.clamp(0, 1)


def augment_batch(views: torch.Tensor, backgrounds: BackgroundPool, cfg: AugmentConfig,
                  g: torch.Generator, random_inplane: bool = True, info: dict | None = None,
                  input_rgb: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(input, target) pair (B, 3, S, S) float in [0, 1] from clean views (B, 4, S, S) uint8 RGBA.

    Target: the view after a uniformly random in-plane rotation (``random_inplane``: the cached views have
    in-plane angle 0, so this completes uniform SO(3) sampling) and the RoI scale / shift jitter (black
    background). Input: the same warped view on a real background, occluded, dropped out and
    photometrically jittered; with ``input_rgb`` (B, 3, S, S) uint8 (the same views under other lights,
    premultiplied like them: :func:`rbpose.aae.views.load_or_render_relit_views`) the input's object colours
    are those, warped alike. ``info`` (a dict), if given, receives ``occlusion`` (B,): the fraction of each
    object covered by occluders.
    """
    if views.ndim != 4 or views.shape[1] != 4:
        raise ValueError(f"views must be (B, 4, S, S) RGBA, got {tuple(views.shape)}")
    b, _, s, _ = views.shape
    if backgrounds.size != s:
        raise ValueError(f"background patches are {backgrounds.size} px, views {s} px")
    if input_rgb is not None and tuple(input_rgb.shape) != (b, 3, s, s):
        raise ValueError(f"input_rgb must be {(b, 3, s, s)}, got {tuple(input_rgb.shape)}")
    v = views.float().div_(255.0) if input_rgb is None else torch.cat([views, input_rgb], 1).float().div_(255.0)
    log_s = _uniform(b, math.log(cfg.scale_min), math.log(cfg.scale_max), g)
    shift = (torch.rand(b, 2, generator=g) * 2 - 1) * cfg.shift_frac
    gamma = torch.rand(b, generator=g) * 360.0 if random_inplane else None
    if random_inplane or cfg.scale_min != 1.0 or cfg.scale_max != 1.0 or cfg.shift_frac > 0:
        v = geometric_jitter(v, torch.exp(log_s), shift, gamma)
    rgb, alpha = v[:, :3], v[:, 3:4].clamp(0, 1)
    target = rgb.clamp(0, 1)
    x = (rgb if input_rgb is None else v[:, 4:7]) + (1 - alpha) * backgrounds.sample(b, g)
    # Occluders (input only): image patches or flat colours.
    occ_on = (torch.rand(b, generator=g) < cfg.p_occlusion).float()
    budget = _uniform(b, cfg.min_occlusion, cfg.max_occlusion, g) * occ_on
    occ = random_occlusion_masks(alpha, budget, g, n_shapes=cfg.n_occluders)
    flat = torch.rand(b, 3, 1, 1, generator=g).expand(b, 3, s, s)
    patch = backgrounds.sample(b, g)
    use_flat = (torch.rand(b, 1, 1, 1, generator=g) < 0.3)
    fill = torch.where(use_flat, flat, patch)
    x = x * (1 - occ) + occ * fill
    if info is not None:
        info["occlusion"] = (occ * alpha).flatten(1).sum(1) / alpha.flatten(1).sum(1).clamp_min(1e-6)
    # Coarse dropout (input only): ~s/16-pixel cells set to black, at most a few % of the crop.
    drop_on = (torch.rand(b, 1, 1, 1, generator=g) < cfg.p_dropout).float()
    cells = max(4, s // 4)
    p_cell = _uniform(b, 0.0, 0.08, g).view(b, 1, 1, 1)
    cell_mask = (torch.rand(b, 1, cells, cells, generator=g) < p_cell).float()
    cell_mask = F.interpolate(cell_mask, size=(s, s), mode="nearest") * drop_on
    x = x * (1 - cell_mask)
    x = photometric(x, cfg, g)
    return x, target
