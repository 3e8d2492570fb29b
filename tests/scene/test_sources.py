"""Frame sources (synthetic, video, image folder, BOP scene) and the scene commands' run() functions."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

from rbpose.scene.assets import ensure_assets
from rbpose.scene.sources import BopSource, ImageFolderSource, SourceFrame, VideoSource, open_source
from rbpose.scene.synth import SynthConfig

CFG = SynthConfig(width=160, height=120, margin_px=20)


@pytest.fixture(scope="module")
def assets():
    return ensure_assets()


def _parse(module, argv):
    p = argparse.ArgumentParser()
    module.add_arguments(p)
    return p.parse_args(argv)


def test_synthetic_source_yields_frames_with_ground_truth(assets):
    with open_source("synth:006_mustard_bottle", n_frames=4, seed=1, config=CFG, start_ns=1000) as src:
        frames = list(src)
    assert len(frames) == 4 and all(isinstance(f, SourceFrame) for f in frames)
    f = frames[2]
    assert f.rgb.shape == (120, 160, 3) and f.depth.shape == (120, 160) and f.K.shape == (3, 3)
    assert f.stamp_ns == 1000 + round(2 * 1e9 / 30)
    assert f.gt[0][0] == "006_mustard_bottle" and f.gt[0][1].shape == (4, 4)


def test_video_and_image_folder_sources(tmp_path):
    # smooth images (distinct flat colours plus a ramp) survive lossy video codecs
    ramp = np.linspace(0, 60, 64, dtype=np.float64)[None, :, None]
    imgs = [np.clip(np.full((48, 64, 3), [40 * i + 20, 200 - 30 * i, 100]) + ramp, 0, 255).astype(np.uint8)
            for i in range(5)]
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, im in enumerate(imgs):
        cv2.imwrite(str(folder / f"{i:04d}.png"), im[..., ::-1])
    frames = list(ImageFolderSource(folder, fps=10.0, start_ns=0))
    assert [f.stamp_ns for f in frames] == [0, 100_000_000, 200_000_000, 300_000_000, 400_000_000]
    assert np.array_equal(frames[3].rgb, imgs[3]) and frames[0].depth is None and frames[0].gt == []
    assert frames[0].K[0, 2] == pytest.approx(31.5)  # guessed K centred on the image
    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (64, 48))
    for im in imgs:
        w.write(np.ascontiguousarray(im[..., ::-1]))
    w.release()
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    with open_source(f"video:{video}", K=K, start_ns=0) as src:
        vframes = list(src)
    assert len(vframes) == 5 and vframes[0].rgb.shape == (48, 64, 3) and np.array_equal(vframes[0].K, K)
    assert np.abs(vframes[1].rgb.astype(int) - imgs[1]).mean() < 6  # MJPG is lossy
    assert vframes[4].stamp_ns > vframes[0].stamp_ns
    with pytest.raises(FileNotFoundError):
        open_source(str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError):
        VideoSource(tmp_path / "missing.mp4")


def test_synth_command_writes_a_dataset_readable_by_the_bop_source(assets, tmp_path, capsys):
    from rbpose.services.jobs import synth

    out = tmp_path / "ds"
    args = _parse(synth, ["--objects", "005_tomato_soup_can", "--frames", "3", "--out", str(out), "--seed", "4",
                          "--width", "128", "--height", "96", "--quiet", "--rgb-ext", "jpg"])
    assert synth.run(args) == 0
    assert str(out) in capsys.readouterr().out
    frames = list(BopSource(out, start_ns=0))
    assert len(frames) == 3 and frames[0].gt[0][0] == "005_tomato_soup_can"
    assert frames[0].depth is not None and 0.4 < frames[0].gt[0][1][2, 3] < 1.3
    assert len(list(open_source(f"bop:{out}:0", start_ns=0))) == 3


def test_object_and_assets_commands(assets, tmp_path, capsys):
    import trimesh

    from rbpose.services.jobs import assets as assets_cmd
    from rbpose.services.jobs import objects

    assert objects.run(_parse(objects, ["list"])) == 0
    assert "006_mustard_bottle" in capsys.readouterr().out
    trimesh.creation.box((10, 10, 10)).export(tmp_path / "cube.ply")
    with pytest.warns(UserWarning, match="flat grey"):
        assert objects.run(_parse(objects, ["import", str(tmp_path / "cube.ply"), "--name", "cube", "--units", "cm",
                                            "--assets", str(tmp_path / "a")])) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["name"] == "cube" and info["extents_m"] == pytest.approx([0.1, 0.1, 0.1])
    assert assets_cmd.run(_parse(assets_cmd, ["fetch", "--quiet"])) == 0


def test_render_bench_prints_json(assets, capsys):
    from rbpose.services.bench import render as bench_render

    assert bench_render.run(_parse(bench_render, ["--seconds", "0.05", "--max-texture-px", "256"])) == 0
    out = json.loads(capsys.readouterr().out)
    cases = {(r["size"], r["msaa"], r["mode"]) for r in out["results"]}
    assert {("128x128", False, "rgb+depth"), ("640x480", True, "rgb+depth")} <= cases
    assert all(r["renders_per_s"] > 0 for r in out["results"])
