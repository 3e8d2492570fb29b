"""``rbpose load``: a short spawned load test gives a valid JSON report; bad arguments give a clear error.

The load test runs the real services as processes (GPU worker on the CPU, one filter worker, one synthetic
camera with two shipped objects) on a private loopback bus.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

from rbpose.common.paths import shipped_model_folders
from rbpose.proto.messages import WorkerStatus
from rbpose.services.tools.load import (
    LoadError,
    PoseRecord,
    object_cycle,
    resolve_object_names,
    summarise_stability,
    summarise_tracks,
    sweep_shapes,
)

FPS, DURATION = 10.0, 4.0


def _rbpose(*args: str, timeout: float) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYOPENGL_PLATFORM="egl", OMP_WAIT_POLICY="PASSIVE")
    return subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "load", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        env=env,
    )


@pytest.mark.skipif(len(shipped_model_folders()) < 1, reason="needs a shipped model folder")
def test_spawned_load_run_reports_every_track(tmp_path: Path) -> None:
    out_file = tmp_path / "load.json"
    proc = _rbpose(
        "--spawn", "--cameras", "1", "--objects", "2", "--duration", str(DURATION), "--warmup", "1",
        "--fps", str(FPS), "--width", "320", "--height", "240", "--frames", "20", "--quiet",
        "--stability-period", str(DURATION / 2), "--json-out", str(out_file),
        timeout=150,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)  # stdout holds the report and nothing else
    assert json.loads(out_file.read_text()) == report
    assert report["deployment"] == "spawned"
    assert report["config"] == "1x2" and report["tracks"] == 2
    assert isinstance(report["held"], bool) and isinstance(report["why_not"], list)
    assert abs(report["duration_s"] - DURATION) < 0.5

    tracks = report["per_track"]
    assert len(tracks) == 2 and len({t["track"] for t in tracks}) == 2
    (camera,) = {t["camera"] for t in tracks}
    assert camera.endswith("-r0-cam0") and all(t["track"].startswith(camera[: -len("cam0")]) for t in tracks)
    # Each track publishes and is scored (measured: a pose from a reply for its own frame), at most at its pose
    # rate; whether its poses are `ok` is how well it tracks, the benchmarks' subject (a track may stay `stale`
    # throughout a 4 s, 320x240 run: the refinement's status rule, seen in a fresh-clone CI run, session 9).
    for t in tracks:
        assert 0 < t["poses"] and 0 < t["measured_rate_hz"] <= t["pose_rate_hz"] <= FPS * 1.2, tracks
        assert 0 <= t["ok_rate_hz"] <= t["pose_rate_hz"]
        lat = t["latency_ms"]
        assert 0 < lat["p50"] <= lat["p99"] <= lat["max"] < 5000
        assert abs(t["frames_published"] - FPS * DURATION) <= 0.25 * FPS * DURATION
        assert 0 <= t["frames_with_pose"] <= t["frames_published"]
        assert t["frames_skipped"] == t["frames_published"] - t["frames_with_pose"]
        assert sum(t["statuses"].values()) == t["poses"]
    (cam,) = report["per_camera"]
    assert abs(cam["frame_rate_hz"] - FPS) < 0.25 * FPS

    (worker,) = report["workers"]
    assert worker["worker"] == "gpu0" and worker["reports"] >= 2
    assert worker["rois_per_s"] > 0 and 0 < worker["mean_batch_rois"] <= worker["max_batch_rois"]

    procs = {p["process"]: p for p in report["processes"]}
    assert {"gpu", "filter0", camera, "load"} <= set(procs)
    for p in procs.values():
        assert p["samples"] >= 2 and 0 <= p["cpu_percent_mean"] <= p["cpu_percent_max"] <= 400
        assert 20 < p["rss_mib_max"] < 8000
    s = report["summary"]
    assert s["measured_rate_hz_min"] == min(t["measured_rate_hz"] for t in tracks)
    assert s["service_cpu_percent"] > 0 and s["service_cpu_ms_per_pose"] > 0
    soak = report["stability"]  # two periods of DURATION / 2
    assert len(soak["periods"]) == 2 and isinstance(soak["stable"], bool)
    assert {"gpu", "filter0"} <= set(soak["rss_growth_percent"]) and all(p["latency_ms"]["p99"] for p in
                                                                         soak["periods"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--cameras", "0"], "--cameras must be >= 1"),
        (["--objects", "0"], "--objects must be >= 1"),
        (["--object-names", "no_such_object"], "unknown object 'no_such_object'"),
        (["--particles-sweep", "50,abc"], "--particles-sweep"),
        (["--spawn", "--connect", "tcp/127.0.0.1:1"], "--spawn"),
    ],
)
def test_bad_arguments_give_a_clear_error(args: list[str], message: str) -> None:
    proc = _rbpose(*args, "--duration", "1", timeout=60)
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout == ""


def test_unreachable_deployment_is_named_in_the_error() -> None:
    from rbpose.services.launcher import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    proc = _rbpose("--connect", endpoint, "--start-timeout", "1", "--duration", "1", timeout=60)
    assert proc.returncode == 2
    assert "no GPU worker and no filter worker reachable" in proc.stderr and endpoint in proc.stderr
    assert "Traceback" not in proc.stderr
    assert json.loads(proc.stdout)["deployment"] == "connected"


def test_objects_cycle_through_the_shipped_models() -> None:
    assert object_cycle(5, ["a", "b"]) == ("a", "b", "a", "b", "a")
    with pytest.raises(LoadError, match="unknown object 'x'"):
        resolve_object_names("a,x", ["a", "b"])
    assert resolve_object_names(None, ["a", "b"]) == ["a", "b"]


def test_sweep_grows_the_track_count() -> None:
    shapes = sweep_shapes(max_tracks=4, max_cameras=4)
    assert shapes[:3] == [(1, 1), (1, 2), (2, 1)]
    counts = [c * o for c, o in shapes]
    assert counts == sorted(counts) and set(shapes) >= {(2, 2), (1, 4), (4, 1)}


def test_a_pose_is_measured_when_its_frame_was_scored_whatever_its_status() -> None:
    # Four poses of one track in a 1 s window: scored and `ok`, scored but `stale` (not confirmed), scored while
    # `lost` (a search), and one only predicted (no reply: no encode time); a fifth lies outside the window.
    nan = float("nan")
    poses = [PoseRecord("a", "cam", 1, 100, 30.0, "ok", 12.0), PoseRecord("a", "cam", 2, 200, 30.0, "stale", 11.0),
             PoseRecord("a", "cam", 3, 300, 30.0, "lost", 10.0), PoseRecord("a", "cam", 4, 400, 30.0, "stale", nan),
             PoseRecord("a", "cam", 5, 2_000_000_000, 30.0, "ok", 12.0)]
    frames = [("cam", k, 100 * k) for k in range(1, 6)]
    (row,), (cam,) = summarise_tracks(poses, frames, {"a": ("obj", "cam")}, (0, 1_000_000_000))
    assert row["poses"] == 4 and row["pose_rate_hz"] == 4.0
    assert row["measured_rate_hz"] == 3.0 and row["ok_rate_hz"] == 1.0
    assert row["statuses"] == {"lost": 1, "ok": 1, "stale": 2}
    assert cam["frames"] == 5 and row["frames_skipped"] == 0  # the late pose of frame 5 still counts


def _soak_records(period_ns: int, n_periods: int, latency, rss, queue):
    """Poses (10 per period per track), GPU status reports and memory samples (1 per s) whose latency, resident
    memory and queue depth per period are given by the callables ``latency(k)``, ``rss(k)``, ``queue(k)``."""
    poses, statuses, samples = [], [], {"gpu": [], "filter0": [], "load": []}
    for k in range(n_periods):
        for i in range(10):
            t = k * period_ns + i * period_ns // 10 + 1
            for track in ("a", "b"):
                poses.append(PoseRecord(track, "cam", k * 10 + i, t, latency(k) + i, "ok", 10.0 + k))
            statuses.append((t, WorkerStatus("gpu0", "cpu", "bfloat16", ["o"], ["cam"], queue(k), 1.0, 1.0, 1, 1.0,
                                             1.0, t)))
            for name in samples:
                samples[name].append((t, 50.0, rss(k)))
    return poses, statuses, samples, (0, n_periods * period_ns)


def test_soak_stability_compares_the_first_and_the_last_period() -> None:
    period = 60_000_000_000
    flat = _soak_records(period, 10, lambda k: 40.0, lambda k: 500.0, lambda k: 1)
    machine = [(k * period // 10 + 1, 60.0, 2.0) for k in range(100)]
    out = summarise_stability(*flat[:3], ["a", "b"], flat[3], 60.0, machine)
    assert out["stable"] and out["why_not"] == [] and len(out["periods"]) == 10
    assert out["rss_growth_percent"] == {"filter0": 0.0, "gpu": 0.0, "load": 0.0}
    assert out["periods"][3]["machine_steal_percent"] == 2.0 and out["periods"][3]["cpu_percent"]["gpu"] == 50.0
    assert out["periods"][0]["pose_rate_hz_per_track"] == round(10 / 60, 2)
    assert out["latency_p99_first_last_ms"] == [49.0, 49.0]  # 40..49 ms, each twice (two tracks)

    leak = _soak_records(period, 10, lambda k: 40.0, lambda k: 500.0 + 8.0 * k, lambda k: 1)
    out = summarise_stability(*leak[:3], ["a", "b"], leak[3], 60.0)
    assert not out["stable"] and out["rss_growth_percent"]["gpu"] == 14.4
    assert any("gpu: resident memory grew 14.4 %" in r for r in out["why_not"])
    assert out["rss_growth_percent"]["load"] == 14.4 and not any(r.startswith("load:") for r in out["why_not"])

    slower = _soak_records(period, 10, lambda k: 40.0 + 10.0 * k, lambda k: 500.0, lambda k: 1 + k)
    out = summarise_stability(*slower[:3], ["a", "b"], slower[3], 60.0)
    assert not out["stable"]
    assert any("latency p99 rose from 49.0 to 139.0 ms (the worker's encode time went from 10.0 to 19.0 ms" in r
               for r in out["why_not"]) and any("queue depth grew" in r for r in out["why_not"])

    short = _soak_records(period, 1, lambda k: 40.0, lambda k: 500.0, lambda k: 1)
    assert summarise_stability(*short[:3], ["a", "b"], short[3], 60.0) is None  # one period: nothing to compare


def test_cameras_are_given_the_scene_the_load_test_expects():
    """One scene description: the camera's own parse of its command line gives the load test's SynthConfig."""
    import argparse

    from rbpose.services import camera
    from rbpose.services.tools.load import LoadConfig
    from rbpose.services.tools.load.config import camera_args, scene_config

    cfg = LoadConfig(cameras=2, objects=("006_mustard_bottle",), fps=20.0, width=320, height=240, frames=7,
                     translation_speed=0.05, rotation_speed_deg=12.0)
    parser = argparse.ArgumentParser()
    camera.add_arguments(parser)
    args = parser.parse_args(camera_args(cfg, "camX", seed=3)[1:])
    assert camera.synthetic_config_from_args(args) == scene_config(cfg)
    assert (args.frames, args.seed, args.objects) == (7, 3, "006_mustard_bottle")
