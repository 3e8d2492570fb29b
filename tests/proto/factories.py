"""Valid example messages of every kind, used by the protocol tests."""

from __future__ import annotations

import numpy as np

from rbpose.proto import (
    Frame,
    FrameInfo,
    GroundTruth,
    ObjectPose,
    PoseEstimate,
    ScoreReply,
    ScoreRequest,
    TrackCommand,
    TrackList,
    WorkerStatus,
)

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def frame(w: int = 64, h: int = 48) -> Frame:
    rgb = (np.arange(w * h * 3) % 251).astype(np.uint8).reshape(h, w, 3)
    f = Frame.from_rgb("cam0", 7, 123456789, K, rgb)
    f.publish_ns = 5
    return f


def examples() -> dict[str, object]:
    rng = np.random.default_rng(0)
    q = np.array([0.5, 0.5, 0.5, 0.5])
    return {
        "frame": frame(),
        "frame_depth": Frame.from_rgb(
            "cam0", 8, 1, K, np.zeros((4, 5, 3), np.uint8), depth=np.ones((4, 5), np.float32)
        ),
        "frame_jpeg": Frame.from_rgb("cam0", 9, 1, K, np.full((16, 16, 3), 90, np.uint8), jpeg_quality=90),
        "frame_info": FrameInfo("cam0", 7, 123, K, 640, 480, 99),
        "ground_truth": GroundTruth(
            "cam0", 7, 123, [ObjectPose("006_mustard_bottle", q, np.array([0.0, 0.1, 0.8]), 0.9)]
        ),
        "score_request": ScoreRequest(
            1,
            "t1",
            "006_mustard_bottle",
            "cam0",
            7,
            rng.uniform(0.1, 1, (100, 3)).astype(np.float32),
            support=np.arange(50, dtype=np.int32),
            top_k=8,
            sent_ns=3,
        ),
        "score_reply": ScoreReply(
            1,
            "t1",
            7,
            ok=True,
            support_sims=rng.uniform(-1, 1, (100, 50)).astype(np.float16),
            top_idx=rng.integers(0, 1000, (100, 8)).astype(np.int32),
            top_sims=rng.uniform(-1, 1, (100, 8)).astype(np.float16),
            best=rng.uniform(0, 1, 100).astype(np.float32),
            timings_ms={"queue": 1.0, "encode": 2.5},
            batch_rois=100,
            worker="w0",
        ),
        "score_reply_err": ScoreReply.failure(2, "t1", 7, "frame 7 of camera cam0 evicted", "w0"),
        "track_command": TrackCommand(
            "start",
            "t1",
            "006_mustard_bottle",
            "cam0",
            bbox=(10.0, 20.0, 100.0, 120.0),
            image_size=(640, 480),
            params={"n_particles": 100.0},
            stamp_ns=1,
            seq=1,
        ),
        "track_command_pose": TrackCommand(
            "start", "t2", "003_cracker_box", "cam0", quaternion_wxyz=q, translation_m=np.array([0.0, 0.0, 0.7])
        ),
        "track_command_stop": TrackCommand("stop", "t1"),
        "pose_estimate": PoseEstimate(
            "t1",
            "006_mustard_bottle",
            "cam0",
            7,
            123,
            q,
            np.array([0.01, -0.02, 0.8]),
            np.eye(6) * 1e-4,
            0.83,
            "ok",
            publish_ns=9,
            latency_ms={"total": 20.0},
            modes=np.array([q, q]),
            filter_id="f0",
        ),
        "worker_status": WorkerStatus(
            "w0",
            "cpu",
            "bfloat16",
            ["006_mustard_bottle"],
            ["cam0"],
            0,
            1000.0,
            100.0,
            200,
            10.0,
            3.0,
            5,
            {"errors": 1.0},
        ),
        "track_list": TrackList("f0", [{"track": "t1", "object": "o", "camera": "c", "status": "ok"}]),
    }
