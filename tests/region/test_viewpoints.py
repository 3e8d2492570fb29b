"""The sparse viewpoint model: contour points on the rendered silhouette's edge, normals outward, files."""

from __future__ import annotations

import numpy as np
import pytest
from region_fixtures import K

from rbpose.region.refiner import RegionRefiner
from rbpose.region.viewpoints import (
    VIEWPOINTS_NPZ,
    ViewpointModel,
    build_viewpoint_model,
    fibonacci_directions,
)


def test_directions_cover_the_sphere_evenly():
    d = fibonacci_directions(500)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.abs(d.mean(axis=0)).max() < 0.01
    nearest = np.sort(d @ d.T, axis=1)[:, -2]  # cos of each direction's nearest neighbour
    spacing = np.degrees(np.arccos(nearest))
    assert spacing.max() < 2.0 * spacing.min() + 1.0, (spacing.min(), spacing.max())


def test_contour_points_lie_on_the_silhouette_edge_with_outward_normals(mustard_frame, mustard_viewpoints):
    import cv2

    rgb, T, info = mustard_frame
    from rbpose.scene.renderer import Renderer, RenderMesh

    with Renderer(640, 480) as r:
        mask = (r.render([(RenderMesh.from_object(info, max_texture_px=256), T)], K, depth_only=True).depth > 0)
    m = mask.astype(np.uint8)
    edge = np.maximum(cv2.distanceTransform(1 - m, cv2.DIST_L2, 5), cv2.distanceTransform(m, cv2.DIST_L2, 5))
    X, uv, n2, fg_px, bg_px = RegionRefiner(mustard_viewpoints)._project(T, K, mask.shape)
    ij = np.rint(uv).astype(int)
    # the nearest stored view is up to ~3 degrees from this one: most points within 2 px of the edge
    assert np.median(edge[ij[:, 1], ij[:, 0]]) <= 1.5
    assert np.mean(edge[ij[:, 1], ij[:, 0]] <= 3.0) > 0.9
    out = np.rint(uv + 4 * n2).astype(int)
    inside = np.rint(uv - 4 * n2).astype(int)
    assert np.mean(m[out[:, 1], out[:, 0]] == 0) > 0.9 and np.mean(m[inside[:, 1], inside[:, 0]] == 1) > 0.9
    assert (fg_px > 0).all() and (bg_px > 0).all()


def test_a_small_model_builds_saves_and_loads(tmp_path, mustard_frame):
    from rbpose.scene.renderer import RenderMesh

    _, _, info = mustard_frame
    model = build_viewpoint_model(RenderMesh.from_object(info, max_texture_px=64), info.name, info.center_m,
                                  info.diameter_m, n_views=12, n_points=40, image_px=160, progress=False)
    assert model.centres.shape == (12, 40, 3) and model.nbytes() == 12 * 3 * 4 + 12 * 40 * 8 * 4
    # every point lies on the object: within its diameter of the reference point
    assert np.linalg.norm(model.centres - model.center_m, axis=-1).max() < 0.6 * info.diameter_m
    model.save(tmp_path)
    back = ViewpointModel.load(tmp_path)
    assert np.array_equal(back.centres, model.centres) and back.object_name == info.name


def test_a_damaged_file_is_a_clear_error(tmp_path):
    (tmp_path / VIEWPOINTS_NPZ).write_bytes(b"not a numpy file")
    with pytest.raises(ValueError, match="damaged viewpoint model"):
        ViewpointModel.load(tmp_path)
    with pytest.raises(FileNotFoundError):
        ViewpointModel.load(tmp_path / "nowhere")


def test_wrong_shapes_and_nans_are_refused():
    ok = dict(directions=np.zeros((2, 3)), centres=np.zeros((2, 5, 3)), normals=np.zeros((2, 5, 3)),
              fg_dist=np.zeros((2, 5)), bg_dist=np.zeros((2, 5)), center_m=np.zeros(3))
    ViewpointModel("x", diameter_m=0.1, **ok)
    with pytest.raises(ValueError, match="fg_dist"):
        ViewpointModel("x", diameter_m=0.1, **{**ok, "fg_dist": np.zeros((2, 4))})
    bad = ok["centres"].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="centres"):
        ViewpointModel("x", diameter_m=0.1, **{**ok, "centres": bad})


@pytest.mark.parametrize("distance_d", [5.0, 8.0])
def test_refined_depth_is_unbiased_at_working_distances(distance_d):
    """Contour points at the edge pixel's depth (format 1) sat too near along their view's ray; seen from
    another distance they fall inside the silhouette, and the refiner, started at the truth on the flat
    silhouette, moved a soup can 0.44 % / 0.65 % nearer at 5 / 8 diameters (mean of 12 rotations); with the
    depths extrapolated to the silhouette 0.13 % / 0.21 %."""
    from rbpose.common.geometry import pose_matrix, random_rotations
    from rbpose.common.paths import model_folder
    from rbpose.region.viewpoints import ensure_viewpoint_model
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh

    info = get_object("005_tomato_soup_can")
    refiner = RegionRefiner(ensure_viewpoint_model(model_folder(info.name), progress=False))
    errors = []
    with Renderer(640, 480) as r:
        mesh = RenderMesh.from_object(info, max_texture_px=64)
        for R in random_rotations(12, np.random.default_rng(1)):
            T = pose_matrix(R, np.array([0.02, -0.01, distance_d * info.diameter_m]) - R @ info.center_m)
            mask = r.render([(mesh, T)], K, depth_only=True).depth > 0
            image = np.repeat(np.where(mask, 200, 60).astype(np.uint8)[..., None], 3, axis=2)
            res = refiner.refine(image, K, T)
            assert res.converged
            centre_z = (R @ info.center_m + T[:3, 3])[2]
            errors.append((res.pose[:3, :3] @ info.center_m + res.pose[:3, 3])[2] / centre_z - 1.0)
    assert abs(np.mean(errors)) < 0.003, np.round(np.array(errors) * 100, 2)


def test_a_face_near_edge_on_does_not_pull_the_refiner_off():
    """Views rendered from 3 diameters (format 2) see a face within ~10° of edge-on on part of the object but not
    from the tracking distance, so its contour points sat elsewhere: on the clean silhouette of the potted meat
    can at these two poses (the hard-scene benchmark's hidden-jump scene 0, frames 51 and 54, at 6 d), the
    refiner started at the truth left it 14° and 28 / 23 mm (3.5 / 2.8 %) nearer. Views from 8 d: it stays."""
    from rbpose.common.geometry import rotation_angle_deg
    from rbpose.common.paths import model_folder
    from rbpose.region.viewpoints import ensure_viewpoint_model
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh

    info = get_object("010_potted_meat_can")
    refiner = RegionRefiner(ensure_viewpoint_model(model_folder(info.name), progress=False))
    K_scene = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])
    poses = [([0.0194, -0.2168, -0.976, 0.8926, 0.4435, -0.0808, 0.4504, -0.8697, 0.2021], [81.43, 23.81, 789.67]),
             ([0.0077, -0.1903, -0.9817, 0.8777, 0.4717, -0.0845, 0.4792, -0.861, 0.1706], [79.75, 26.51, 797.01])]
    with Renderer(640, 480) as r:
        mesh = RenderMesh.from_object(info, max_texture_px=64)
        for rot, t_mm in poses:
            U, _, Vt = np.linalg.svd(np.reshape(rot, (3, 3)))
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = U @ Vt, np.asarray(t_mm) / 1000.0
            mask = r.render([(mesh, T)], K_scene, depth_only=True).depth > 0
            image = np.repeat(np.where(mask, 200, 60).astype(np.uint8)[..., None], 3, axis=2)
            P, hist = T, None
            for _ in range(3):
                res = refiner.refine(image, K_scene, P, hist)
                P, hist = res.pose, res.histograms
            centre = T[:3, :3] @ info.center_m + T[:3, 3]
            moved = (P[:3, :3] @ info.center_m + P[:3, 3] - centre) @ centre / np.linalg.norm(centre)
            assert abs(moved) < 0.005 * np.linalg.norm(centre), moved
            assert rotation_angle_deg(P[:3, :3], T[:3, :3]) < 3.0
