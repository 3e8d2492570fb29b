"""RoI geometry: the one module that says where a particle's crop is, how large, and what it samples.

Numpy only (the filter process imports it). Conventions of :mod:`rbpose.common.geometry`: OpenCV camera,
pixel centres at integer coordinates (an image spans ``[-0.5, W - 0.5]``), translations in metres; the camera is
an :class:`rbpose.proto.camera.Intrinsics` or any (3, 3) ``K`` it accepts (validated there, once).

**The codebook crop** (:class:`CropGeometry`, docs/algorithm.md §4–5): the codebook views put the object's
reference point at ``t = (0, 0, d_render_m)`` in a camera of focal ``f_ref_px`` and crop a square of
``crop_side_px`` pixels around the principal point, resized to ``input_size`` (S).

**Crop side** (:func:`crop_side_px`) of a particle at depth z (m) in a camera of focal lengths fx, fy::

    s(z) = crop_side_px · (d_render_m / z) · (f_cam / f_ref_px)   px,   f_cam = (fx + fy) / 2

— the codebook crop scaled by ``1 / z`` (pinhole). One focal length is needed because the side is one number
for image-space bookkeeping (search grid steps, detector boxes, region suppression, pyramid levels); the mean
is symmetric in x and y, equals both for the square pixels of real cameras (fx and fy agree to calibration
noise, < 1 %), and is what the GPU worker's crops always used (docs/CONTRACTS.md). The pixels themselves are
sampled exactly through ``K`` (fx and fy separately) by the perspective crop below, so the choice does not
distort a crop.

**Perspective crop** (:func:`crop_homographies`): the crop is the image of a virtual camera at the same
centre, turned by ``R_look = R_ray(t)ᵀ`` so that the particle's ray becomes its optical axis (``R_ray`` is
:func:`rbpose.common.geometry.ray_rotation`, the rotation the filter uses to turn allocentric codebook
rotations into egocentric ones: the virtual camera sees the object with exactly its allocentric rotation, as
the codebook view does), with square pixels of focal ``f_crop = S · f_ref · |t| / (crop_side_px · d_render)``
and its principal point at the crop centre ((S − 1) / 2). At the distance |t| along its axis the object then
fills the crop as the codebook view at d_render does. A square affine crop of the camera image instead leaves
the object stretched radially by 1 / cos θ at θ off the optical axis (1.16 at 30°, ~1.2 in the corners of a
640 × 480 image at f = 600), and no codebook view looks like that. Across the ray, the perspective crop's
footprint in the image is exactly the side s(z) above; along it (radially) s(z) / cos θ. On the optical axis
both crops are the same.

**Box ↔ depth** (:func:`box_depth`, :func:`expected_boxes`): a RoI's box is ``(u - s/2, v - s/2, s, s)``;
a detector's tight box of the object gives the depth where the candidates of a box initialisation are drawn.

**Global-search grid** (:func:`search_grid`): image centres on a regular grid at each search depth, the
step a fraction of the crop side there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from rbpose.common.geometry import project_points
from rbpose.proto.camera import Intrinsics

__all__ = [
    "CropGeometry",
    "HasCropGeometry",
    "camera",
    "check_translations",
    "crop_side_px",
    "depth_for_crop_side",
    "roi_centres_and_sides",
    "expected_boxes",
    "expected_box",
    "box_depth",
    "crop_homographies",
    "crop_affines",
    "search_grid",
]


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


def camera(K: object) -> Intrinsics:
    """The validated camera of ``K`` ((3, 3) array-like or :class:`Intrinsics`; see rbpose.proto.camera)."""
    return Intrinsics.from_K(K)


def check_translations(translations: np.ndarray) -> np.ndarray:
    """``translations`` as a finite (N, 3) float64 array of metres with z > 0 (ValueError naming bad rows)."""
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


def _geometry_scalars(geometry: HasCropGeometry) -> tuple[float, float, float]:
    return float(geometry.crop_side_px), float(geometry.d_render_m), float(geometry.f_ref_px)


def crop_side_px(z: np.ndarray | float, K: object, geometry: HasCropGeometry) -> np.ndarray:
    """Side s(z) (px; shape of ``z``) of the RoI of a particle at depth ``z`` (m, > 0; scalar or array).

    ``s = crop_side_px · (d_render / z) · (f_cam / f_ref)`` with ``f_cam = (fx + fy) / 2`` (module docstring).
    ``K``: (3, 3) or :class:`Intrinsics`; ``geometry``: a codebook or :class:`CropGeometry`.
    """
    cam = camera(K)
    crop, d, f_ref = _geometry_scalars(geometry)
    return crop * (d / np.asarray(z, dtype=np.float64)) * (cam.f_mean / f_ref)


def depth_for_crop_side(side_px: np.ndarray | float, K: object, geometry: HasCropGeometry) -> np.ndarray:
    """Depth (m) at which the RoI side is ``side_px`` (px > 0): the inverse of :func:`crop_side_px`."""
    cam = camera(K)
    crop, d, f_ref = _geometry_scalars(geometry)
    return d * crop * cam.f_mean / (f_ref * np.asarray(side_px, dtype=np.float64))


def roi_centres_and_sides(
    K: object, translations: np.ndarray, geometry: HasCropGeometry
) -> tuple[np.ndarray, np.ndarray]:
    """RoI centres (N, 2) (u, v) px (projections of ``translations`` (N, 3) m) and sides (N,) px
    (:func:`crop_side_px` at their depths). Raises ValueError on a bad K, bad translations or z <= 0."""
    cam = camera(K)
    t = check_translations(translations)
    g = CropGeometry.of(geometry)
    return project_points(t, cam.K), crop_side_px(t[:, 2], cam, g)


def expected_boxes(translations: np.ndarray, K: object, geometry: HasCropGeometry) -> np.ndarray:
    """Boxes (N, 4) ``(x, y, w, h)`` px covered by the RoIs of ``translations`` (N, 3) m (across the ray; a
    perspective crop off the axis reaches ``1 / cos θ`` further radially).

    ``(x, y)`` is the top-left corner in the pixel-centre-at-integer convention (the image spans
    ``[-0.5, W - 0.5]``), so the box is ``[x, x + w] × [y, y + h]`` with ``w == h``.
    """
    centres, sides = roi_centres_and_sides(K, translations, geometry)
    return np.stack([centres[:, 0] - sides / 2, centres[:, 1] - sides / 2, sides, sides], axis=1)


def expected_box(t: np.ndarray, K: object, geometry: HasCropGeometry) -> tuple[float, float, float, float]:
    """The box ``(x, y, w, h)`` px of the RoI for one translation ``t`` (3,) m (see :func:`expected_boxes`).

    Inverse use: a RoI of side ``w`` lies at depth :func:`depth_for_crop_side` ``(w)``; for a detector's box
    of the object itself see :func:`box_depth`.
    """
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (3,):
        raise ValueError(f"t must be one translation of shape (3,) in metres, got {t.shape}")
    x, y, w, h = expected_boxes(t[None], K, geometry)[0]
    return float(x), float(y), float(w), float(h)


def box_depth(
    w: float,
    h: float,
    K: object,
    geometry: HasCropGeometry,
    depth_spread: float,
    box_to_crop_ratio: float | None = None,
) -> float:
    """Central depth z0 (m) of the candidates ``z0 · U(1 ± depth_spread)`` of a detector box ``w`` × ``h`` px.

    The box side is measured in ``f_cam`` pixels, ``s = max(w · f_cam / fx, h · f_cam / fy)`` (= max(w, h)
    for square pixels). ``box_to_crop_ratio`` None (default) derives the depth from the object's own size,
    ``geometry.diameter_m`` = D (the largest distance between two of its points): a tight box is at most
    as large as the object's diameter seen from its nearest half, ``s ≤ f_cam · D / (z − D / 2)``, so the
    object can be at most ``z_far = D · (f_cam / s + 1 / 2)`` deep; any view whose box is smaller than its
    diameter (most: measured over random views of the shipped models, the box is 0.6–1.05 × f_cam · D / z)
    is nearer. The candidates end at z_far: ``z0 = z_far / (1 + depth_spread)``. (The codebook crop is no
    measure of a box: it holds the object under every rotation with a margin, 1.1–1.2 × its projected
    diameter, so ``crop side = box side`` put the candidates 1.2–1.3× too deep.)

    A number (legacy): the codebook crop is ``box_to_crop_ratio`` × the box side,
    ``z0 = depth_for_crop_side(ratio · s)``; also the fallback (ratio 1) for a codebook without
    ``diameter_m``.
    """
    cam = camera(K)
    if not (w > 0 and h > 0 and np.isfinite(w) and np.isfinite(h)):
        raise ValueError(f"box size must be finite and positive, got {w} x {h}")
    f = cam.f_mean
    side = max(w * f / cam.fx, h * f / cam.fy)
    diameter = getattr(geometry, "diameter_m", None)
    if box_to_crop_ratio is None and diameter is not None and np.isfinite(diameter) and diameter > 0:
        z_far = float(diameter) * (f / side + 0.5)
        return z_far / (1.0 + depth_spread)
    ratio = 1.0 if box_to_crop_ratio is None else float(box_to_crop_ratio)
    return float(depth_for_crop_side(side * ratio, cam, geometry))


def _crop_focal(t: np.ndarray, geometry: CropGeometry) -> np.ndarray:
    """Focal length (N,) px of the virtual crop camera of particles ``t`` (N, 3) m (module docstring)."""
    return geometry.input_size * geometry.f_ref_px * np.linalg.norm(t, axis=1) / (
        geometry.crop_side_px * geometry.d_render_m
    )


def _ray_rotations(t: np.ndarray) -> np.ndarray:
    """:func:`rbpose.common.geometry.ray_rotation` (N, 3, 3) of translations ``t`` (N, 3) with z > 0, in closed
    form: the rotation about ``e_z × d`` taking ``e_z`` onto ``d = t / |t|``,
    ``R = I + [v]× + [v]×² / (1 + d_z)`` with ``v = e_z × d`` (the same matrix as Rodrigues', 3× cheaper)."""
    d = t / np.linalg.norm(t, axis=1, keepdims=True)
    dx, dy, c = d[:, 0], d[:, 1], d[:, 2]
    k = 1.0 / (1.0 + c)
    R = np.empty((t.shape[0], 3, 3))
    R[:, 0, 0] = 1.0 - dx * dx * k
    R[:, 0, 1] = R[:, 1, 0] = -dx * dy * k
    R[:, 1, 1] = 1.0 - dy * dy * k
    R[:, 0, 2], R[:, 1, 2] = dx, dy
    R[:, 2, 0], R[:, 2, 1] = -dx, -dy
    R[:, 2, 2] = c
    return R


def crop_homographies(K: object, translations: np.ndarray, geometry: HasCropGeometry) -> np.ndarray:
    """Perspective crop maps (N, 3, 3) float64: crop pixel ``(i, j, 1)`` → source pixel (homogeneous).

    ``H_i = K · R_ray(t_i) · K_crop,i⁻¹``, the inverse of ``K_crop · R_look · K⁻¹`` with ``R_look = R_ray(t_i)ᵀ``
    (module docstring): output pixel (i, j) of the S × S crop samples the image at
    ``(x, y) = (p0 / p2, p1 / p2)``, ``p = H_i @ (i, j, 1)``. The crop centre ((S − 1) / 2, (S − 1) / 2) maps to
    the projection of t_i.
    """
    cam = camera(K)
    t = check_translations(translations)
    g = CropGeometry.of(geometry)
    n = t.shape[0]
    if n == 0:
        return np.zeros((0, 3, 3))
    f_c = _crop_focal(t, g)
    c = 0.5 * (g.input_size - 1)
    K_crop_inv = np.zeros((n, 3, 3))
    K_crop_inv[:, 0, 0] = K_crop_inv[:, 1, 1] = 1.0 / f_c
    K_crop_inv[:, 0, 2] = K_crop_inv[:, 1, 2] = -c / f_c
    K_crop_inv[:, 2, 2] = 1.0
    return cam.K[None] @ _ray_rotations(t) @ K_crop_inv


def crop_affines(K: object, translations: np.ndarray, geometry: HasCropGeometry) -> np.ndarray:
    """Square affine crop maps (N, 3, 3) float64 (last row 0 0 1), the crops of rbpose before perspective
    crops: output pixel (i, j) samples ``x = u − s/2 + (i + 0.5) · s / S``, ``y = v − s/2 + (j + 0.5) · s / S``
    around the projection (u, v) of t_i with the side s of :func:`crop_side_px`. Equal to
    :func:`crop_homographies` on the optical axis for square pixels; off the axis the object comes out
    stretched radially by 1 / cos θ."""
    centres, sides = roi_centres_and_sides(K, translations, geometry)
    S = CropGeometry.of(geometry).input_size
    a = sides / S
    n = sides.shape[0]
    M = np.zeros((n, 3, 3))
    M[:, 0, 0] = M[:, 1, 1] = a
    M[:, :2, 2] = centres - sides[:, None] / 2 + 0.5 * a[:, None]
    M[:, 2, 2] = 1.0
    return M


def search_grid(
    width: int, height: int, depths: np.ndarray, sides: np.ndarray, stride: float, max_rois: int
) -> tuple[np.ndarray, np.ndarray]:
    """Candidates of a detector-free global search: ``(uvz (C, 3), half_widths (C, 3))``.

    ``width`` × ``height`` px the image; ``depths`` (D,) m sorted ascending, ``sides`` (D,) px the crop side at
    each (:func:`crop_side_px`). At depth d the image is split into ``nu × nv`` equal cells whose size is
    about ``stride · sides[d]`` px (``nu = ceil(width / step)``), the step widened by 10 % at a time until
    there are at most ``max_rois`` cells in all; a candidate is a cell centre (u px, v px, z m).
    ``half_widths`` are the cell's half sizes (px, px) and the depth half-gap to the neighbouring depths
    (m; ``expm1(gap / 2)`` of the smaller log-depth gap, 10 % with one depth): particles drawn from a
    candidate are spread uniformly over its cell.
    """
    depths = np.asarray(depths, dtype=np.float64)
    sides = np.asarray(sides, dtype=np.float64)
    scale = 1.0
    for _ in range(50):
        steps = np.maximum(stride * sides * scale, 1.0)
        nu = np.maximum(1, np.ceil(width / steps)).astype(int)
        nv = np.maximum(1, np.ceil(height / steps)).astype(int)
        if int((nu * nv).sum()) <= max_rois:
            break
        scale *= 1.1
    rel = np.diff(np.log(depths))
    half_z = np.full(depths.size, 0.1)
    if depths.size > 1:
        gaps = np.minimum(np.concatenate([rel, rel[-1:]]), np.concatenate([rel[:1], rel]))
        half_z = np.expm1(0.5 * gaps)
    uvz, half = [], []
    for d, z in enumerate(depths):
        u = (np.arange(nu[d]) + 0.5) * (width / nu[d])
        v = (np.arange(nv[d]) + 0.5) * (height / nv[d])
        uu, vv = np.meshgrid(u, v, indexing="xy")
        c = uu.size
        uvz.append(np.stack([uu.ravel(), vv.ravel(), np.full(c, z)], axis=1))
        half.append(np.tile([0.5 * width / nu[d], 0.5 * height / nv[d], half_z[d] * z], (c, 1)))
    return np.concatenate(uvz), np.concatenate(half)
