"""Renderer geometry, masks, depth, colours and errors, checked against projections of the mesh with K."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix, project_points
from rbpose.scene.renderer import Light, Lights, RenderMesh
from tests.scene.scene_fixtures import FACE_COLOURS, make_textured_box, rasterize_triangles


def projected_silhouette(mesh: RenderMesh, T: np.ndarray, K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Boolean (H, W) silhouette of the mesh: its faces projected with K, sampled at pixel centres."""
    v = mesh.vertices @ T[:3, :3].T + T[:3, 3]
    uv = project_points(v, K)
    return rasterize_triangles(uv[mesh.trimesh.faces], hw)


def centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


POSES = [
    pose_matrix(axis_angle_to_matrix(np.array([0.4, -0.7, 0.2])), [0.03, -0.02, 0.5]),
    pose_matrix(axis_angle_to_matrix(np.array([2.0, 0.5, -1.0])), [-0.09, 0.06, 0.8]),
    pose_matrix(np.eye(3), [0.0, 0.0, 0.35]),
]


@pytest.mark.parametrize("T", POSES)
def test_mask_matches_projection_of_mesh(renderer, textured_box, K_320, T):
    mesh = RenderMesh.from_trimesh(textured_box, "box")
    out = renderer.render([(mesh, T)], K_320)
    sil = projected_silhouette(mesh, T, K_320, (240, 320))
    mask = out.mask == 1
    assert out.rgb.shape == (240, 320, 3) and out.rgb.dtype == np.uint8
    assert out.depth.dtype == np.float32 and out.mask.dtype == np.uint16
    # The half-pixel convention matters: a 0.5 px error would show in the centroid.
    assert np.abs(centroid(mask) - centroid(sil)).max() < 0.05
    assert abs(mask.sum() - sil.sum()) / sil.sum() < 0.02
    iou = (mask & sil).sum() / (mask | sil).sum()
    assert iou > 0.99  # both sample coverage at pixel centres: they agree to a few edge pixels


def test_projected_origin_lands_on_object_and_depth_is_metric(renderer, textured_box, K_320):
    mesh = RenderMesh.from_trimesh(textured_box, "box")
    T = POSES[2]  # identity rotation: the camera sees the -z face, a plane at z = t_z + o_z - e_z / 2
    out = renderer.render([(mesh, T)], K_320)
    centre = textured_box.vertices.mean(axis=0)
    u, v = np.round(project_points(T[:3, :3] @ centre + T[:3, 3], K_320)).astype(int)
    assert out.mask[v, u] == 1
    z_face = T[2, 3] + textured_box.vertices[:, 2].min()
    assert abs(out.depth[v, u] - z_face) < 1e-3
    assert np.all(out.depth[out.mask == 0] == 0)


def test_flat_colours_follow_the_texture(renderer, textured_box, K_320):
    mesh = RenderMesh.from_trimesh(textured_box, "box")
    # With R = I the camera sees the -z face; R_y(+90°) turns +x towards the camera, R_x(-90°) turns +y.
    for R, face in [
        (np.eye(3), 5),
        (axis_angle_to_matrix(np.array([0, np.pi / 2, 0])), 0),
        (axis_angle_to_matrix(np.array([-np.pi / 2, 0, 0])), 2),
    ]:
        T = pose_matrix(R, [0.0, 0.0, 0.5])
        out = renderer.render([(mesh, T)], K_320, flat=True)
        inner = cv2.erode((out.mask == 1).astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        colour = np.median(out.rgb[inner], axis=0)
        assert np.abs(colour - FACE_COLOURS[face]).max() <= 3, (face, colour)


def test_vertex_colours_render_like_the_same_colours_in_a_texture(renderer, textured_box, K_320):
    """Vertex colours are sRGB like texture pixels: a box coloured per face by its vertices renders, lit, as the
    textured box with the same face colours does (revision 1 of the colours lifted them: a dark face ~2× lighter)."""
    import trimesh

    coloured = trimesh.Trimesh(textured_box.vertices, textured_box.faces, process=False)
    coloured.visual = trimesh.visual.ColorVisuals(
        coloured, vertex_colors=np.c_[np.repeat(FACE_COLOURS, 4, axis=0), np.full(24, 255)].astype(np.uint8))
    textured, vertex = RenderMesh.from_trimesh(textured_box, "box"), RenderMesh.from_trimesh(coloured, "vc")
    T = POSES[0]
    a, b = renderer.render([(textured, T)], K_320), renderer.render([(vertex, T)], K_320)
    inner = cv2.erode((a.mask == 1).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert inner.sum() > 500 and np.array_equal(a.mask, b.mask)
    # Left: pyrender tints the specular term by the vertex colour but not by the texture (~5 levels here).
    diff = np.abs(a.rgb[inner].astype(int) - b.rgb[inner].astype(int))
    assert np.median(diff) <= 6 and diff.max() <= 12, (np.median(diff), diff.max())


def test_lit_colours_respond_to_lights(renderer, textured_box, K_320):
    mesh = RenderMesh.from_trimesh(textured_box, "box")
    T = POSES[0]
    dim = renderer.render([(mesh, T)], K_320, lights=Lights(ambient=(0.1, 0.1, 0.1), lights=(Light(intensity=0.5),)))
    bright = renderer.render([(mesh, T)], K_320, lights=Lights(ambient=(0.6, 0.6, 0.6), lights=(Light(intensity=3),)))
    red = renderer.render([(mesh, T)], K_320, lights=Lights(ambient=(1.0, 0.0, 0.0), lights=()))
    m = dim.mask == 1
    assert bright.rgb[m].mean() > dim.rgb[m].mean() + 30
    assert red.rgb[m][:, 1:].max() == 0 and red.rgb[m][:, 0].mean() > 30
    point = renderer.render(
        [(mesh, T)], K_320, lights=Lights(lights=(Light("point", position=(0, 0, 0), intensity=2),))
    )
    assert point.rgb[m].mean() > 0


def test_occlusion_masks_and_amodal_depths(renderer, textured_box, K_320):
    back = RenderMesh.from_trimesh(textured_box, "back")
    front = RenderMesh.from_trimesh(make_textured_box((0.04, 0.04, 0.04)), "front")
    T_back = pose_matrix(np.eye(3), [0.0, 0.0, 0.6])
    T_front = pose_matrix(np.eye(3), [0.02, 0.0, 0.4])
    out = renderer.render([(back, T_back), (front, T_front)], K_320, amodal=True)
    assert out.amodal_depth.shape == (2, 240, 320)
    amodal_back, amodal_front = out.amodal_depth > 0
    assert np.array_equal(out.mask == 2, amodal_front)  # the front box is never occluded
    assert np.all(amodal_back[out.mask == 1])  # visible part of the back box lies inside its amodal mask
    hidden = amodal_back & amodal_front
    assert hidden.sum() > 100 and np.all(out.mask[hidden] == 2)
    assert 0.3 < out.visible_fraction(0) < 1.0 and out.visible_fraction(1) == 1.0
    # depth is the nearer surface everywhere
    both = out.depth > 0
    z = np.where(out.amodal_depth > 0, out.amodal_depth, np.inf).min(axis=0)
    assert np.allclose(out.depth[both], z[both], atol=1e-4)


def test_same_mesh_twice_and_reuse(renderer, textured_box, K_320):
    mesh = RenderMesh.from_trimesh(textured_box, "box")
    Ta = pose_matrix(np.eye(3), [-0.08, 0.0, 0.6])
    Tb = pose_matrix(np.eye(3), [0.08, 0.0, 0.6])
    out = renderer.render([(mesh, Ta), (mesh, Tb)], K_320)
    ca, cb = centroid(out.mask == 1), centroid(out.mask == 2)
    assert ca[0] < 160 < cb[0]
    assert abs((out.mask == 1).sum() - (out.mask == 2).sum()) < 0.05 * (out.mask == 1).sum()
    # a later single-item render does not show the second instance any more
    single = renderer.render([(mesh, Ta)], K_320)
    assert single.mask.max() == 1 and (single.mask[:, 170:] == 0).all()
    empty = renderer.render([], K_320)
    assert empty.mask.max() == 0 and empty.depth.max() == 0


def test_resize_per_call_scales_the_image(renderer, textured_box, K_320):
    mesh = RenderMesh.from_trimesh(textured_box, "box")
    T = POSES[0]
    big = renderer.render([(mesh, T)], K_320)
    K_small = K_320.copy()
    K_small[:2] /= 2.5
    small = renderer.render([(mesh, T)], K_small, width=128, height=96)
    assert small.rgb.shape == (96, 128, 3)
    # pixel-centre convention: u_small = (u_big + 0.5) / 2.5 - 0.5 is not what K scaling gives; compare
    # each render with its own projection instead
    for out, K in [(big, K_320), (small, K_small)]:
        sil = projected_silhouette(mesh, T, K, out.mask.shape)
        assert np.abs(centroid(out.mask == 1) - centroid(sil)).max() < 0.15


def test_msaa_switch(textured_box, K_320):
    from rbpose.scene.renderer import Renderer

    mesh = RenderMesh.from_trimesh(textured_box, "box")
    with Renderer(160, 120, msaa=True) as r:
        K = K_320.copy()
        K[:2] /= 2
        T = POSES[0]
        aa = r.render([(mesh, T)], K)
        r.msaa = False
        hard = r.render([(mesh, T)], K)
        sil = projected_silhouette(mesh, T, K, (120, 160))
        for out in (aa, hard):
            assert abs((out.mask == 1).sum() - sil.sum()) / sil.sum() < 0.04
        # anti-aliased edges contain intermediate colours that the single-sample image lacks
        edge = cv2.dilate(sil.astype(np.uint8), np.ones((3, 3))) - cv2.erode(sil.astype(np.uint8), np.ones((3, 3)))
        assert not np.array_equal(aa.rgb[edge > 0], hard.rgb[edge > 0])


def test_bad_inputs_raise_clear_errors(renderer, textured_box, K_320):
    mesh = RenderMesh.from_trimesh(textured_box, "box")
    with pytest.raises(ValueError, match="K must"):
        renderer.render([(mesh, POSES[0])], np.eye(4))
    with pytest.raises(ValueError, match="T_cam_obj"):
        renderer.render([(mesh, np.full((4, 4), np.nan))], K_320)
    with pytest.raises(TypeError, match="RenderMesh"):
        renderer.render([(textured_box, POSES[0])], K_320)
    with pytest.raises(ValueError, match="image size"):
        renderer.render([(mesh, POSES[0])], K_320, width=0)
    with pytest.raises(ValueError, match="intensity"):
        Light(intensity=-1)


def test_closing_one_renderer_leaves_the_others_working(textured_box, K_320):
    """Renderers of one process share an EGL display; closing one (say, a short-lived renderer inside the
    precision probe) must not invalidate a long-lived one (training's, the codebook build's)."""
    from rbpose.scene.renderer import Renderer

    mesh = RenderMesh.from_trimesh(textured_box, "box")
    K = K_320.copy()
    K[:2] /= 2
    with Renderer(160, 120) as long_lived:
        before = long_lived.render([(mesh, POSES[0])], K)
        for _ in range(2):
            with Renderer(80, 60) as short_lived:
                assert (short_lived.render([(mesh, POSES[0])], K, width=80, height=60).mask > 0).any()
        after = long_lived.render([(mesh, POSES[0])], K)  # EGL_BAD_DISPLAY here before the fix
        assert np.array_equal(before.rgb, after.rgb) and np.array_equal(before.mask, after.mask)
    with Renderer(80, 60) as fresh:  # the last one closed terminated the display: a new one opens it again
        assert (fresh.render([(mesh, POSES[0])], K, width=80, height=60).mask > 0).any()
