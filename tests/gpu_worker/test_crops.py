"""RoI crop geometry (docs/algorithm.md §5): pixel-centre convention, scale with depth, cv2 vs grid_sample, the
perspective crop of an off-axis particle."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from rbpose.common.geometry import uvz_to_translation
from rbpose.gpu_worker.crops import (
    CropGeometry,
    crop_rois,
    crop_rois_cv2,
    crop_rois_grid_sample,
    expected_box,
    expected_boxes,
    pyramid_levels,
    roi_centres_and_sides,
)

torch.set_num_threads(2)

GEOM = CropGeometry(crop_side_px=200.0, d_render_m=1.2, f_ref_px=800.0, input_size=64)
K = np.array([[612.0, 0.0, 318.5], [0.0, 608.0, 242.25], [0.0, 0.0, 1.0]])
F_CAM = 0.5 * (K[0, 0] + K[1, 1])


def textured_image(h: int = 480, w: int = 640, seed: int = 0) -> np.ndarray:
    """A frame with fine texture, smooth gradients and hard edges (worst case for interpolation)."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 1.5)
    cv2.rectangle(img, (100, 80), (260, 300), (255, 255, 255), -1)
    cv2.circle(img, (420, 250), 90, (10, 200, 60), -1)
    return img


def random_translations(n: int, seed: int = 1) -> np.ndarray:
    """Particles spread over (and partly beyond) a 640×480 frame, 0.4–2.0 m deep."""
    rng = np.random.default_rng(seed)
    uvz = np.stack([rng.uniform(-40, 680, n), rng.uniform(-40, 520, n), rng.uniform(0.4, 2.0, n)], axis=1)
    return uvz_to_translation(uvz, K).astype(np.float32)


def depth_for_side(side_px: float) -> float:
    """Depth (m) at which the RoI side is ``side_px``."""
    return GEOM.d_render_m * GEOM.crop_side_px * F_CAM / (GEOM.f_ref_px * side_px)


@pytest.mark.parametrize("antialias", [True, False])
def test_methods_agree_within_one_grey_level(antialias: bool) -> None:
    img = textured_image()
    t = random_translations(150)
    _, sides = roi_centres_and_sides(K, t, GEOM)
    assert set(pyramid_levels(sides, GEOM.input_size).tolist()) == {0, 1, 2}  # all code paths exercised
    a = crop_rois(img, K, t, GEOM, method="cv2", antialias=antialias)
    b = crop_rois(img, K, t, GEOM, method="grid_sample", antialias=antialias)
    assert a.shape == b.shape == (150, 64, 64, 3) and a.dtype == b.dtype == np.uint8
    diff = np.abs(a.astype(np.int16) - b.astype(np.int16))
    assert diff.max() <= 1, f"max difference {diff.max()} grey levels"
    assert diff.mean() < 0.05


def test_unit_scale_crop_is_an_exact_sub_image() -> None:
    """Side == S and centre on the pixel grid's half-offset: both methods must copy pixels exactly.

    This pins the pixel-centre convention: output pixel i samples x = u - s/2 + (i + 0.5) s / S — for the affine
    crop anywhere, and for the perspective crop on the optical axis of a square-pixel camera (where the two are
    the same map).
    """
    img = textured_image()
    S = GEOM.input_size
    z = depth_for_side(S)
    x0, y0 = 201, 117
    u, v = x0 + S / 2 - 0.5, y0 + S / 2 - 0.5
    t = uvz_to_translation(np.array([[u, v, z]]), K)
    _, sides = roi_centres_and_sides(K, t, GEOM)
    assert sides[0] == pytest.approx(S, rel=1e-9)
    want = img[y0 : y0 + S, x0 : x0 + S]
    f = 610.0
    K_square = np.array([[f, 0.0, u], [0.0, f, v], [0.0, 0.0, 1.0]])  # principal point at the crop centre
    t_axis = np.array([[0.0, 0.0, GEOM.d_render_m * GEOM.crop_side_px * f / (GEOM.f_ref_px * S)]])
    for method in ("cv2", "grid_sample"):
        got = crop_rois(img, K, t, GEOM, method=method, perspective=False)[0]
        assert np.array_equal(got, want), method
        got = crop_rois(img, K_square, t_axis, GEOM, method=method)[0]
        assert np.array_equal(got, want), method


@pytest.mark.parametrize("method", ["cv2", "grid_sample"])
@pytest.mark.parametrize("z_factor", [1.0, 1.3])
def test_disc_lands_centred_with_the_metric_size(method: str, z_factor: float) -> None:
    """A sphere of metric radius r at the particle's true place appears as a disc centred in its RoI with the
    codebook's radius (r at distance |t| seen as the codebook sees r at d_render), whatever the depth and camera
    focal length; a particle on the same ray but 1.3× too deep gets a 1.3× smaller crop, so the disc fills it
    1.3× larger (the depth cue).
    """
    r_m, z = 0.05, 0.9
    t_true = uvz_to_translation(np.array([[250.3, 190.7, z]]), K)[0]
    # The sphere's exact silhouette (an ellipse off the axis: the rays within asin(r / |t|) of t), 4 × 4
    # supersampled for anti-aliased edges.
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    ys, xs = np.mgrid[0:480, 0:640]
    xs = xs[..., None, None] + sub[None, None, None, :]
    ys = ys[..., None, None] + sub[None, None, :, None]
    xs, ys = np.broadcast_arrays(xs, ys)
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], axis=-1)
    cos_angle = rays @ (t_true / np.linalg.norm(t_true)) / np.linalg.norm(rays, axis=-1)
    coverage = (cos_angle > np.sqrt(1.0 - (r_m / np.linalg.norm(t_true)) ** 2)).mean(axis=(2, 3))
    img = np.repeat(np.round(coverage * 255).astype(np.uint8)[:, :, None], 3, axis=2)
    particle = t_true.copy()
    particle[2] *= z_factor
    particle[:2] *= z_factor  # same ray, further away
    crop = crop_rois(img, K, particle[None], GEOM, method=method)[0, :, :, 0].astype(np.float64) / 255.0
    S = GEOM.input_size
    ys, xs = np.mgrid[0:S, 0:S]
    mass = crop.sum()
    cx, cy = (crop * xs).sum() / mass, (crop * ys).sum() / mass
    radius = np.sqrt(mass / np.pi)
    d = np.linalg.norm(t_true)
    want = S * GEOM.f_ref_px * d / (GEOM.crop_side_px * GEOM.d_render_m) * r_m / np.sqrt(d * d - r_m * r_m) * z_factor
    assert cx == pytest.approx((S - 1) / 2, abs=0.1) and cy == pytest.approx((S - 1) / 2, abs=0.1)
    assert radius == pytest.approx(want, rel=0.02)


@pytest.mark.parametrize("method", ["cv2", "grid_sample"])
def test_antialiasing_removes_aliasing_of_fine_stripes(method: str) -> None:
    """Columns alternating black/white, cropped at 4 source px per output px: the box pyramid gives the mean
    grey (128 ± a few); plain bilinear picks near-whole columns and keeps a strong, wrong pattern."""
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, ::2] = 255
    S = GEOM.input_size
    t = uvz_to_translation(np.array([[320.2, 240.1, depth_for_side(4.1 * S)]]), K)
    assert pyramid_levels(roi_centres_and_sides(K, t, GEOM)[1], S).tolist() == [2]
    smooth = crop_rois(img, K, t, GEOM, method=method, antialias=True)[0].astype(float)
    aliased = crop_rois(img, K, t, GEOM, method=method, antialias=False)[0].astype(float)
    assert abs(smooth.mean() - 127.5) < 2 and smooth.std() < 3
    assert aliased.std() > 40
    assert pyramid_levels(np.array([63.0, 64.0, 127.9, 128.0, 300.0]), 64).tolist() == [0, 0, 0, 1, 2]
    assert pyramid_levels(np.array([300.0]), 64, antialias=False).tolist() == [0]


def test_expected_box_of_the_codebook_view_is_the_reference_crop() -> None:
    """At t = (0, 0, d_render) with f = f_ref the box is the codebook crop around the principal point."""
    Kref = np.array([[GEOM.f_ref_px, 0, 320.0], [0, GEOM.f_ref_px, 240.0], [0, 0, 1]])
    x, y, w, h = expected_box(np.array([0.0, 0.0, GEOM.d_render_m]), Kref, GEOM)
    s = GEOM.crop_side_px
    assert (x, y, w, h) == pytest.approx((320 - s / 2, 240 - s / 2, s, s))
    # Inverse use: depth from a box side.
    t = np.array([0.1, -0.05, 0.7])
    x, y, w, h = expected_box(t, K, GEOM)
    assert depth_for_side(w) == pytest.approx(0.7)
    assert (x + w / 2, y + h / 2) == pytest.approx(
        (K[0, 0] * t[0] / t[2] + K[0, 2], K[1, 1] * t[1] / t[2] + K[1, 2])
    )
    boxes = expected_boxes(random_translations(5), K, GEOM)
    assert boxes.shape == (5, 4) and np.all(boxes[:, 2] == boxes[:, 3])


def test_outside_the_image_is_black() -> None:
    img = np.full((100, 100, 3), 200, np.uint8)
    t = uvz_to_translation(np.array([[-500.0, 50.0, 1.0], [50.0, 50.0, 1.0]]), K)
    for method in ("cv2", "grid_sample"):
        crops = crop_rois(img, K, t, GEOM, method=method)
        assert crops[0].max() == 0, method
        assert crops[1, 32, 32].tolist() == [200, 200, 200], method


@pytest.mark.parametrize("perspective", [True, False], ids=["perspective", "affine"])
@pytest.mark.parametrize("shape", [(480, 640), (481, 639)], ids=["even", "odd"])
def test_a_crop_does_not_depend_on_the_other_particles_of_its_job(perspective: bool, shape: tuple) -> None:
    """The cv2 path builds the pyramid of the window the job's RoIs read only; a RoI's crop must be the same
    bits alone, among its job's particles, and beside particles at the frame's far corners (whose window is
    the whole frame), whatever the frame's size."""
    h, w = shape
    img = textured_image(h, w, seed=3)
    t = random_translations(40, seed=4)
    corners = uvz_to_translation(np.array([[-30.0, -30.0, 0.45], [w + 30.0, h + 30.0, 0.45]]), K)
    together = crop_rois_cv2(img, K, t, GEOM, perspective=perspective)
    whole = crop_rois_cv2(img, K, np.concatenate([t, corners.astype(np.float32)]), GEOM, perspective=perspective)
    assert pyramid_levels(roi_centres_and_sides(K, t, GEOM)[1], GEOM.input_size).max() >= 2  # deep levels in use
    assert np.array_equal(whole[: len(t)], together)
    for i in range(0, len(t), 7):
        assert np.array_equal(crop_rois_cv2(img, K, t[i : i + 1], GEOM, perspective=perspective)[0], together[i]), i


def test_output_follows_the_input_type_and_empty_batches_work() -> None:
    img = textured_image()
    t = random_translations(4)
    timg = torch.from_numpy(img)
    assert isinstance(crop_rois(timg, K, t, GEOM), torch.Tensor)
    assert isinstance(crop_rois(timg, K, t, GEOM, method="grid_sample"), torch.Tensor)
    assert isinstance(crop_rois(img, K, t, GEOM, method="grid_sample"), np.ndarray)
    assert np.array_equal(crop_rois(timg, K, t, GEOM, method="cv2").numpy(), crop_rois_cv2(img, K, t, GEOM))
    assert crop_rois_grid_sample(timg, K, t, GEOM).device == timg.device
    for method in ("cv2", "grid_sample"):
        assert crop_rois(img, K, np.zeros((0, 3)), GEOM, method=method).shape == (0, 64, 64, 3)
        flipped = img[:, :, ::-1]  # a channel-reversed view (negative strides), as from BGR → RGB
        assert np.array_equal(
            crop_rois(flipped, K, t, GEOM, method=method), crop_rois(flipped.copy(), K, t, GEOM, method=method)
        )


def test_geometry_is_read_from_any_codebook_like_object() -> None:
    class Book:
        crop_side_px, d_render_m, f_ref_px, input_size = 200.0, 1.2, 800.0, 64

    assert CropGeometry.of(Book()) == GEOM
    with pytest.raises(ValueError, match="lacks 'input_size'"):
        CropGeometry.of(type("Partial", (), {"crop_side_px": 1.0, "d_render_m": 1.0, "f_ref_px": 1.0})())
    with pytest.raises(ValueError, match="d_render_m"):
        CropGeometry(crop_side_px=200.0, d_render_m=float("nan"), f_ref_px=800.0, input_size=64)
    with pytest.raises(ValueError, match="input_size"):
        CropGeometry(crop_side_px=200.0, d_render_m=1.0, f_ref_px=800.0, input_size=0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"translations": np.zeros((4, 2))}, r"translations must have shape \(N, 3\)"),
        ({"translations": np.array([[0.0, 0.0, np.nan]])}, "NaN"),
        ({"translations": np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -0.5]])}, r"z > 0 m\); rows \[1\]"),
        ({"translations": np.array([[0.0, 0.0, 0.0]])}, "in front of the camera"),
        ({"K": np.eye(4)}, r"K must be a \(3, 3\)"),
        ({"K": np.diag([np.inf, 1.0, 1.0])}, "K contains NaN"),
        ({"K": np.diag([-600.0, 600.0, 1.0])}, "positive focal"),
        ({"image": np.zeros((480, 640), np.uint8)}, r"\(H, W, 3\) uint8"),
        ({"image": np.zeros((480, 640, 3), np.float32)}, r"\(H, W, 3\) uint8"),
        ({"image": torch.zeros((480, 640, 4), dtype=torch.uint8)}, r"\(H, W, 3\) uint8"),
        ({"image": [[0]]}, "numpy array or a torch tensor"),
        ({"method": "nearest"}, "method must be"),
    ],
)
def test_bad_inputs_raise_clear_errors(kwargs: dict, message: str) -> None:
    args = {"image": textured_image(), "K": K, "translations": random_translations(3), "method": "auto"}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        crop_rois(args["image"], args["K"], args["translations"], GEOM, method=args["method"])
    with pytest.raises(ValueError):
        expected_box(np.zeros(2), K, GEOM)


@pytest.fixture(scope="module")
def mustard():
    """The YCB mustard bottle, its codebook view geometry (aae.views) and one shared renderer."""
    from rbpose.aae.views import ViewRenderer, choose_geometry
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh

    info = get_object("006_mustard_bottle")
    mesh = RenderMesh.from_object(info)
    geometry = choose_geometry(mesh.vertices, info.diameter_m, 64)
    renderer = Renderer(640, 480, msaa=False)
    yield mesh, geometry, renderer, ViewRenderer(mesh, geometry, renderer=renderer)
    renderer.close()


@pytest.mark.parametrize("uvz", [(320.0, 240.0, 0.7), (430.0, 160.0, 0.65), (210.0, 330.0, 0.5), (330, 250, 1.3)])
def test_crop_of_a_render_matches_the_codebook_view(mustard, uvz: tuple) -> None:
    """Render the object in a 640×480 camera at translation t (its reference point ``center_m``) with the
    egocentric rotation of an allocentric R; the RoI crop at t must overlay the codebook view of R rendered by
    aae.views (object silhouettes IoU ≥ 0.93, both crop methods); a wrong depth or centre must not."""
    from rbpose.common.geometry import allocentric_to_egocentric, axis_angle_to_matrix, pose_matrix

    mesh, geometry, renderer, views = mustard
    R = axis_angle_to_matrix(np.array([0.4, -1.0, 0.3]))
    view_alpha = views.render(R)[..., 3] > 127
    t = uvz_to_translation(np.array(uvz, dtype=np.float64), K)
    R_ego = allocentric_to_egocentric(R, t)
    out = renderer.render([(mesh, pose_matrix(R_ego, t - R_ego @ np.asarray(geometry.center_m)))], K)
    silhouette = np.repeat(((out.mask > 0) * 255).astype(np.uint8)[..., None], 3, axis=2)
    side = roi_centres_and_sides(K, t[None], geometry)[1][0]
    shift = 0.3 * side * t[2] / F_CAM
    candidates = np.array([t, t * 1.3, t * 0.75, t + [shift, 0.0, 0.0], t + [0.0, -shift, 0.0]])
    for method in ("cv2", "grid_sample"):
        crops = crop_rois(silhouette, K, candidates, geometry, method=method)[..., 0] > 127
        iou = [(c & view_alpha).sum() / (c | view_alpha).sum() for c in crops]
        assert iou[0] >= 0.93, (method, iou)
        assert max(iou[1:]) < 0.7, (method, iou)


@pytest.mark.parametrize("rotvec", [(0.4, -1.0, 0.3), (1.2, 0.3, -0.5), (0.0, 0.0, 0.0)])
def test_crop_30_degrees_off_axis_matches_the_on_axis_view(mustard, rotvec: tuple) -> None:
    """The object 30° off the optical axis and on it at the same distance, with the same allocentric rotation
    (the same viewing direction: egocentric R_ray(t) · R, as the filter converts): the perspective crop of the
    off-axis render overlays the crop of the on-axis render and the codebook view (silhouette IoU ≥ 0.95, both
    methods). The square affine crop (the crops before) leaves the off-axis object stretched radially by
    1 / cos 30° = 1.15 and does not (IoU 0.82-0.86 measured)."""
    from rbpose.common.geometry import allocentric_to_egocentric, axis_angle_to_matrix, pose_matrix

    mesh, geometry, renderer, views = mustard
    W, H = 1280, 960
    K_wide = np.array([[600.0, 0.0, 639.5], [0.0, 600.0, 479.5], [0.0, 0.0, 1.0]])
    R = axis_angle_to_matrix(np.array(rotvec))
    view = views.render(R)[..., 3] > 127
    th, az = np.radians(30.0), np.radians(35.0)
    t_off = 0.8 * np.array([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)])
    t_on = np.array([0.0, 0.0, 0.8])
    silhouettes = {}
    for name, t in (("off", t_off), ("on", t_on)):
        R_ego = allocentric_to_egocentric(R, t)
        out = renderer.render([(mesh, pose_matrix(R_ego, t - R_ego @ np.asarray(geometry.center_m)))], K_wide, W, H)
        silhouettes[name] = np.repeat(((out.mask > 0) * 255).astype(np.uint8)[..., None], 3, axis=2)

    def iou(a, b):
        return (a & b).sum() / (a | b).sum()

    for method in ("cv2", "grid_sample"):
        on = crop_rois(silhouettes["on"], K_wide, t_on[None], geometry, method=method)[0, ..., 0] > 127
        off = crop_rois(silhouettes["off"], K_wide, t_off[None], geometry, method=method)[0, ..., 0] > 127
        assert iou(off, on) >= 0.95 and iou(off, view) >= 0.95, (method, iou(off, on), iou(off, view))
        affine = crop_rois(silhouettes["off"], K_wide, t_off[None], geometry, method=method, perspective=False)
        affine = affine[0, ..., 0] > 127
        assert iou(affine, on) < 0.9 and iou(affine, view) < 0.9, (method, iou(affine, on), iou(affine, view))
