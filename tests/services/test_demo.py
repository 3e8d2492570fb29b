"""The main job: ``rbpose demo`` runs all services as processes, writes a valid summary, and Ctrl-C stops all."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import psutil
from busutil import wait_until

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
    # frames = frame notices the recording consumer received; notices travel with DROP (latest wins), and on a
    # saturated 2-core machine one in 45 was seen lost: allow two, the recording is still complete enough.
    assert 43 <= summary["frames"] <= 45 and summary["poses"] > 0, summary["frames"]
    assert summary["latency_ms"]["p50"] is not None and summary["latency_ms"]["p99"] >= summary["latency_ms"]["p50"]
    assert 0 <= summary["adds_auc"] <= 100 and 0 <= summary["add_auc"] <= summary["adds_auc"] + 1e-9
    assert summary["object"] == "006_mustard_bottle" and summary["particles"] == 100
    # the compute budget is on by default: every pose says what it scored, and the round trip it aimed at is
    # 0.8 of the camera's period (however many particles this machine could afford)
    scored = summary["particles_scored"]
    assert summary["budget"] == "default" and 25 <= scored["min"] <= scored["p50"] <= scored["max"] <= 100, scored
    assert abs(scored["budget_ms_p50"] - 800.0 / summary["frame_rate_hz"]) < 0.25 * 800.0 / summary["frame_rate_hz"]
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
        # its output is read on (a full pipe would block it) while its services come up
        threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
        wait_until(lambda: len(psutil.Process(proc.pid).children(recursive=True)) >= 4, 60,
                   what="the demo's services (4 processes)")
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


def _clean_env(model_dir) -> dict[str, str]:
    """The test's environment without any RBPOSE_ZENOH_* (the joining command must stand on its flags alone)."""
    env = {k: v for k, v in _env(model_dir).items() if not k.startswith("RBPOSE_ZENOH")}
    return env


def test_demo_prints_its_endpoint_and_watch_joins_it(tmp_path, mustard_model):
    """``rbpose demo --listen tcp/127.0.0.1:PORT`` prints the command to join; that very command (with --json)
    receives the demo's poses while it runs."""
    import re

    from conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = _clean_env(mustard_model)
    demo = subprocess.Popen(
        [sys.executable, "-m", "rbpose.services.cli", "demo", "--listen", endpoint, "--frames", "150",
         "--occlusion-start", "-1", "--no-video", "--out", str(tmp_path / "run")],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    watch = None
    try:
        command = None
        for line in demo.stdout:
            m = re.search(r"join it with: (rbpose watch --connect (\S+))", line)
            if m:
                command, joined = m.group(1), m.group(2)
                break
        assert command is not None, "the demo did not print how to join it"
        assert joined == endpoint
        watch = subprocess.Popen(
            [sys.executable, "-m", "rbpose.services.cli", *command.split()[1:], "--json", "--duration", "120"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )
        first = json.loads(watch.stdout.readline())  # blocks until a pose arrives (or watch ends: "" -> error)
        assert first["track"] == "demo" and first["camera"] == "cam0" and first["object"] == "006_mustard_bottle"
        for _ in demo.stdout:  # let the demo finish (its output must be read, or it blocks)
            pass
        assert demo.wait(120) == 0
    finally:
        for p in (watch, demo):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())  # the demo's own run went on as usual
    assert summary["frames"] > 0 and summary["poses"] > 0, summary


def test_demo_refuses_a_bad_or_taken_listen_endpoint(tmp_path, mustard_model):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        for value, message in ((f"tcp/127.0.0.1:{port}", "cannot listen there"),
                               ("udp/127.0.0.1:7447", "tcp/HOST:PORT"), ("tcp/127.0.0.1:0", "tcp/HOST:PORT")):
            proc = subprocess.run(
                [sys.executable, "-m", "rbpose.services.cli", "demo", "--listen", value, "--out", str(tmp_path)],
                env=_env(mustard_model), capture_output=True, text=True, timeout=60,
            )
            assert proc.returncode == 2 and message in proc.stderr, (value, proc.stderr[-2000:])
