"""Regions of interest (RoIs): one square image crop per translation particle (docs/algorithm.md §5).

The geometry — where a RoI is, its side, the perspective crop map — lives in :mod:`rbpose.common.roi`
(shared with the filter); this module cuts the crops. The codebook was built from views of the object at
``t = (0, 0, d_render)`` seen by a camera of focal length ``f_ref``, cropped to a square of ``crop_side_px``
pixels centred on the principal point and resized to ``input_size`` S. A particle at translation ``t_i``
(camera frame, metres: the position of the codebook's reference point ``RotationCodebook.center_m``) gets
the S × S image of a virtual camera turned toward ``t_i`` (:func:`rbpose.common.roi.crop_homographies`):

- centre = projection of ``t_i`` through ``K`` (OpenCV camera, pixel centres at integers),
- side across the ray ``s_i = crop_side_px · (d_render / z_i) · (f_cam / f_ref)`` pixels,
  ``f_cam = (fx + fy) / 2`` (:func:`rbpose.common.roi.crop_side_px`); ``s_i / cos θ`` along it, θ the angle of
  ``t_i`` off the optical axis, so the object is seen as the codebook view (on the axis) sees it.

A particle at the wrong depth sees a wrongly scaled object, which is how depth is estimated.
``perspective=False`` cuts the square affine crops of earlier versions instead (the same on the axis; off it
the object is stretched radially by 1 / cos θ).

Pixel-centre convention (shared by both implementations): the image spans ``[-0.5, W - 0.5]``; output pixel
``(i, j)`` (centre at integer ``i, j``) samples the source at ``H_i @ (i, j, 1)`` with bilinear interpolation
(affine crops: ``x = u - s/2 + (i + 0.5) · s / S``, ``y = v - s/2 + (j + 0.5) · s / S``). Parts of the crop
outside the image are black (0, 0, 0); pixels within half a pixel of the image border blend with that black.
The auto-encoder is trained with random backgrounds, so black is just one more background.

Anti-aliasing (default): the codebook views are area-downsampled renders, while a RoI of side s > S
resampled bilinearly would alias (a 330 px RoI into 64 px skips 4 of 5 pixels). Each RoI is therefore
sampled from the level ``l = floor(log2(s / S))`` of a 2×2 box-filter pyramid of the frame (a mipmap;
outside the image counts as black there too), leaving a bilinear residual scale in [1, 2). With
``antialias=False`` every RoI samples the full-resolution frame.

Two implementations give the same crops within ~1 grey level (cv2 quantises sample positions to 1/32 px):

- ``"cv2"``: one ``cv2.warpPerspective`` (``cv2.warpAffine``) per RoI on a numpy image (fastest on CPU),
- ``"grid_sample"``: one batched ``torch.nn.functional.grid_sample`` for all RoIs of a pyramid level, on the
  image's device (for CUDA, with the frame uploaded once as a tensor).

``method="auto"`` picks ``grid_sample`` for CUDA tensors and ``cv2`` otherwise. The output has the type of the
input image: numpy in → numpy out, tensor in → tensor out on the same device.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
import torch

from rbpose.common.roi import (
    CropGeometry,
    HasCropGeometry,
    camera,
    check_translations,
    crop_affines,
    crop_homographies,
    crop_side_px,
    expected_box,
    expected_boxes,
    roi_centres_and_sides,
)

__all__ = [
    "CropGeometry",
    "HasCropGeometry",
    "crop_rois",
    "crop_rois_cv2",
    "crop_rois_grid_sample",
    "roi_centres_and_sides",
    "pyramid_levels",
    "expected_box",
    "expected_boxes",
]

CropMethod = Literal["auto", "cv2", "grid_sample"]


def _crop_maps(
    K: np.ndarray, translations: np.ndarray, g: CropGeometry, perspective: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(maps (N, 3, 3) crop pixel → source pixel, sides (N,) px); validates K and the translations."""
    cam, t = camera(K), check_translations(translations)
    maps = crop_homographies(cam, t, g) if perspective else crop_affines(cam, t, g)
    return maps, crop_side_px(t[:, 2], cam, g)


def _check_image_numpy(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got shape {image.shape} dtype {image.dtype}")
    return image


def _check_image_tensor(image: torch.Tensor) -> torch.Tensor:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != torch.uint8:
        raise ValueError(
            f"image must be (H, W, 3) uint8 RGB, got shape {tuple(image.shape)} dtype {image.dtype}"
        )
    return image


_MAX_LEVEL = 6  # 640 px / 2**6 = 10 px: deeper levels would hold nothing


def pyramid_levels(sides: np.ndarray, input_size: int, antialias: bool = True) -> np.ndarray:
    """Pyramid level (N,) int each RoI is sampled from: ``floor(log2(side / S))`` (0 without antialias).

    Level ``l`` is the frame box-filtered and subsampled by ``2**l``; sampling level ``l`` leaves a residual
    scale ``side / (S · 2**l)`` in [1, 2), which bilinear interpolation handles with little aliasing.
    """
    a = np.asarray(sides, dtype=np.float64) / input_size
    if not antialias:
        return np.zeros(len(a), dtype=np.int64)
    return np.clip(np.floor(np.log2(np.maximum(a, 1.0)) + 1e-9), 0, _MAX_LEVEL).astype(np.int64)


def _level_maps(maps: np.ndarray, level: int) -> np.ndarray:
    """Crop maps (N, 3, 3) in the pixel coordinates of pyramid level ``level``.

    Level-l pixel k has its centre at level-0 coordinate ``2**l (k + 0.5) - 0.5``, so a level-0 coordinate x
    is ``(x + 0.5) / 2**l - 0.5`` there.
    """
    if level == 0:
        return maps
    f = float(2**level)
    A = np.array([[1.0 / f, 0.0, 0.5 / f - 0.5], [0.0, 1.0 / f, 0.5 / f - 0.5], [0.0, 0.0, 1.0]])
    return A[None] @ maps


def _box_down_numpy(img: np.ndarray) -> np.ndarray:
    """2× box-filtered subsampling (H, W, 3) float32 → (ceil(H/2), ceil(W/2), 3); outside counts as black."""
    h, w = img.shape[:2]
    if h % 2 or w % 2:
        img = np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)))
    return cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)


def _box_down_torch(img: torch.Tensor) -> torch.Tensor:
    """Same as :func:`_box_down_numpy` for (1, 3, H, W) float tensors."""
    h, w = img.shape[-2:]
    if h % 2 or w % 2:
        img = torch.nn.functional.pad(img, (0, w % 2, 0, h % 2))
    return torch.nn.functional.avg_pool2d(img, 2)


def _pyramid_window(maps: np.ndarray, levels: np.ndarray, S: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """The part ``(x0, y0, x1, y1)`` of a frame of ``shape`` (H, W) that the RoIs sampled from pyramid levels ≥ 1
    read (level-0 pixels, end exclusive): their footprints (corners of each crop through its map, level-0
    coordinates) widened by two pixels of their level, with x0, y0 multiples of 2^L and x1, y1 too or the frame's
    edge (L the deepest level), so every 2^l block of the window is a block of the whole frame's pyramid and the
    window's pyramid is the frame's, cut."""
    deep = levels > 0
    h, w = shape
    corners = np.array([[0.0, 0.0, 1.0], [S - 1.0, 0.0, 1.0], [0.0, S - 1.0, 1.0], [S - 1.0, S - 1.0, 1.0]])
    q = np.einsum("nij,kj->nki", maps[deep], corners)  # (n, 4, 3)
    wq = q[..., 2]
    if not np.all(np.isfinite(q)) or np.any(wq <= 0):  # a map the corners do not bound: the whole frame
        return 0, 0, w, h
    xy = q[..., :2] / wq[..., None]
    margin = (2.0 ** (levels[deep] + 1) + 1.0)[:, None]
    lo = (xy.min(axis=1) - margin).min(axis=0)
    hi = (xy.max(axis=1) + margin).max(axis=0)
    a = 2 ** int(levels.max())
    x0, y0 = (max(0, int(np.floor(v / a)) * a) for v in lo)
    x1, y1 = (min(n, int(np.ceil(v / a)) * a) for v, n in zip(hi, (w, h), strict=True))
    if x1 <= x0 or y1 <= y0:  # entirely outside: any window samples black
        return 0, 0, min(w, a), min(h, a)
    return x0, y0, x1, y1


def crop_rois_cv2(
    image: np.ndarray,
    K: np.ndarray,
    translations: np.ndarray,
    geometry: HasCropGeometry,
    antialias: bool = True,
    perspective: bool = True,
) -> np.ndarray:
    """Crops (N, S, S, 3) uint8 by one bilinear ``cv2.warpPerspective`` per RoI (``cv2.warpAffine`` with
    ``perspective=False``) of ``image`` (H, W, 3) uint8 numpy.

    antialias: sample each RoI from the box-filter pyramid level of :func:`pyramid_levels` (levels >= 1 are
    kept in float32 so that this path and :func:`crop_rois_grid_sample` agree).
    """
    image = _check_image_numpy(image)
    g = CropGeometry.of(geometry)
    maps, sides = _crop_maps(K, translations, g, perspective)
    S = g.input_size
    levels = pyramid_levels(sides, S, antialias)
    out = np.empty((len(sides), S, S, 3), dtype=np.uint8)
    pyramid: list[np.ndarray] = [np.ascontiguousarray(image)]
    x0 = y0 = 0
    if len(sides) and int(levels.max()) > 0:  # the deeper levels only of the window the RoIs read (float32)
        x0, y0, x1, y1 = _pyramid_window(maps, levels, S, image.shape[:2])
        prev = image[y0:y1, x0:x1].astype(np.float32)
        for _ in range(int(levels.max())):
            prev = _box_down_numpy(prev)
            pyramid.append(prev)
    shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    level_maps = {int(lev): _level_maps(maps if lev == 0 else shift[None] @ maps, int(lev))
                  for lev in np.unique(levels)}
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    tmp = np.empty((S, S, 3), dtype=np.float32)
    warp = cv2.warpPerspective if perspective else cv2.warpAffine
    rows = 3 if perspective else 2
    for i in range(len(sides)):
        lev = int(levels[i])
        dst = out[i] if lev == 0 else tmp
        warp(
            pyramid[lev],
            level_maps[lev][i, :rows],
            (S, S),
            dst=dst,
            flags=flags,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0, 0, 0),
        )
        if lev:
            np.clip(np.rint(tmp, out=tmp), 0, 255, out=tmp)
            out[i] = tmp
    return out


def _grid_sample_level(src: torch.Tensor, maps: np.ndarray, S: int) -> torch.Tensor:
    """Bilinear samples (N, 3, S, S) float of ``src`` (1, 3, H, W) at source = maps @ (i, j, 1)."""
    H, W = int(src.shape[-2]), int(src.shape[-1])
    N = len(maps)
    device = src.device
    # Normalised coordinates with align_corners=False: x_norm = (2 x_px + 1) / W - 1, folded into the maps.
    to_norm = np.array([[2.0 / W, 0.0, 1.0 / W - 1.0], [0.0, 2.0 / H, 1.0 / H - 1.0], [0.0, 0.0, 1.0]])
    m = torch.as_tensor(to_norm[None] @ maps, dtype=torch.float32).to(device)  # (N, 3, 3)
    # Separable: p_r(i, j) = m[r, 0] i + m[r, 1] j + m[r, 2] is a column term plus a row term, so the grid is
    # one broadcast add of (N, 1, S, 3) and (N, S, 1, 3) terms (a batched (N, S², 3) @ (3, 3) product was 20×
    # slower on CPU) and, for a perspective map, one division by the homogeneous coordinate.
    idx = torch.arange(S, device=device, dtype=torch.float32)
    col = (m[:, :, 0:1] * idx).transpose(1, 2)  # (N, S, 3): along output x (i)
    row = (m[:, :, 1:2] * idx + m[:, :, 2:3]).transpose(1, 2)  # (N, S, 3): along output y (j)
    grid = col[:, None, :, :2] + row[:, :, None, :2]  # (N, S, S, 2): [n, j, i, (x, y)]
    if bool((m[:, 2, :2] != 0).any()):  # perspective: divide by the homogeneous coordinate w
        grid.div_((col[:, None, :, 2] + row[:, :, None, 2]).unsqueeze(-1))
    return torch.nn.functional.grid_sample(
        src.expand(N, 3, H, W), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )


def crop_rois_grid_sample(
    image: torch.Tensor,
    K: np.ndarray,
    translations: np.ndarray,
    geometry: HasCropGeometry,
    antialias: bool = True,
    perspective: bool = True,
) -> torch.Tensor:
    """Crops (N, S, S, 3) uint8 on the image's device by batched bilinear ``grid_sample``.

    image: (H, W, 3) uint8 tensor (any device). The RoIs of each pyramid level (see :func:`pyramid_levels`;
    one level without antialias) are sampled in one call over that level broadcast (``expand``, no copy) to
    the RoI count; on CPU this is ~2.5× faster than one tall grid over a batch of one.
    """
    image = _check_image_tensor(image)
    g = CropGeometry.of(geometry)
    maps, sides = _crop_maps(K, translations, g, perspective)
    S = g.input_size
    device = image.device
    N = len(sides)
    if N == 0:
        return torch.empty((0, S, S, 3), dtype=torch.uint8, device=device)
    levels = pyramid_levels(sides, S, antialias)
    # (1, 3, H, W) contiguous: the uint8 transpose first (cheap), so that the box filters and grid_sample read
    # planar memory (avg_pool2d of the channels-last view was ~1.4x slower on CPU)
    src = image.permute(2, 0, 1).contiguous()[None].to(torch.float32)
    out = torch.empty((N, 3, S, S), dtype=torch.float32, device=device)
    for lev in range(int(levels.max()) + 1):
        if lev:
            src = _box_down_torch(src)
        rows = np.flatnonzero(levels == lev)
        if len(rows) == 0:
            continue
        samples = _grid_sample_level(src, _level_maps(maps[rows], lev), S)
        if len(rows) == N:
            out = samples
        else:
            out[torch.as_tensor(rows, device=device)] = samples
    return out.permute(0, 2, 3, 1).round_().clamp_(0, 255).to(torch.uint8)


def crop_rois(
    image: np.ndarray | torch.Tensor,
    K: np.ndarray,
    translations: np.ndarray,
    geometry: HasCropGeometry,
    method: CropMethod = "auto",
    antialias: bool = True,
    perspective: bool = True,
) -> np.ndarray | torch.Tensor:
    """RoI crops (N, S, S, 3) uint8 RGB of particles ``translations`` (N, 3) m in ``image`` (H, W, 3) uint8.

    K: (3, 3) camera matrix of ``image`` (or an ``Intrinsics``). geometry: a ``RotationCodebook`` or
    :class:`CropGeometry`. method: ``"cv2"``, ``"grid_sample"`` or ``"auto"`` (grid_sample for CUDA tensors,
    cv2 otherwise). antialias: sample RoIs larger than 2 S from a box-filter pyramid level (see module
    docstring). perspective: cut each crop through a virtual camera turned toward the particle (default);
    False gives the square affine crops of earlier versions.
    Returns numpy for a numpy image and a tensor on the image's device for a tensor image.
    Raises ValueError on wrong shapes/dtypes, non-finite values or particles with z <= 0.
    """
    if method not in ("auto", "cv2", "grid_sample"):
        raise ValueError(f"method must be 'auto', 'cv2' or 'grid_sample', got {method!r}")
    is_tensor = isinstance(image, torch.Tensor)
    if not is_tensor and not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array or a torch tensor, got {type(image).__name__}")
    if method == "auto":
        method = "grid_sample" if is_tensor and image.device.type != "cpu" else "cv2"
    if method == "cv2":
        if is_tensor:
            _check_image_tensor(image)
            crops = crop_rois_cv2(image.cpu().numpy(), K, translations, geometry, antialias, perspective)
            return torch.from_numpy(crops).to(image.device)
        return crop_rois_cv2(image, K, translations, geometry, antialias, perspective)
    if is_tensor:
        return crop_rois_grid_sample(image, K, translations, geometry, antialias, perspective)
    _check_image_numpy(image)
    image = np.ascontiguousarray(image)  # e.g. a BGR→RGB view with negative strides
    return crop_rois_grid_sample(torch.from_numpy(image), K, translations, geometry, antialias, perspective).numpy()
