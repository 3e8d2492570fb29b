"""The dynamic batching policy and the frame store (pure logic)."""

from __future__ import annotations

import numpy as np

from rbpose.gpu_worker.batcher import Batcher, BatchPolicy, Pending
from rbpose.gpu_worker.frames import FrameStore, StoredFrame
from rbpose.proto import ScoreRequest

K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])


def _req(rid: int, n: int, frame_id: int = 1, camera: str = "c0") -> ScoreRequest:
    return ScoreRequest(rid, f"t{rid}", "obj", camera, frame_id, np.ones((n, 3), np.float32))


def _frame(fid: int, camera: str = "c0") -> StoredFrame:
    return StoredFrame(camera, fid, fid, K, np.zeros((48, 64, 3), np.uint8), 0.0)


def test_frame_store_keeps_last_frames_and_counts_duplicates():
    fs = FrameStore(keep=3)
    for i in range(1, 6):
        assert fs.put(_frame(i))
    assert fs.oldest_id("c0") == 3 and fs.newest_id("c0") == 5
    assert not fs.put(_frame(5)) and fs.duplicates == 1
    assert not fs.put(_frame(2)) and fs.out_of_order == 1
    assert fs.get("c0", 4) is not None and fs.get("c0", 1) is None


def test_batch_released_by_size_or_age():
    fs = FrameStore()
    fs.put(_frame(1))
    b = Batcher(fs, BatchPolicy(max_batch_rois=250, max_wait_ms=5.0))
    # Two tracks that send every frame.
    b.add(Pending(_req(1, 100), 0.0, print))
    b.add(Pending(_req(2, 100), 0.0, print))
    assert len(b.take_batch(0.001)) == 2  # every recently seen track is in: no reason to wait
    # Next frame: only track 1 so far; track 2 may still join, so the batch waits ...
    b.add(Pending(_req(1, 100), 0.1, print))
    assert b.take_batch(0.101) == []
    # ... until the oldest request waited max_wait_ms.
    assert [p.request.track for p in b.take_batch(0.106)] == ["t1"]
    # Size: 3 x 100 with a 250 cap releases two at once, the third on its own.
    for i in (1, 2, 3):
        b.add(Pending(_req(i, 100), 0.2, print))
    batch = b.take_batch(0.2)
    assert [p.request.request_id for p in batch] == [1, 2]  # full at 200 (+100 would exceed 250)
    assert b.take_batch(0.2, force=True)[0].request.request_id == 3


def test_requests_wait_for_their_frame_then_expire():
    fs = FrameStore()
    fs.put(_frame(1))
    b = Batcher(fs, BatchPolicy(frame_wait_ms=50))
    b.add(Pending(_req(1, 10, frame_id=2), 0.0, print))
    assert b.take_batch(1.0, force=True) == []
    fs.put(_frame(2))
    b.on_frame()
    assert len(b.take_batch(0.0, force=True)) == 1
    b.add(Pending(_req(2, 10, frame_id=3), 0.0, print))
    expired = b.expired(0.1)
    assert len(expired) == 1 and "did not arrive" in expired[0][1]


def test_evicted_and_unknown_camera_refused():
    fs = FrameStore(keep=2)
    for i in range(1, 5):
        fs.put(_frame(i))
    b = Batcher(fs, BatchPolicy(frame_wait_ms=10))
    assert "gone" in b.add(Pending(_req(1, 10, frame_id=1), 0.0, print))
    b.add(Pending(_req(2, 10, camera="nope"), 0.0, print))
    (p, reason), = b.expired(1.0)
    assert "unknown camera" in reason
