"""View geometry: the in-plane warp against real re-renders, the crop containing the object, and the
codebook crop matching the GPU worker's RoI crop of a camera image."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rbpose.aae.so3_grid import inplane_rotation, view_rotation
from rbpose.aae.views import ViewRenderer, choose_geometry, inplane_warp
from rbpose.common.geometry import random_rotations


@pytest.fixture(scope="module")
def box_views(textured_box):
    from rbpose.scene.renderer import RenderMesh

    v = np.asarray(textured_box.vertices)
    diameter = float(np.linalg.norm(v.max(0) - v.min(0)))
    geometry = choose_geometry(v, diameter, 64)
    vr = ViewRenderer(RenderMesh.from_trimesh(textured_box, "tbox"), geometry)
    yield vr
    vr.close()


@pytest.mark.parametrize("gamma", [37.0, 90.0, 200.0])
def test_inplane_warp_matches_a_rerender(box_views, gamma):
    R0 = view_rotation(np.array([0.4, -0.7, 0.3]))
    base = torch.from_numpy(box_views.render(R0)).permute(2, 0, 1)[None].float()
    truth = box_views.render(inplane_rotation(gamma) @ R0).astype(np.float32)
    warped = inplane_warp(base, torch.tensor([gamma]))[0].permute(1, 2, 0).numpy()
    wrong = inplane_warp(base, torch.tensor([-gamma]))[0].permute(1, 2, 0).numpy()
    err, err_wrong = np.abs(warped - truth).mean(), np.abs(wrong - truth).mean()
    assert err < 3.5, err  # grey levels (measured 2.1: bilinear resampling of a 64 px view)
    assert err_wrong > 4 * err, (err, err_wrong)  # the sign is right


def test_crop_holds_the_object_under_any_rotation(box_views):
    s = box_views.geometry.input_size
    yy, xx = np.mgrid[:s, :s]
    outside = (xx - (s - 1) / 2) ** 2 + (yy - (s - 1) / 2) ** 2 > (s / 2) ** 2
    views = box_views.render_many(random_rotations(30, np.random.default_rng(2)))
    alpha = views[..., 3]
    assert alpha[:, outside].max() == 0  # nothing outside the inscribed circle: warps lose nothing
    assert (alpha > 0).mean() > 0.15  # and the object is not tiny in its crop


def test_codebook_view_equals_the_gpu_worker_crop_of_a_camera_image(box_views):
    """Same object, rendered in a 640x480 camera of another focal length with its reference point on the
    optical axis at d_render, cropped by rbpose.gpu_worker.crops: the codebook view (up to resampling)."""
    crops_mod = pytest.importorskip("rbpose.gpu_worker.crops")
    g = box_views.geometry
    R = random_rotations(1, np.random.default_rng(5))[0]
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    image = box_views.renderer.render([(box_views.mesh, g.pose(R))], K, width=640, height=480).rgb
    geom = crops_mod.CropGeometry(g.crop_side_px, g.d_render_m, g.f_ref_px, g.input_size)
    crop = crops_mod.crop_rois(image, K, np.array([[0.0, 0.0, g.d_render_m]]), geom)[0].astype(np.float32)
    view = box_views.render(R)[..., :3].astype(np.float32)
    assert np.abs(crop - view).mean() < 4.0, np.abs(crop - view).mean()  # measured 1.5
    shifted = np.roll(view, 3, axis=1)
    assert np.abs(crop - shifted).mean() > np.abs(crop - view).mean()


def test_relit_views_keep_the_silhouette_and_change_the_shading(box_views, tmp_path):
    from rbpose.aae.views import TrainingViews, load_or_render_relit_views, random_view_lights

    rng = np.random.default_rng(0)
    draws = [random_view_lights(rng) for _ in range(200)]
    assert all(0.05 <= d.ambient[0] <= 0.5 and 1 <= len(d.lights) <= 2 for d in draws)
    # every light comes from the camera's side, at most 80° off the optical axis
    cosines = [d.lights[0].direction[2] for d in draws]
    assert min(cosines) >= np.cos(np.radians(80.0)) - 1e-9 and max(cosines) <= 1.0
    assert 0.1 < np.mean([len(d.lights) == 2 for d in draws]) < 0.5

    rotations = random_rotations(3, np.random.default_rng(1))
    views = TrainingViews(np.stack([box_views.render(R) for R in rotations]), rotations.astype(np.float32),
                          box_views.geometry)
    relit = load_or_render_relit_views(tmp_path, box_views, views, 2, seed=0, progress=False)
    assert relit.shape == (3, 2, 64, 64, 3) and relit.dtype == np.uint8
    alpha = views.views[..., 3]
    for k in range(2):
        lit = relit[:, k].astype(int)
        assert np.all(lit[alpha == 0] == 0)  # premultiplied: nothing outside the view's own silhouette
        inside = alpha == 255
        assert np.abs(lit[inside] - views.views[..., :3][inside].astype(int)).mean() > 5  # another light
    assert np.abs(relit[:, 0].astype(int) - relit[:, 1]).mean() > 1  # two different lights per view
    again = load_or_render_relit_views(tmp_path, box_views, views, 2, seed=0, progress=False)  # from the cache
    assert np.array_equal(again, relit)
