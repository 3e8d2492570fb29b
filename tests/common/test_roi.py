"""One camera model and one RoI geometry (rbpose.common.roi): the crop side, box ↔ depth, the crop maps and
the K rule are the same wherever they are used (crops, tracker, synthetic scorer, sources, BOP, metrics)."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.common.geometry import project_points, ray_rotation, uvz_to_translation
from rbpose.filter_worker.rbpf import RBPFTracker
from rbpose.filter_worker.synthetic import SyntheticSimilarity, synthetic_codebook
from rbpose.gpu_worker.crops import CropGeometry, roi_centres_and_sides

# The defect tests here (one crop side, one K rule) use only APIs that predate rbpose.common.roi, so they run
# (and failed) against the code before it; the tests of the new module import it inside.

# Deliberately non-square pixels: a side written with fx alone (as the tracker and the synthetic scorer did)
# differs from one with (fx + fy) / 2 (the crops) by 6 %.
K_ANISO = np.array([[560.0, 0.0, 330.0], [0.0, 640.0, 236.0], [0.0, 0.0, 1.0]])
GEOM = CropGeometry(crop_side_px=200.0, d_render_m=1.2, f_ref_px=800.0, input_size=64)


def test_crop_side_is_one_formula_in_crops_tracker_and_synthetic_scorer():
    cb = synthetic_codebook(30.0, 8)
    z = np.array([0.4, 0.8, 1.7])
    want = cb.crop_side_px * cb.d_render_m / z * (0.5 * (560.0 + 640.0)) / cb.f_ref_px
    t = uvz_to_translation(np.stack([np.full(3, 300.0), np.full(3, 200.0), z], axis=1), K_ANISO)
    np.testing.assert_allclose(roi_centres_and_sides(K_ANISO, t, cb)[1], want, rtol=1e-12)  # the GPU crops
    tracker = RBPFTracker(cb, K_ANISO, rng=np.random.default_rng(0))
    np.testing.assert_allclose(tracker._crop_side_px(z), want, rtol=1e-12)  # grid, refinement, lookalikes
    # the synthetic scorer: a particle one centre_sigma crop side off the true centre keeps exp(-1/2) of the
    # peak gain (its side is the crops' side, not fx's)
    model = SyntheticSimilarity(cb, K_ANISO, noise=0.0, rotation_sigma_deg=1e6)  # rotation term ≈ 1
    T = np.eye(4)
    T[:3, 3] = t[1]
    off = want[1] * model.centre_sigma
    uv = project_points(t[1], K_ANISO)
    parts = uvz_to_translation(np.array([[uv[0], uv[1], z[1]], [uv[0] + off, uv[1], z[1]]]), K_ANISO)
    gain = model.similarities(parts, T, np.random.default_rng(0)).max(axis=1) - model.background
    assert gain[1] / gain[0] == pytest.approx(np.exp(-0.5), rel=1e-3)
    from rbpose.common.roi import crop_side_px, depth_for_crop_side

    np.testing.assert_allclose(crop_side_px(z, K_ANISO, cb), want, rtol=1e-12)  # the one formula
    np.testing.assert_allclose(depth_for_crop_side(want, K_ANISO, cb), z, rtol=1e-12)


def test_box_depth_ends_the_candidates_where_the_diameter_fills_the_box():
    from rbpose.common.roi import box_depth, depth_for_crop_side, expected_box

    cb = synthetic_codebook(30.0, 8, diameter_m=0.2)
    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    z = 0.9
    side = 600.0 * 0.2 / (z - 0.1)  # the largest box the object can have at z: its diameter from its near half
    assert box_depth(side, 0.5 * side, K, cb, 0.25) * 1.25 == pytest.approx(z)
    assert box_depth(0.5 * side, side, K, cb, 0.0) == pytest.approx(z)
    # non-square pixels: the box is measured in f_cam pixels along each axis
    assert box_depth(side * 560.0 / 600.0, 10.0, K_ANISO, cb, 0.0) == pytest.approx(z)
    # the old rule on request: the crop is `ratio` times the box
    assert box_depth(80.0, 60.0, K, cb, 0.25, box_to_crop_ratio=1.0) == pytest.approx(
        float(depth_for_crop_side(80.0, K, cb))
    )
    with pytest.raises(ValueError, match="box size"):
        box_depth(0.0, 10.0, K, cb, 0.25)
    # RoI box of a translation and back
    t = np.array([0.1, -0.05, 0.7])
    x, y, w, h = expected_box(t, K, cb)
    assert w == h and float(depth_for_crop_side(w, K, cb)) == pytest.approx(0.7)


def test_search_grid_cells_cover_the_image_at_a_step_of_a_crop_side_fraction():
    from rbpose.common.roi import crop_side_px, search_grid

    depths = np.array([0.5, 1.0])
    sides = crop_side_px(depths, K_ANISO, GEOM)
    uvz, half = search_grid(640, 480, depths, sides, 0.25, 4096)
    for z, s in zip(depths, sides, strict=True):
        rows = uvz[:, 2] == z
        nu = int(np.ceil(640 / (0.25 * s)))
        assert rows.sum() == nu * int(np.ceil(480 / (0.25 * s)))
        assert np.allclose(half[rows, 0], 320.0 / nu) and uvz[rows, 0].min() == pytest.approx(320.0 / nu)
    np.testing.assert_allclose(half[:, 2], np.where(uvz[:, 2] == 0.5, 0.5, 1.0) * np.expm1(0.5 * np.log(2)))
    uvz, _ = search_grid(640, 480, depths, sides, 0.25, 100)  # widened until it fits
    assert len(uvz) <= 100


def test_perspective_crop_map_is_a_virtual_camera_turned_toward_the_particle():
    """The crop centre maps to the particle's projection; the crop's rays are the virtual camera's rays turned by
    R_ray(t) (the filter's allocentric rotation); on the optical axis the map is the affine crop's."""
    from rbpose.common.roi import crop_affines, crop_homographies
    from rbpose.proto.camera import Intrinsics

    cam = Intrinsics(600.0, 600.0, 319.5, 239.5)
    S = GEOM.input_size
    t = np.array([[0.0, 0.0, 0.8], [0.8 * np.tan(np.radians(30.0)), 0.0, 0.8], [0.3, -0.25, 0.7]])
    H = crop_homographies(cam, t, GEOM)
    c = np.array([(S - 1) / 2, (S - 1) / 2, 1.0])
    centre = H @ c
    np.testing.assert_allclose(centre[:, :2] / centre[:, 2:], project_points(t, cam.K), atol=1e-9)
    np.testing.assert_allclose(H[0], crop_affines(cam, t[:1], GEOM)[0], atol=1e-12)
    # a crop pixel's ray, rotated back by R_ray(t)ᵀ, is the ray of the same pixel in the on-axis crop
    f_c = S * GEOM.f_ref_px * np.linalg.norm(t, axis=1) / (GEOM.crop_side_px * GEOM.d_render_m)
    pix = np.array([3.0, 50.0, 1.0])
    rays = np.linalg.solve(cam.K, (H @ pix).T).T
    rays = np.einsum("nji,nj->ni", ray_rotation(t), rays)
    rays /= rays[:, 2:]
    np.testing.assert_allclose(rays[:, :2], (pix[:2] - (S - 1) / 2)[None] / f_c[:, None], atol=1e-12)


def _image_folder(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 8, 3), np.uint8))
    return tmp_path


def _render_nothing(K):
    import os

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from rbpose.scene.renderer import Renderer

    with Renderer(16, 16) as r:
        r.render([], K)


# A skewed K and a K scaled by 2: before, the wire decoder refused the second but passed the first, the
# renderer refused both, the crops, tracker, sources and metrics passed both (with fx alone or neither check).
SKEWED = np.array([[600.0, 3.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
SCALED = 2.0 * np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("bad", [SKEWED, SCALED], ids=["skewed", "scaled"])
def test_every_entry_point_of_a_K_applies_the_one_rule(bad, tmp_path):
    from rbpose.client.camera import check_intrinsics
    from rbpose.evaluation.metrics import mspd_error
    from rbpose.gpu_worker.crops import crop_rois
    from rbpose.scene.bop import BopSceneWriter
    from rbpose.scene.sources import ImageFolderSource

    cb = synthetic_codebook(30.0, 8)
    t = np.array([[0.0, 0.0, 1.0]])
    entry_points = {
        "client": lambda: check_intrinsics(bad),
        "crops": lambda: crop_rois(np.zeros((48, 64, 3), np.uint8), bad, t, GEOM),
        "tracker": lambda: RBPFTracker(cb, bad),
        "sources": lambda: ImageFolderSource(_image_folder(tmp_path), K=bad),
        "bop": lambda: BopSceneWriter(tmp_path / "bop", 0).add_frame(0, np.zeros((8, 8, 3), np.uint8), None, bad, []),
        "metrics": lambda: mspd_error(np.zeros((1, 3)), np.eye(3), t[0], np.eye(3), t[0], bad),
        "renderer": lambda: _render_nothing(bad),
    }
    messages = {}
    for name, call in entry_points.items():
        with pytest.raises(ValueError) as err:
            call()
        messages[name] = str(err.value)
    assert all("pinhole" in m for m in messages.values()), messages
    from rbpose.proto.camera import Intrinsics

    with pytest.raises(ValueError, match="pinhole"):
        Intrinsics.from_K(bad)
