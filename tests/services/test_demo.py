"""The main job: ``rbpose demo`` runs all services as processes, writes a valid summary, and Ctrl-C stops all."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import psutil

KEYS = ("frames", "pose_rate_hz", "latency_ms", "add_auc", "adds_auc", "object", "particles", "device", "profile")


def _env(model_dir) -> dict[str, str]:
    return dict(os.environ, RBPOSE_MODELS=str(model_dir.parent), PYTHONUNBUFFERED="1")


def test_demo_writes_summary(tmp_path, mustard_model):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "demo", "--frames", "45", "--occlusion-start", "0.8",
         "--occlusion-duration", "0.3", "--out", str(out)],
        env=_env(mustard_model), capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    for k in KEYS:
        assert k in summary, k
    assert summary["frames"] == 45 and summary["poses"] > 0
    assert summary["latency_ms"]["p50"] is not None and summary["latency_ms"]["p99"] >= summary["latency_ms"]["p50"]
    assert 0 <= summary["adds_auc"] <= 100 and 0 <= summary["add_auc"] <= summary["adds_auc"] + 1e-9
    assert summary["object"] == "006_mustard_bottle" and summary["particles"] == 100
    for name in ("trajectory.png", "errors.png", "frame_errors.csv"):
        assert (out / name).stat().st_size > 0, name
    video = out / summary["video"]
    assert video.stat().st_size > 10_000


def test_ctrl_c_leaves_no_process_behind(tmp_path, mustard_model):
    proc = subprocess.Popen(
        [sys.executable, "-m", "rbpose.services.cli", "demo", "--frames", "600", "--no-video",
         "--out", str(tmp_path / "run")],
        env=_env(mustard_model), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    children: list[psutil.Process] = []
    end = time.monotonic() + 120
    try:
        for line in proc.stdout:
            if "[camera]" in line or time.monotonic() > end:
                break
        time.sleep(2.0)
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 4, [c.cmdline() for c in children]
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    _, alive = psutil.wait_procs(children, timeout=15)
    assert not alive, [c.cmdline() for c in alive]
    assert proc.returncode in (0, 130), proc.returncode
