"""MCAP recordings: ``rbpose watch --record FILE.mcap`` writes every kind it hears with a schema a plain ``mcap``
reader can use; ``rbpose camera --source mcap`` replays a recorded 10 s demo (lockstep) to the same poses.

Real components throughout: the writer and reader on real files, real Zenoh sessions on loopback, the real GPU
and filter workers (tests/client/live_stack.py), the real ``rbpose camera`` and ``rbpose watch`` processes.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import jsonschema
import msgpack
import numpy as np
import pytest
from busutil import wait_until
from live_stack import live_stack, models_env
from mcap.reader import make_reader

from rbpose.common.bus import LivelinessWatcher
from rbpose.proto import (
    Frame,
    GroundTruth,
    ObjectPose,
    PoseEstimate,
    ProtocolError,
    TrackCommand,
    WorkerStatus,
    keys,
)
from rbpose.scene.recording import SCHEMA_PREFIX, McapRecording, McapSource, decode_message
from rbpose.services.tools.record import McapRecorder

OBJECT = "006_mustard_bottle"
K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def _validator(schema: dict):
    """A draft 2020-12 validator that also checks that ``"contentEncoding": "binary"`` fields are raw bytes (msgpack
    bin; plain JSON Schema treats contentEncoding as an annotation only)."""

    def binary(validator, value, instance, schema):
        if value == "binary" and not isinstance(instance, bytes):
            yield jsonschema.ValidationError(f"{instance!r:.40} is not binary (msgpack bin)")

    cls = jsonschema.validators.extend(jsonschema.Draft202012Validator, {"contentEncoding": binary})
    cls.check_schema(schema)
    return cls(schema)


def check_every_channel_decodes(path) -> dict[str, list]:
    """Open ``path`` with the plain ``mcap`` reader; validate every message against its channel's JSON Schema and
    decode it with the project's decoder. Returns the typed messages per topic."""
    out: dict[str, list] = {}
    validators = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        for schema, channel, msg in reader.iter_messages():
            assert schema.encoding == "jsonschema" and schema.name.startswith(SCHEMA_PREFIX), schema.name
            if schema.id not in validators:
                validators[schema.id] = _validator(json.loads(schema.data))
            if channel.message_encoding == "json":
                obj = json.loads(msg.data)
            else:
                assert channel.message_encoding == "msgpack", channel.message_encoding
                obj = msgpack.unpackb(msg.data, raw=False)
            validators[schema.id].validate(obj)
            typed = decode_message(schema.name, channel.message_encoding, msg.data)
            assert typed.KIND == schema.name[len(SCHEMA_PREFIX):]
            out.setdefault(channel.topic, []).append(typed)
    return out


def _messages() -> list[tuple[str, object]]:
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.3, 2.0, (24, 32)).astype(np.float32)
    frames = [Frame.from_rgb("cam0", i, 1_000 + i, K, rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                             depth=depth) for i in range(3)]
    q = np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2])
    pose = PoseEstimate("t0", OBJECT, "cam0", 2, 1_002, q, np.array([0.01, -0.02, 0.6]),
                        np.diag([1e-4, 2e-4, 3e-4, 0.01, 0.02, 0.03]), 0.8125, "ok", publish_ns=5,
                        latency_ms={"total": 12.5, "filter": 0.25}, modes=rng.normal(size=(3, 4)), filter_id="f0")
    return [
        *[(keys.frame("cam0"), f) for f in frames],
        *[(keys.frame_info("cam0"), f.info()) for f in frames],
        (keys.ground_truth("cam0"), GroundTruth("cam0", 1, 1_001, [ObjectPose(OBJECT, q, np.array([0, 0, 0.5]), 0.7)])),
        (keys.pose("t0"), pose),
        (keys.track_command("t0"), TrackCommand("start", "t0", OBJECT, "cam0", quaternion_wxyz=q,
                                                translation_m=np.array([0.0, 0.0, 0.5]), image_size=(32, 24),
                                                params={"n_particles": 50.0}, stamp_ns=7, seq=1)),
        (keys.worker_status("gpu0"), WorkerStatus("gpu0", "cpu", "bf16", [OBJECT], ["cam0"], 1, 10.5, 2.0, 4, 3.0,
                                                   12.0, 9, {"batches": 3.0})),
    ]


def test_recording_round_trips_every_kind_exactly_with_schemas(tmp_path):
    path = tmp_path / "run.mcap"
    sent = _messages()
    with McapRecorder(path) as rec:
        for key, m in sent:
            rec.add(key, m.encode())
        with pytest.raises(ProtocolError):
            rec.add(keys.pose("t0"), b"\x81\xa1k\xa5frame")  # not a pose: refused, never recorded
        with pytest.raises(ValueError, match="not a recordable"):
            rec.add(keys.score("gpu0"), sent[0][1].encode())
    assert dict(rec.counts) == {"frame": 3, "frame_info": 3, "ground_truth": 1, "pose_estimate": 1,
                                "track_command": 1, "worker_status": 1}

    by_topic = check_every_channel_decodes(path)
    assert sorted(by_topic) == ["/cam/cam0/frame", "/cam/cam0/gt", "/cam/cam0/info", "/gpu/gpu0/status",
                                "/track/t0/cmd", "/track/t0/pose"]
    got = [m for ms in by_topic.values() for m in ms]
    for _, m in sent:  # every message comes back bit-exact (its wire bytes are equal)
        assert sum(g.encode() == m.encode() for g in got) == 1, type(m).__name__

    with McapRecording(path) as r:
        assert r.cameras == ["cam0"] and r.message_counts["/cam/cam0/frame"] == 3
    with McapSource(path) as src:
        frames = list(src)
    assert [f.frame_id for f in frames] == [0, 1, 2] and [f.stamp_ns for f in frames] == [1_000, 1_001, 1_002]
    assert np.array_equal(frames[1].rgb, sent[1][1].rgb()) and np.array_equal(frames[1].depth, sent[1][1].depth)
    assert [n for n, _ in frames[1].gt] == [OBJECT] and np.allclose(frames[1].gt[0][1][:3, 3], [0, 0, 0.5])
    assert frames[0].gt == [] and np.array_equal(frames[0].K, K)


def test_recorder_refuses_a_name_without_mcap_suffix(tmp_path):
    with pytest.raises(ValueError, match=r"\.mcap"):
        McapRecorder(tmp_path / "run.bag")


# --------------------------------------------------------------------------------------------- live replay


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "rbpose.services.cli", *args]


def _env(endpoint: str, models) -> dict[str, str]:
    import os

    return dict(os.environ, RBPOSE_ZENOH_CONNECT=endpoint, RBPOSE_ZENOH_LISTEN="tcp/127.0.0.1:0",
                RBPOSE_ZENOH_MULTICAST="0", RBPOSE_MODELS=str(models), PYTHONUNBUFFERED="1")


def _run_camera(args: list[str], env: dict, timeout: float = 120) -> None:
    proc = subprocess.run(_cli("camera", *args), env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]


def _collect(poses, n: int, timeout: float = 10) -> dict[int, PoseEstimate]:
    got: dict[int, PoseEstimate] = {}
    end = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < end:
        p = poses.get(timeout=0.1)
        if p is not None:
            got[p.frame_id] = p
    return got


def _rotation_deg(a: PoseEstimate, b: PoseEstimate) -> float:
    Ra, Rb = a.matrix()[:3, :3], b.matrix()[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1.0, 1.0))))


@pytest.mark.slow
def test_recorded_demo_replays_through_mcap_camera_to_the_same_poses(tmp_path, mustard_model):
    """A 10 s synthetic demo (150 frames at 15 Hz, 320x240, 50 particles: sized for a 2-core test machine; the
    30 Hz, 100-particle demo replays the same way) tracked in lockstep and recorded by ``rbpose watch --record``;
    then, on fresh services (a new filter, seed 0 as before, the same track id), ``rbpose camera --source mcap
    --lockstep`` replays it and the poses must agree within 1 mm / 0.5 degrees frame by frame. No occlusion: a
    lost track's global searches are not held by lockstep (their results land on a frame that depends on timing),
    see the README."""
    import argparse

    from rbpose.client import TrackerClient
    from rbpose.scene.synth import SyntheticScene
    from rbpose.services import camera

    # 320 x 240: the mustard bottle's range σ from its contour is ~0.09 d, at the `ok` rule's bound
    # (ok_max_range_sigma_d, tested in tests/filter_worker): lifted here so that `ok` says the track is followed
    n, fps, size, params = 150, 15, (320, 240), {"n_particles": 50.0, "ok_max_range_sigma_d": 1.0}
    scene_args = ["--objects", OBJECT, "--frames", str(n), "--fps", str(fps), "--seed", "0", "--width",
                  str(size[0]), "--height", str(size[1])]
    parser = argparse.ArgumentParser()
    camera.add_arguments(parser)
    cam_args = parser.parse_args(scene_args)  # the very scene the camera process plays (as rbpose demo does)
    scene = SyntheticScene([OBJECT], n, seed=0, config=camera.synthetic_config_from_args(cam_args))
    T0 = scene.poses(0)[0]
    scene.close()
    path = tmp_path / "demo.mcap"

    with models_env([mustard_model], tmp_path / "models") as models:
        with live_stack([mustard_model]) as stack:
            env = _env(stack.endpoint, models)
            consumers = LivelinessWatcher(stack.session, "consumer")
            # --json: the recorder prints each pose as it records it, so the test knows what it has
            watch = subprocess.Popen(_cli("watch", "--record", str(path), "--quiet", "--json"), env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            recorded_ids: set[int] = set()

            def follow() -> None:
                for line in watch.stdout:
                    m = json.loads(line)
                    if m["track"] == "rec":
                        recorded_ids.add(m["frame_id"])

            threading.Thread(target=follow, daemon=True).start()
            try:
                assert consumers.wait_for(1, 60), "the recorder did not come up"
                with TrackerClient(session=stack.session) as client:
                    client.wait_ready(20)
                    poses = client.poses(track="rec")
                    client.start("rec", OBJECT, "cam0", pose=T0, image_size=size, params=params)
                    assert client.wait_track("rec", timeout=10)
                    _run_camera([*scene_args, "--camera", "cam0", "--lockstep", "5", "--wait-roles", "consumer"], env)
                    live = _collect(poses, n)
                    client.stop("rec")
                    wait_until(lambda: set(live) <= recorded_ids, 30, what="every live pose at the recorder")
                watch.send_signal(signal.SIGTERM)
                assert watch.wait(30) == 0, watch.stderr.read()[-3000:]
            finally:
                if watch.poll() is None:
                    watch.kill()
            scorer = stack.scorer
        assert len(live) == n, f"{len(live)} poses live for {n} frames"

        by_topic = check_every_channel_decodes(path)
        assert {"/cam/cam0/frame", "/cam/cam0/info", "/cam/cam0/gt", "/track/rec/pose", "/track/rec/cmd"} <= set(
            by_topic), sorted(by_topic)
        assert any(t.startswith("/gpu/") and t.endswith("/status") for t in by_topic), sorted(by_topic)
        assert [f.frame_id for f in by_topic["/cam/cam0/frame"]] == list(range(n)), "every frame recorded once"
        recorded = {p.frame_id: p for p in by_topic["/track/rec/pose"]}
        assert sorted(recorded) == list(range(n))
        for fid in (0, n // 2, n - 1):  # the recorder heard what the live client heard
            assert recorded[fid].encode() == live[fid].encode()

        with live_stack(scorer=scorer) as stack:  # fresh hub, GPU worker and filter (seed 0), the same weights
            env = _env(stack.endpoint, models)
            with TrackerClient(session=stack.session) as client:
                client.wait_ready(20)
                poses = client.poses(track="rec")  # the same id: a track's random numbers come from (seed, id)
                client.start("rec", OBJECT, "camR", pose=T0, image_size=size, params=params)
                assert client.wait_track("rec", timeout=10)
                _run_camera(["--source", "mcap", "--path", str(path), "--camera", "camR", "--lockstep", "5",
                             "--fps", "0"], env)
                replay = _collect(poses, n)
    assert sorted(replay) == list(range(n)), "the replay keeps the recorded frame ids"
    dt_mm = max(1e3 * float(np.linalg.norm(replay[i].translation_m - recorded[i].translation_m)) for i in range(n))
    dr_deg = max(_rotation_deg(replay[i], recorded[i]) for i in range(n))
    print(f"replay vs recording over {n} frames: max {dt_mm:.6f} mm, {dr_deg:.6f} deg")
    assert dt_mm <= 1.0 and dr_deg <= 0.5, (dt_mm, dr_deg)
    # A tracked run, not a lost one. Under the relative `ok` rule a right track's frames that score more than
    # 0.025 below its level are `stale`, and so are frames whose region-based refinement the filter rejected
    # (87 % of right frames stay `ok` on the hard-scene benchmark; on this low-resolution, 50-particle run 65-85 %
    # of the poses were `ok` with the relative rule alone, 45 % with both, session 7): a lost track shows `lost`.
    statuses = [p.status for p in replay.values()]
    ok, lost = statuses.count("ok"), statuses.count("lost")
    assert lost == 0 and ok >= 0.25 * n, f"{ok} of {n} replayed poses ok, {lost} lost"
    stamps = [replay[i].stamp_ns - recorded[i].stamp_ns for i in range(n)]
    assert len(set(stamps)) == 1, "replayed stamps are the recorded ones shifted by one constant"


def test_the_schema_check_catches_wrong_messages():
    from rbpose.proto.codec import unpack
    from rbpose.scene.recording import json_schema, wire_to_json

    (_, frame), *_ = _messages()
    pose = _messages()[-3][1]
    pose_json = wire_to_json(unpack(pose.encode(), pose.KIND, pose.MAX_BYTES))
    _validator(json_schema("pose_estimate")).validate(pose_json)
    for broken in ({k: v for k, v in pose_json.items() if k != "covariance"},
                   {**pose_json, "status": "happy"},
                   {**pose_json, "translation_m": {**pose_json["translation_m"], "data": ["x", "y", "z"]}}):
        with pytest.raises(jsonschema.ValidationError):
            _validator(json_schema("pose_estimate")).validate(broken)
    frame_map = msgpack.unpackb(frame.encode(), raw=False)
    _validator(json_schema("frame")).validate(frame_map)
    with pytest.raises(jsonschema.ValidationError, match="binary"):
        _validator(json_schema("frame")).validate({**frame_map, "data": "not bytes"})
