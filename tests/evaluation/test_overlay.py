"""Overlays land where the model projects; the video writer writes readable files."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from rbpose.common.geometry import axis_angle_to_matrix, project_points
from rbpose.evaluation import overlay as ov

W, H = 640, 480
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
T = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def cube() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(0.1, 0.1, 0.1))  # 8 vertices, 12 triangles, centred


def test_cube_silhouette_is_the_projected_front_face(cube: trimesh.Trimesh) -> None:
    mask = ov.silhouette_mask(cube.vertices, cube.faces, np.eye(3), T, K, (W, H))
    assert mask.shape == (H, W) and mask.dtype == np.uint8
    half = 500 * 0.05 / 0.95  # the front face (z = 0.95 m) bounds the silhouette: 26.3 px
    vs, us = np.nonzero(mask)
    assert us.min() == pytest.approx(320 - half, abs=1.0) and us.max() == pytest.approx(320 + half, abs=1.0)
    assert vs.min() == pytest.approx(240 - half, abs=1.0) and vs.max() == pytest.approx(240 + half, abs=1.0)
    assert np.count_nonzero(mask) == pytest.approx((2 * half) ** 2, rel=0.05)


def test_rotated_cube_silhouette_matches_hull_of_projected_vertices(cube: trimesh.Trimesh) -> None:
    R = axis_angle_to_matrix(np.array([0.4, 0.7, -0.2]))
    t = np.array([0.05, -0.03, 0.8])
    mask = ov.silhouette_mask(cube.vertices, cube.faces, R, t, K, (W, H)) > 0
    uv = project_points(cube.vertices @ R.T + t, K)
    hull = np.zeros((H, W), np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(np.round(uv * 16).astype(np.int32)), 1, shift=4)
    hull = hull > 0
    iou = np.sum(mask & hull) / np.sum(mask | hull)
    assert iou > 0.97  # a convex object's silhouette is the hull of its projected vertices


def test_contour_lands_on_the_cube_outline(cube: trimesh.Trimesh) -> None:
    img = np.zeros((H, W, 3), np.uint8)
    ov.draw_contour(img, cube.vertices, np.eye(3), T, K, faces=cube.faces, colour=(0, 255, 0), thickness=1)
    vs, us = np.nonzero(img[..., 1])
    half = 500 * 0.05 / 0.95
    # Every drawn pixel is on the square's border (Chebyshev distance from the centre = half, ± 2 px).
    cheb = np.maximum(np.abs(us - 320), np.abs(vs - 240))
    assert len(us) > 150 and np.all(np.abs(cheb - half) <= 2.0)
    assert img[240, 320].sum() == 0  # inside untouched
    # Convex hull without faces gives the same outline for a cube.
    img2 = np.zeros_like(img)
    ov.draw_contour(img2, cube.vertices, np.eye(3), T, K, colour=(0, 255, 0), thickness=1)
    vs2, us2 = np.nonzero(img2[..., 1])
    cheb2 = np.maximum(np.abs(us2 - 320), np.abs(vs2 - 240))
    assert np.all(np.abs(cheb2 - half) <= 2.0)


def test_axes_colours_and_directions() -> None:
    img = np.zeros((H, W, 3), np.uint8)
    ov.draw_axes(img, np.eye(3), T, K, length_m=0.05, thickness=3)
    assert tuple(img[240, 335]) == (255, 0, 0)  # x: right, red (RGB)
    assert tuple(img[255, 320]) == (0, 255, 0)  # y: down, green
    img = np.zeros((H, W, 3), np.uint8)
    Rx90 = axis_angle_to_matrix(np.array([np.pi / 2, 0.0, 0.0]))  # object z -> camera -y (up)
    ov.draw_axes(img, Rx90, T, K, length_m=0.05, thickness=3)
    assert tuple(img[225, 320]) == (0, 0, 255)  # z: blue, up in the image


def test_label_and_full_overlay(cube: trimesh.Trimesh) -> None:
    assert ov.format_label("006_mustard_bottle", "tracking", 0.873) == "006_mustard_bottle | tracking | 0.87"
    assert ov.format_label("a", None, float("nan")) == "a"
    frame = np.full((H, W, 3), 128, np.uint8)
    out = ov.draw_pose_overlay(frame, cube.vertices, np.eye(3), T, K, faces=cube.faces, label="cube | ok")
    assert np.all(frame == 128)  # input untouched
    assert np.any(out[5:30, 5:100] != 128)  # label box
    assert np.any(out[240 - 30 : 240 + 30, 320 - 30 : 320 + 30] != 128)  # contour / axes


def test_bad_inputs(cube: trimesh.Trimesh) -> None:
    with pytest.raises(ov.OverlayInputError, match="uint8"):
        ov.draw_axes(np.zeros((H, W, 3), np.float32), np.eye(3), T, K)
    with pytest.raises(ov.OverlayInputError, match="faces index"):
        ov.silhouette_mask(cube.vertices, cube.faces + 100, np.eye(3), T, K, (W, H))
    with pytest.raises(ov.OverlayInputError, match="NaN"):
        ov.draw_contour(np.zeros((H, W, 3), np.uint8), cube.vertices, np.eye(3), T * np.nan, K)
    # Behind the camera: nothing drawn, no error.
    img = np.zeros((H, W, 3), np.uint8)
    ov.draw_pose_overlay(img, cube.vertices, np.eye(3), -T, K, faces=cube.faces)
    assert ov.silhouette_mask(cube.vertices, cube.faces, np.eye(3), -T, K, (W, H)).sum() == 0


def _read_video(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def _write_red_frames(path: Path, n: int) -> ov.OverlayVideoWriter:
    with ov.OverlayVideoWriter(path, fps=15, size=(96, 64)) as writer:
        for _ in range(n):
            frame = np.zeros((64, 96, 3), np.uint8)
            frame[..., 0] = 220  # red in RGB
            writer.write(frame)
    return writer


def test_video_writer_mp4(tmp_path: Path) -> None:
    writer = _write_red_frames(tmp_path / "v" / "overlay.mp4", 7)
    assert writer.path.suffix == ".mp4" and writer.frames_written == 7
    assert writer.path.stat().st_size > 0
    frames = _read_video(writer.path)
    assert len(frames) == 7 and frames[0].shape == (64, 96, 3)
    assert frames[3][..., 2].mean() > 180 and frames[3][..., 0].mean() < 40  # BGR readback: red stays red
    with pytest.raises(ov.OverlayInputError, match="96x64"):
        with ov.OverlayVideoWriter(tmp_path / "w.mp4", fps=15, size=(96, 64)) as w:
            w.write(np.zeros((10, 10, 3), np.uint8))


def test_video_writer_falls_back_to_mjpg(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(ov._CODEC_WORKS, "mp4v", False)  # as on an OpenCV build without a usable mp4v
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        writer = _write_red_frames(tmp_path / "overlay.mp4", 4)
    assert any("Motion-JPEG" in str(w.message) for w in caught)
    assert writer.path == tmp_path / "overlay.avi" and writer.fourcc == "MJPG"
    assert len(_read_video(writer.path)) == 4
