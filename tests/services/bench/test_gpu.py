"""``rbpose bench gpu`` reports JSON even when its test frame cannot be rendered: it falls back to a synthetic frame
(scoring latency does not depend on the image) and says why."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from rbpose.services.bench.gpu import _frame, synthetic_frame


def test_bench_gpu_without_rendering_reports_the_synthetic_frame(mustard_model):
    p = subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "bench", "gpu", "--no-render", "--model", str(mustard_model),
         "--device", "cpu", "--sizes", "1,10", "--repeats", "2", "--tracks", "2", "--particles", "10",
         "--rounds", "1", "--support", "50"],
        env=dict(os.environ, PYTHONUNBUFFERED="1"), capture_output=True, text=True, timeout=180,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    assert out["frame"] == "synthetic"
    assert "--no-render" in out["render_error"]
    assert "synthetic" in out["note"]
    assert set(out["latency_vs_particles"]) == {"1", "10"}
    assert all(v["median_ms"] > 0 for v in out["latency_vs_particles"].values())
    assert out["batching"]["tracks"] == 2 and out["batching"]["gain"] > 0
    assert set(out["depth"]) == {"1", "100", "400"} and out["depth"]["100"]["worker_depth_ms"] > 0
    assert out["depth"]["400"]["rgbd"]["median_ms"] > 0 and out["depth"]["400"]["rgb"]["median_ms"] > 0


def test_a_failed_render_falls_back_to_the_synthetic_frame(tmp_path, monkeypatch):
    """A real failure: the rendering child cannot load libEGL (invalid ones are first on its library path, under
    every name PyOpenGL tries: libEGL.so, libEGL.so.9 … libEGL.so.0)."""
    fake = tmp_path / "no-egl"
    fake.mkdir()
    for name in ["libEGL.so"] + [f"libEGL.so.{i}" for i in range(10)]:
        (fake / name).write_bytes(b"not a shared library\n")
    monkeypatch.setenv("LD_LIBRARY_PATH", os.pathsep.join(p for p in (str(fake), os.environ.get("LD_LIBRARY_PATH"))
                                                          if p))
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    rgb, info = _frame("006_mustard_bottle", render=True, timeout_s=120)
    assert info["frame"] == "synthetic"
    assert "RendererUnavailableError" in info["render_error"], info
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert np.array_equal(rgb, synthetic_frame())  # deterministic


def test_synthetic_frame_is_textured_with_the_object_at_its_projection():
    rgb = synthetic_frame().astype(float)
    assert rgb.std() > 20  # texture, not a flat image
    blob = rgb[200:280, 300:340]  # around the projection of the object's place (the image centre)
    assert blob[..., 0].mean() - blob[..., 2].mean() > 50  # the yellow, banded stand-in for the object
    assert blob[..., 0].std() > 30
