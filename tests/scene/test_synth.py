"""Synthetic scenes and the BOP writer/reader: ground truth must agree with the rendered pixels."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from rbpose.common.geometry import project_points, rotation_angle_deg
from rbpose.scene.assets import ensure_assets
from rbpose.scene.bop import BopDataset, BopFormatError
from rbpose.scene.synth import SynthConfig, SyntheticScene, write_synthetic_dataset

OBJECTS = ["006_mustard_bottle", "005_tomato_soup_can"]
CFG = SynthConfig(width=320, height=240, occlusion_start=6, occlusion_frames=3, occlusion_transition=3,
                  passing_planes=1, distractors=1, margin_px=30)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    ensure_assets()
    out = tmp_path_factory.mktemp("synth") / "ds"
    write_synthetic_dataset(out, OBJECTS, n_frames=14, n_scenes=2, seed=5, config=CFG, progress=False)
    return out


def test_round_trip_gives_identical_poses_and_cameras(dataset):
    ds = BopDataset(dataset)
    assert ds.scene_ids == [0, 1] and set(ds.models_info) == {4, 5}
    assert ds.names[5] == "006_mustard_bottle"
    assert ds.models_info[4]["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]
    for k, scene in enumerate(ds.scenes()):
        ref = SyntheticScene(OBJECTS, 14, seed=5 * 1000 + k, config=CFG)
        assert len(scene) == 14
        for im_id in (0, 7, 13):
            frame = scene.frame(im_id)
            assert frame.rgb.shape == (240, 320, 3) and frame.depth.dtype == np.float32
            assert np.allclose(frame.K, ref.K)
            for gt, T in zip(frame.gt, ref.poses(im_id), strict=True):
                assert np.abs(gt.T_cam_obj - T).max() < 1e-9
        ref.close()


def test_model_points_land_in_the_visible_masks(dataset):
    ds = BopDataset(dataset)
    scene = ds.scene(0)
    checked = 0
    for frame in scene:
        for k, gt in enumerate(frame.gt):
            if gt.visib_fract < 1.0:
                continue
            pts = ds.model_points(gt.obj_id)
            cam = pts @ gt.T_cam_obj[:3, :3].T + gt.T_cam_obj[:3, 3]
            uv = np.round(project_points(cam, frame.K)).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)
            uv, cam = uv[inside], cam[inside]
            # the visible points: those at the depth the (noisy) sensor measured
            visible = np.abs(frame.depth[uv[:, 1], uv[:, 0]] - cam[:, 2]) < 0.01
            mask = scene.mask_visib(frame.im_id, k)
            assert visible.sum() > 100
            assert mask[uv[visible, 1], uv[visible, 0]].mean() > 0.99
            checked += 1
    assert checked >= 10


def test_visible_fractions_are_consistent_with_masks_and_occlusion(dataset):
    scene = BopDataset(dataset).scene(1)
    fracs = []
    for frame in scene:
        for k, gt in enumerate(frame.gt):
            info = gt.info
            assert 0.0 <= info["visib_fract"] <= 1.0
            assert info["px_count_visib"] <= info["px_count_all"]
            assert np.isclose(info["visib_fract"], info["px_count_visib"] / max(info["px_count_all"], 1))
            assert scene.mask_visib(frame.im_id, k).sum() == info["px_count_visib"]
        fracs.append([gt.visib_fract for gt in frame.gt])
    fracs = np.array(fracs)
    assert np.all(fracs[6:9] == 0.0)  # the full-occlusion period
    assert np.all(fracs[0] > 0.3) and np.all(fracs[-1] > 0.3)


def test_reader_is_tolerant_of_optional_files_and_clear_about_missing_ones(dataset, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    scene_dir = copy / "test" / "000000"
    (scene_dir / "scene_gt_info.json").unlink()
    shutil.rmtree(scene_dir / "depth")
    shutil.rmtree(scene_dir / "mask_visib")
    (copy / "rbpose_objects.json").unlink()
    scene = BopDataset(copy).scene(0)
    f = scene.frame(3)
    assert f.depth is None and f.gt[0].info is None and f.gt[0].name == "006_mustard_bottle"  # registry ids
    assert scene.mask_visib(3, 0) is None
    (scene_dir / "scene_gt.json").unlink()
    assert BopDataset(scene_dir).scene(0).frame(2).gt == []  # a scene folder works as a dataset too
    (scene_dir / "scene_camera.json").unlink()
    with pytest.raises(BopFormatError, match="scene_camera.json"):
        BopDataset(copy).scene(0)
    with pytest.raises(BopFormatError):
        BopDataset(tmp_path / "nothing_here")


def test_trajectories_are_smooth_in_view_and_at_the_configured_speed():
    cfg = SynthConfig(width=320, height=240, translation_speed=0.15, rotation_speed_deg=45.0, fps=30.0,
                      margin_px=30, z_range=(0.5, 1.0))
    scene = SyntheticScene(OBJECTS, 60, seed=2, config=cfg)
    poses = np.array([scene.poses(i) for i in range(60)])  # (F, O, 4, 4)
    t = poses[:, :, :3, 3]
    step = np.linalg.norm(np.diff(t, axis=0), axis=-1)
    assert np.allclose(step, 0.15 / 30, rtol=0.05)
    ang = rotation_angle_deg(poses[1:, :, :3, :3], poses[:-1, :, :3, :3])
    assert np.allclose(ang, 45.0 / 30, rtol=0.01)
    uv = project_points(t, scene.K)
    assert np.all((uv >= 30 - 1) & (uv <= np.array([320, 240]) - 30))
    assert np.all((t[..., 2] >= 0.5 - 1e-9) & (t[..., 2] <= 1.0 + 1e-9))
    # deterministic from the seed, different for another seed
    again = SyntheticScene(OBJECTS, 60, seed=2, config=cfg)
    other = SyntheticScene(OBJECTS, 60, seed=3, config=cfg)
    assert np.array_equal(again.poses(17)[0], scene.poses(17)[0])
    assert not np.allclose(other.poses(17)[0], scene.poses(17)[0])


def test_frames_are_deterministic_and_effects_apply(tmp_path):
    ensure_assets()
    cfg = SynthConfig(width=160, height=120, margin_px=20)
    a = SyntheticScene(OBJECTS[:1], 5, seed=9, config=cfg)
    b = SyntheticScene(OBJECTS[:1], 5, seed=9, config=cfg, renderer=a.renderer)
    fa, fb = a.frame(3), b.frame(3)
    assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth, fb.depth)
    clean = a.with_config(noise_sigma=0.0, jpeg_quality=None, motion_blur=0.0, depth_noise=False).frame(3)
    assert not np.array_equal(clean.rgb, fa.rgb)
    o = clean.objects[0]
    assert o.visib_fract == 1.0 and o.px_count_visib == int((clean.mask == 1).sum()) > 50
    # depth: object surface where the mask is, the constant background plane elsewhere
    bg = clean.depth[clean.mask == 0]
    assert np.allclose(bg, bg[0]) and 1.6 <= bg[0] <= 3.0
    assert np.all(clean.depth[clean.mask == 1] < 1.3)
    assert fa.stamp_ns == round(3 * 1e9 / 30)
    with pytest.raises(IndexError):
        a.frame(5)
    with pytest.raises(ValueError, match="z_range"):
        SynthConfig(z_range=(1.0, 0.5))
    a.close()


def test_scene_gt_json_is_bop_style(dataset):
    gt = json.loads((dataset / "test" / "000000" / "scene_gt.json").read_text())
    e = gt["0"][0]
    assert set(e) == {"cam_R_m2c", "cam_t_m2c", "obj_id"} and len(e["cam_R_m2c"]) == 9
    assert 400 < e["cam_t_m2c"][2] < 1300  # millimetres
    cam = json.loads((dataset / "test" / "000000" / "scene_camera.json").read_text())
    assert cam["0"]["depth_scale"] == 0.1 and len(cam["0"]["cam_K"]) == 9
