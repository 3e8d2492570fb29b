"""The synthetic scene options for harder scenes (occluder passes, a pose jump while hidden, photometric changes,
orbits) do what they say, and leave a default scene exactly as it was before they existed."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rbpose.common.geometry import rotation_angle_deg
from rbpose.scene.assets import ensure_assets
from rbpose.scene.synth import SynthConfig, SyntheticScene, write_synthetic_dataset

# Hashes computed with the generator as it was before these options (scene/synth.py of commit 40d9497), by the
# same code as _scene_hashes below. The pixels depend on the OpenGL implementation, so they are compared only on
# the one the hashes were taken with. The poses are compared as numbers (fixtures/synth_default_poses.npz, to
# 1e-9): their last bits depend on the CPU's vector instructions (the default scene's pose hash was 0b7104cc…
# on the AMD EPYC AVX2 machine and is 15f00c67… on the Intel Xeon AVX-512 one, with the same pixel hashes).
HASHES_GL = "llvmpipe (LLVM 15.0.6, 256 bits)"
DEFAULT_HASHES = {"frame0": "5117ad96b24ed313", "frame17": "baaa9f9af10f3b24"}
BUSY_HASHES = {"frame0": "c54f96163b286f0e", "frame5": "a0929e3ca8060498",
               "frame7": "c1836394c9f2262c", "frame11": "685cb0acef9f559d"}
POSES = Path(__file__).parent / "fixtures" / "synth_default_poses.npz"
POSE_TOLERANCE = 1e-9  # m and rotation-matrix entries
BUSY = SynthConfig(width=320, height=240, occlusion_start=6, occlusion_frames=3, occlusion_transition=3,
                   passing_planes=1, distractors=1, margin_px=30)
K_HALF_YCBV = np.array([[533.389, 0.0, 156.49], [0.0, 533.744, 120.66], [0.0, 0.0, 1.0]])  # YCB-V at 320x240


def _digest(*arrays: np.ndarray) -> str:
    m = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        m.update(str(a.dtype).encode())
        m.update(str(a.shape).encode())
        m.update(a.tobytes())
    return m.hexdigest()[:16]


def _scene_hashes(objects: list[str], n: int, seed: int, cfg: SynthConfig, frames: list[int]) -> tuple[dict, str]:
    scene = SyntheticScene(objects, n, seed=seed, config=cfg)
    out = {"poses": np.array([scene.poses(i) for i in range(n)])}
    for i in frames:
        f = scene.frame(i)
        out[f"frame{i}"] = _digest(f.rgb, f.depth, f.mask, *[o.mask_visib for o in f.objects], np.array(
            [[o.visib_fract, *o.bbox_obj, *o.bbox_visib, o.px_count_all, o.px_count_visib, o.px_count_valid]
             for o in f.objects]))
    gl = _gl_name(scene.renderer)
    scene.close()
    return out, gl


def _gl_name(renderer) -> str:
    from OpenGL.GL import GL_RENDERER, glGetString

    renderer._offscreen._platform.make_current()
    name = glGetString(GL_RENDERER)
    return name.decode() if isinstance(name, bytes) else str(name)


def test_default_scenes_are_unchanged_pixel_for_pixel() -> None:
    ensure_assets()
    default, gl = _scene_hashes(["006_mustard_bottle"], 30, 0, SynthConfig(), [0, 17])
    busy, _ = _scene_hashes(["006_mustard_bottle", "005_tomato_soup_can"], 14, 5005, BUSY, [0, 5, 7, 11])
    expected = np.load(POSES)
    np.testing.assert_allclose(default.pop("poses"), expected["default"], rtol=0, atol=POSE_TOLERANCE)
    np.testing.assert_allclose(busy.pop("poses"), expected["busy"], rtol=0, atol=POSE_TOLERANCE)
    if gl != HASHES_GL:
        pytest.skip(f"pixel hashes were taken with {HASHES_GL}, this machine renders with {gl}")
    assert default == DEFAULT_HASHES
    assert busy == BUSY_HASHES


def test_occluder_passes_hide_part_of_the_target_three_times() -> None:
    ensure_assets()
    cfg = SynthConfig(width=320, height=240, z_range=(1.1, 1.4), translation_speed=0.04, rotation_speed_deg=15.0,
                      margin_px=110, occluder_passes=3, occluder_hide=(0.35, 0.7), noise_sigma=0.0, jpeg_quality=None)
    n = 60
    scene = SyntheticScene(["003_cracker_box", "006_mustard_bottle"], n, seed=21, config=cfg, K=K_HALF_YCBV)
    assert [p["frame"] for p in scene.passes] == [10, 30, 50]
    poses = np.array([scene.poses(i) for i in range(n)])
    assert np.all(poses[:, 1, 2, 3] < poses[:, 0, 2, 3] - 0.15)  # the occluder is always nearer
    for p in scene.passes:
        assert 0.2 <= p["planned_hidden"] <= 0.7 + 1e-3
        vis = [scene.frame(i).objects[0].visib_fract for i in range(p["frame"] - 4, p["frame"] + 5, 2)]
        assert 0.15 < min(vis) < 0.75, (p, vis)  # partly, never fully hidden
    for i in (0, 20, 40):  # between the passes the two are apart
        f = scene.frame(i)
        assert f.objects[0].visib_fract > 0.9, (i, f.objects[0].visib_fract)
    for i in range(n):  # the occluder (tracked too) stays inside the image
        x, y, w, h = scene._projected_bbox(scene._mesh(scene.infos[1]), scene.poses(i)[1])
        assert x >= 0 and y >= 0 and x + w <= 320 and y + h <= 240, (i, (x, y, w, h))
    scene.close()
    with pytest.raises(ValueError, match="two annotated objects"):
        SyntheticScene(["003_cracker_box"], 10, seed=1, config=cfg)


def test_pose_jumps_while_fully_hidden() -> None:
    ensure_assets()
    base = SynthConfig(width=320, height=240, z_range=(0.7, 1.1), margin_px=60, occlusion_start=10,
                       occlusion_frames=8, occlusion_transition=3)
    cfg = replace(base, occlusion_jump_m=0.15, occlusion_jump_deg=50.0)
    objects = ["010_potted_meat_can"]
    plain = SyntheticScene(objects, 30, seed=4, config=base, K=K_HALF_YCBV)
    scene = SyntheticScene(objects, 30, seed=4, config=cfg, K=K_HALF_YCBV)
    assert scene.jump is not None and scene.jump["frame"] == 14 and scene.jump["in_view"]
    c = np.asarray(scene.infos[0].center_m)
    for i in range(30):
        A, B = scene.poses(i)[0], plain.poses(i)[0]
        shift = np.linalg.norm((A[:3, :3] @ c + A[:3, 3]) - (B[:3, :3] @ c + B[:3, 3]))
        angle = rotation_angle_deg(A[:3, :3], B[:3, :3])
        if i < 14:
            assert np.array_equal(A, B)
        else:  # the reference point moved by 15 cm, the rotation by 50 degrees, and they stay so
            assert shift == pytest.approx(0.15, abs=1e-9) and angle == pytest.approx(50.0, abs=1e-6)
    for i in range(11, 18):  # hidden around the jump (the occluding plane covers both positions)
        assert scene.frame(i).objects[0].visib_fract < 0.05, i
    assert scene.frame(29).objects[0].visib_fract > 0.9
    with pytest.raises(ValueError, match="full-occlusion"):
        SynthConfig(occlusion_jump_m=0.1)
    scene.close()
    plain.close()


def test_gain_and_light_colour_scale_the_image() -> None:
    ensure_assets()
    base = SynthConfig(width=160, height=120, margin_px=20, noise_sigma=0.0, jpeg_quality=None, motion_blur=0.0)
    cfg = replace(base, gain_range=(0.3, 2.0), gain_period_s=4.0, light_tint=0.35)
    plain = SyntheticScene(["005_tomato_soup_can"], 240, seed=8, config=base)
    scene = SyntheticScene(["005_tomato_soup_can"], 240, seed=8, config=cfg, renderer=plain.renderer)
    gains = np.array([scene.photometric_gains(i) for i in range(240)])
    mean = gains.mean(axis=1)
    assert mean.min() == pytest.approx(0.3, rel=0.02) and mean.max() == pytest.approx(2.0, rel=0.02)
    assert np.ptp(gains / mean[:, None], axis=0).min() > 0.3  # every channel's share changes: coloured light
    assert np.all(plain.photometric_gains(5) == 1.0)
    for i in (0, 50):
        a, b = plain.frame(i).rgb.astype(np.float64), scene.frame(i).rgb.astype(np.float64)
        expected = np.clip(a * gains[i], 0, 255)
        assert np.abs(b - expected).max() <= 0.5 * gains[i].max() + 1.0
    scene.close()
    plain.close()


def test_orbiting_objects_share_one_circle_and_occlude_each_other() -> None:
    ensure_assets()
    cfg = SynthConfig(width=320, height=240, z_range=(0.8, 1.0), orbit_radius_m=0.15, orbit_period_s=2.0,
                      noise_sigma=0.0, jpeg_quality=None)
    objects = ["010_potted_meat_can", "006_mustard_bottle", "005_tomato_soup_can"]
    scene = SyntheticScene(objects, 60, seed=6, config=cfg, K=K_HALF_YCBV)
    refs = np.array([[T[:3, :3] @ info.center_m + T[:3, 3] for T, info in zip(scene.poses(i), scene.infos,
                                                                                  strict=True)]
                     for i in range(60)])  # (F, 3, 3)
    centre = refs.mean(axis=1)
    assert np.allclose(centre, centre[0], atol=1e-9)  # one fixed centre
    assert np.allclose(np.linalg.norm(refs - centre[:, None], axis=-1), 0.15)
    assert np.all(refs[0, 0, 2] < refs[0, 1:, 2])  # the target starts in front
    vis = np.array([[o.visib_fract for o in scene.frame(i).objects] for i in range(0, 60, 3)])
    assert vis.min() < 0.8 and np.all(vis.max(axis=0) > 0.95)
    scene.close()


def test_dataset_writer_takes_the_intrinsics(tmp_path) -> None:
    ensure_assets()
    cfg = SynthConfig(width=320, height=240, margin_px=30)
    out = write_synthetic_dataset(tmp_path / "ds", ["006_mustard_bottle"], 2, seed=3, config=cfg, K=K_HALF_YCBV,
                                  progress=False)
    cam = json.loads((out / "test" / "000000" / "scene_camera.json").read_text())
    assert np.allclose(np.array(cam["1"]["cam_K"]).reshape(3, 3), K_HALF_YCBV)
