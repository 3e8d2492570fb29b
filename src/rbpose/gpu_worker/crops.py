"""Regions of interest (RoIs): one square image crop per translation particle (docs/algorithm.md §5).

The codebook was built from views of the object at ``t = (0, 0, d_render)`` seen by a camera of focal length
``f_ref``, cropped to a square of ``crop_side_px`` pixels centred on the principal point and resized to
``input_size``. A particle at translation ``t_i`` (camera frame, metres: the position of the codebook's
reference point ``RotationCodebook.center_m``, which the views put on the optical axis) gets the crop

- centre ``(u_i, v_i)`` = projection of ``t_i`` through ``K`` (OpenCV camera, pixel centres at integers),
- side ``s_i = crop_side_px · (d_render / z_i) · (f_cam / f_ref)`` pixels, with ``f_cam = (fx + fy) / 2``
  (cameras here have square pixels up to calibration noise; the mean keeps the crop square),

resampled to ``(input_size, input_size)``. A particle at the wrong depth sees a wrongly scaled object, which
is how depth is estimated.

Pixel-centre convention (shared by both implementations): the image spans ``[-0.5, W - 0.5]`` and the crop
covers the continuous square ``[u - s/2, u + s/2] × [v - s/2, v + s/2]``; output pixel ``(i, j)`` (centre
at integer ``i, j``) samples the source at ``x = u - s/2 + (i + 0.5) · s / S``,
``y = v - s/2 + (j + 0.5) · s / S`` with bilinear interpolation. Parts of the crop outside the image are
black (0, 0, 0); pixels within half a pixel of the image border blend with that black. The auto-encoder is
trained with random backgrounds, so black is just one more background.

Anti-aliasing (default): the codebook views are area-downsampled renders, while a RoI of side s > S
resampled bilinearly would alias (a 330 px RoI into 64 px skips 4 of 5 pixels). Each RoI is therefore
sampled from the level ``l = floor(log2(s / S))`` of a 2×2 box-filter pyramid of the frame (a mipmap;
outside the image counts as black there too), leaving a bilinear residual scale in [1, 2). With
``antialias=False`` every RoI samples the full-resolution frame.

Two implementations give the same crops within ~1 grey level (cv2 quantises sample positions to 1/32 px):

- ``"cv2"``: one ``cv2.warpAffine`` per RoI on a numpy image (fastest on CPU),
- ``"grid_sample"``: one batched ``torch.nn.functional.grid_sample`` for all RoIs, on the image's device
  (for CUDA, with the frame uploaded once as a tensor).

``method="auto"`` picks ``grid_sample`` for CUDA tensors and ``cv2`` otherwise. The output has the type of the
input image: numpy in → numpy out, tensor in → tensor out on the same device.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import cv2
import numpy as np
import torch

from rbpose.common.geometry import project_points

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


class HasCropGeometry(Protocol):
    """Anything carrying the codebook's crop geometry (e.g. ``rbpose.aae.codebook.RotationCodebook``)."""

    crop_side_px: float
    d_render_m: float
    f_ref_px: float
    input_size: int


@dataclass(frozen=True)
class CropGeometry:
    """The codebook's crop geometry.

    crop_side_px: side (px) of the codebook crop at distance ``d_render_m`` with focal length ``f_ref_px``.
    d_render_m: render distance of the codebook views (metres).
    f_ref_px: focal length (px) of the codebook camera.
    input_size: encoder input side S (px); crops are (S, S, 3).
    """

    crop_side_px: float
    d_render_m: float
    f_ref_px: float
    input_size: int

    def __post_init__(self) -> None:
        for name in ("crop_side_px", "d_render_m", "f_ref_px"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"CropGeometry.{name} must be a finite positive number, got {value!r}")
        if int(self.input_size) != self.input_size or int(self.input_size) <= 0:
            raise ValueError(f"CropGeometry.input_size must be a positive integer, got {self.input_size!r}")

    @classmethod
    def of(cls, geometry: HasCropGeometry) -> CropGeometry:
        """The geometry of a codebook (or any object with the four fields), validated."""
        if isinstance(geometry, CropGeometry):
            return geometry
        try:
            return cls(
                crop_side_px=float(geometry.crop_side_px),
                d_render_m=float(geometry.d_render_m),
                f_ref_px=float(geometry.f_ref_px),
                input_size=int(geometry.input_size),
            )
        except AttributeError as exc:
            raise ValueError(
                "geometry must carry crop_side_px, d_render_m, f_ref_px and input_size "
                f"(e.g. a RotationCodebook); {type(geometry).__name__} lacks {exc.name!r}"
            ) from exc


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be a (3, 3) camera matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("K contains NaN or infinite values")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _check_translations(translations: np.ndarray) -> np.ndarray:
    t = np.asarray(translations, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"translations must have shape (N, 3) in metres, got {t.shape}")
    if not np.all(np.isfinite(t)):
        bad = np.flatnonzero(~np.all(np.isfinite(t), axis=1))
        raise ValueError(f"translations contain NaN or infinite values (rows {bad[:10].tolist()})")
    if np.any(t[:, 2] <= 0):
        bad = np.flatnonzero(t[:, 2] <= 0)
        raise ValueError(
            f"translations must lie in front of the camera (z > 0 m); rows {bad[:10].tolist()} have "
            f"z = {t[bad[:10], 2].tolist()}"
        )
    return t


def roi_centres_and_sides(
    K: np.ndarray, translations: np.ndarray, geometry: HasCropGeometry
) -> tuple[np.ndarray, np.ndarray]:
    """RoI centres (N, 2) (u, v) in px and sides (N,) in px of the particles ``translations`` (N, 3) m."""
    K = _check_K(K)
    t = _check_translations(translations)
    g = CropGeometry.of(geometry)
    f_cam = 0.5 * (K[0, 0] + K[1, 1])
    centres = project_points(t, K)
    sides = g.crop_side_px * (g.d_render_m / t[:, 2]) * (f_cam / g.f_ref_px)
    return centres, sides


def expected_boxes(translations: np.ndarray, K: np.ndarray, geometry: HasCropGeometry) -> np.ndarray:
    """Boxes (N, 4) ``(x, y, w, h)`` px covered by the RoIs of ``translations`` (N, 3) m.

    ``(x, y)`` is the top-left corner in the pixel-centre-at-integer convention (the image spans
    ``[-0.5, W - 0.5]``), so the box is ``[x, x + w] × [y, y + h]`` with ``w == h``.
    """
    centres, sides = roi_centres_and_sides(K, translations, geometry)
    return np.stack(
        [centres[:, 0] - sides / 2, centres[:, 1] - sides / 2, sides, sides], axis=1
    )


def expected_box(
    t: np.ndarray, K: np.ndarray, geometry: HasCropGeometry
) -> tuple[float, float, float, float]:
    """The box ``(x, y, w, h)`` px of the RoI for one translation ``t`` (3,) m (see :func:`expected_boxes`).

    Inverse use: a detector box of side ``w`` centred on ``(x + w/2, y + h/2)`` corresponds to the depth
    ``z = d_render · crop_side_px · f_cam / (f_ref · w)``.
    """
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (3,):
        raise ValueError(f"t must be one translation of shape (3,) in metres, got {t.shape}")
    x, y, w, h = expected_boxes(t[None], K, geometry)[0]
    return float(x), float(y), float(w), float(h)


def _affine_params(centres: np.ndarray, sides: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Scale ``a`` (N,) and offsets ``b`` (N, 2): source = a · output_pixel + b (pixel-centre convention)."""
    a = sides / size
    b = centres - sides[:, None] / 2 + 0.5 * a[:, None]
    return a, b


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


def _level_affine(a: np.ndarray, b: np.ndarray, level: int) -> tuple[np.ndarray, np.ndarray]:
    """The affine of :func:`_affine_params` in the coordinates of pyramid level ``level``.

    Level-l pixel k has its centre at level-0 coordinate ``2**l (k + 0.5) - 0.5``.
    """
    f = float(2**level)
    return a / f, (b + 0.5) / f - 0.5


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


def crop_rois_cv2(
    image: np.ndarray,
    K: np.ndarray,
    translations: np.ndarray,
    geometry: HasCropGeometry,
    antialias: bool = True,
) -> np.ndarray:
    """Crops (N, S, S, 3) uint8 by one bilinear ``cv2.warpAffine`` per RoI (image (H, W, 3) uint8 numpy).

    antialias: sample each RoI from the box-filter pyramid level of :func:`pyramid_levels` (levels >= 1 are
    kept in float32 so that this path and :func:`crop_rois_grid_sample` agree).
    """
    image = _check_image_numpy(image)
    g = CropGeometry.of(geometry)
    centres, sides = roi_centres_and_sides(K, translations, g)
    S = g.input_size
    a, b = _affine_params(centres, sides, S)
    levels = pyramid_levels(sides, S, antialias)
    out = np.empty((len(sides), S, S, 3), dtype=np.uint8)
    pyramid: list[np.ndarray] = [np.ascontiguousarray(image)]
    for _ in range(int(levels.max(initial=0))):
        prev = pyramid[-1] if len(pyramid) > 1 else image.astype(np.float32)
        pyramid.append(_box_down_numpy(prev))
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    tmp = np.empty((S, S, 3), dtype=np.float32)
    for i in range(len(sides)):
        lev = int(levels[i])
        ai, bi = _level_affine(a[i], b[i], lev)
        M = np.array([[ai, 0.0, bi[0]], [0.0, ai, bi[1]]])
        dst = out[i] if lev == 0 else tmp
        cv2.warpAffine(
            pyramid[lev], M, (S, S), dst=dst, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0)
        )
        if lev:
            np.clip(np.rint(tmp, out=tmp), 0, 255, out=tmp)
            out[i] = tmp
    return out


def _grid_sample_level(
    src: torch.Tensor, a: np.ndarray, b: np.ndarray, S: int
) -> torch.Tensor:
    """Bilinear samples (N, 3, S, S) float of ``src`` (1, 3, H, W) at source = a · out_pixel + b."""
    H, W = int(src.shape[-2]), int(src.shape[-1])
    N = len(a)
    device = src.device
    # Normalised coordinates with align_corners=False: x_norm = (2 x_px + 1) / W - 1, and output pixel i
    # sits at out_norm = (2 i + 1) / S - 1; x_px = a i + b = (a S / 2) out_norm + b + a (S - 1) / 2, so
    # x_norm = (a S / W) out_norm + (2 b + a (S - 1) + 1) / W - 1.
    base = (2.0 * torch.arange(S, device=device, dtype=torch.float32) + 1.0) / S - 1.0  # (S,)
    params = torch.as_tensor(
        np.stack(
            [a * S / W, (2 * b[:, 0] + a * (S - 1) + 1) / W - 1, a * S / H, (2 * b[:, 1] + a * (S - 1) + 1) / H - 1],
            axis=1,
        ),
        dtype=torch.float32,
    ).to(device)
    gx = params[:, 0:1] * base[None] + params[:, 1:2]  # (N, S) along output x
    gy = params[:, 2:3] * base[None] + params[:, 3:4]  # (N, S) along output y
    grid = torch.stack([gx[:, None, :].expand(N, S, S), gy[:, :, None].expand(N, S, S)], dim=-1)
    return torch.nn.functional.grid_sample(
        src.expand(N, 3, H, W), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )


def crop_rois_grid_sample(
    image: torch.Tensor,
    K: np.ndarray,
    translations: np.ndarray,
    geometry: HasCropGeometry,
    antialias: bool = True,
) -> torch.Tensor:
    """Crops (N, S, S, 3) uint8 on the image's device by batched bilinear ``grid_sample``.

    image: (H, W, 3) uint8 tensor (any device). The RoIs of each pyramid level (see :func:`pyramid_levels`;
    one level without antialias) are sampled in one call over that level broadcast (``expand``, no copy) to
    the RoI count; on CPU this is ~2.5× faster than one tall grid over a batch of one.
    """
    image = _check_image_tensor(image)
    g = CropGeometry.of(geometry)
    centres, sides = roi_centres_and_sides(K, translations, g)
    S = g.input_size
    device = image.device
    N = len(sides)
    if N == 0:
        return torch.empty((0, S, S, 3), dtype=torch.uint8, device=device)
    a, b = _affine_params(centres, sides, S)
    levels = pyramid_levels(sides, S, antialias)
    src = image.permute(2, 0, 1)[None].to(torch.float32)  # (1, 3, H, W)
    out = torch.empty((N, 3, S, S), dtype=torch.float32, device=device)
    for lev in range(int(levels.max()) + 1):
        if lev:
            src = _box_down_torch(src)
        rows = np.flatnonzero(levels == lev)
        if len(rows) == 0:
            continue
        al, bl = _level_affine(a[rows], b[rows], lev)
        samples = _grid_sample_level(src, al, bl, S)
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
) -> np.ndarray | torch.Tensor:
    """RoI crops (N, S, S, 3) uint8 RGB of particles ``translations`` (N, 3) m in ``image`` (H, W, 3) uint8.

    K: (3, 3) camera matrix of ``image``. geometry: a ``RotationCodebook`` or :class:`CropGeometry`.
    method: ``"cv2"``, ``"grid_sample"`` or ``"auto"`` (grid_sample for CUDA tensors, cv2 otherwise).
    antialias: sample RoIs larger than 2 S from a box-filter pyramid level (see module docstring).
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
            crops = crop_rois_cv2(image.cpu().numpy(), K, translations, geometry, antialias)
            return torch.from_numpy(crops).to(image.device)
        return crop_rois_cv2(image, K, translations, geometry, antialias)
    if is_tensor:
        return crop_rois_grid_sample(image, K, translations, geometry, antialias)
    _check_image_numpy(image)
    image = np.ascontiguousarray(image)  # e.g. a BGR→RGB view with negative strides
    return crop_rois_grid_sample(torch.from_numpy(image), K, translations, geometry, antialias).numpy()
