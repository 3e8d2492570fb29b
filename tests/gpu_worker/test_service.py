"""The GPU worker service over real Zenoh sessions with a real model and real rendered frames."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from busutil import hub_config, peer_config, wait_for_matching, wait_until

from rbpose.client import CameraClient
from rbpose.common.bus import LivelinessWatcher, session
from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix
from rbpose.gpu_worker.batcher import BatchPolicy
from rbpose.gpu_worker.scorer import Scorer
from rbpose.gpu_worker.service import GpuWorker, WorkerOptions
from rbpose.proto import ScoreReply, ScoreRequest, keys

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])


def score(s, req: ScoreRequest, worker: str = "gpu0", timeout: float = 10.0) -> ScoreReply:
    t0 = time.monotonic()
    replies = list(s.get(keys.score(worker), payload=req.encode(), timeout=timeout))
    why = replies[0].err.payload.to_string() if replies and replies[0].err is not None else "nothing"
    assert replies and replies[0].ok is not None, (
        f"no reply from the worker to request {req.request_id} after {time.monotonic() - t0:.1f} s: {why}")
    return ScoreReply.decode(replies[0].ok.payload.to_bytes())


@pytest.fixture(scope="module")
def rendered():
    """A 640x480 frame of the mustard bottle at a known pose over a textured background."""
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh

    info = get_object("006_mustard_bottle")
    T = pose_matrix(axis_angle_to_matrix(np.array([0.3, -0.5, 0.2])), np.array([0.05, -0.03, 0.7]))
    T[:3, 3] -= T[:3, :3] @ info.center_m  # the object's centre at (0.05, -0.03, 0.7)
    r = Renderer(640, 480)
    out = r.render([(RenderMesh.from_object(info, max_texture_px=1024), T)], K)
    r.close()
    rng = np.random.default_rng(0)
    bg = (rng.uniform(40, 200, (480 // 16, 640 // 16, 3))).astype(np.uint8).repeat(16, 0).repeat(16, 1)
    rgb = np.where(out.depth[..., None] > 0, out.rgb, bg)
    return rgb, T, info


@pytest.fixture(scope="module")
def worker(mustard_model, tmp_path_factory):
    from conftest import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    scorer = Scorer.from_model_folders([mustard_model])
    stop = threading.Event()
    with session(hub_config(ep)) as s:
        w = GpuWorker(s, scorer, WorkerOptions("gpu0", keep_frames=3, policy=BatchPolicy(max_wait_ms=20)))
        t = threading.Thread(target=w.run, args=(stop,), daemon=True)
        t.start()
        with session(peer_config(ep)) as c:
            assert wait_until(lambda: LivelinessWatcher(c, "gpu").wait_for(1, 10) == ["gpu0"], 15)
            yield ep, c, w
        stop.set()
        t.join(10)


def _publish(cam: CameraClient, rgb: np.ndarray, w: GpuWorker, n: int = 1) -> int:
    """Publish ``n`` frames; returns the last one's id once the worker ``w`` holds it."""
    wait_for_matching(cam, what="the GPU worker")
    fid = 0
    for _ in range(n):
        fid = cam.publish(rgb, K)
    wait_until(lambda: w.frames.get(cam.camera, fid) is not None, 20, what=f"frame {fid} of {cam.camera} at the worker")
    return fid


def test_true_pose_scores_best(worker, rendered, mustard_model):
    from conftest import REPO

    if mustard_model.parent != REPO / "src" / "rbpose" / "models":
        pytest.skip("needs the shipped (trained) model")
    _, c, w = worker
    rgb, T, info = rendered
    t = T[:3, :3] @ info.center_m + T[:3, 3]
    with CameraClient("camA", session=c) as cam:
        fid = _publish(cam, rgb, w)
        side = 0.3 * 600 * info.diameter_m / t[2]  # ~0.3 of the object's image size
        shifted = t + np.array([side * t[2] / 600, 0, 0])
        cands = np.array([t, t * [1, 1, 1.3], t * [1, 1, 0.75], shifted], np.float32)
        rep = score(c, ScoreRequest(1, "t", info.name, "camA", fid, cands, top_k=4))
    assert rep.ok, rep.error
    best = rep.best
    assert best[0] > best[1] and best[0] > best[2] and best[0] > best[3], best


def test_reply_shapes_and_timings(worker, rendered):
    _, c, w = worker
    rgb, T, info = rendered
    with CameraClient("camB", session=c) as cam:
        fid = _publish(cam, rgb, w)
        tr = np.tile(T[:3, 3], (100, 1)).astype(np.float32)
        rep = score(c, ScoreRequest(2, "t", info.name, "camB", fid, tr, support=np.arange(50, dtype=np.int32), top_k=8))
        assert rep.ok, rep.error
        assert rep.support_sims.shape == (100, 50) and rep.top_idx.shape == (100, 8) and rep.best.shape == (100,)
        assert {"queue", "crop", "encode", "compare"} <= set(rep.timings_ms)
        full = score(c, ScoreRequest(3, "t", info.name, "camB", fid, tr[:5], all_rotations=True, top_k=0))
        assert full.ok and full.support_sims.shape[1] > 1000
        assert np.allclose(full.support_sims.max(axis=1).astype(np.float32), full.best, atol=2e-3)


def test_a_sparse_reply_carries_what_the_filter_can_use_and_is_smaller(worker, rendered):
    """A tracking request with keep_within (the filter's: σ = 0.02, floor 1e-12) gets every similarity within
    that reach of the best, bit for bit as in the dense reply, each particle's 4 best, and -1 elsewhere."""
    from rbpose.filter_worker.likelihood import likelihood_reach

    _, c, w = worker
    rgb, T, info = rendered
    rng = np.random.default_rng(5)
    with CameraClient("camS", session=c) as cam:
        fid = _publish(cam, rgb, w)
        tr = (T[:3, 3] + rng.normal(0, 0.01, (100, 3))).astype(np.float32)
        support = np.arange(0, 4000, 2, dtype=np.int32)
        keep = likelihood_reach(0.02, 1e-12)
        raw = {}
        for rid, within in ((30, 0.0), (31, keep)):
            req = ScoreRequest(rid, "t", info.name, "camS", fid, tr, support=support, top_k=8, keep_within=within)
            replies = list(c.get(keys.score("gpu0"), payload=req.encode(), timeout=10.0))
            assert replies and replies[0].ok is not None
            raw[within] = replies[0].ok.payload.to_bytes()
    dense, sparse = ScoreReply.decode(raw[0.0]), ScoreReply.decode(raw[keep])
    assert dense.ok and sparse.ok and sparse.support_sims.shape == dense.support_sims.shape == (100, 2000)
    s_max = float(dense.best.max())
    within = dense.support_sims >= np.float16((1 - keep) * s_max)
    assert np.array_equal(sparse.support_sims[within], dense.support_sims[within])
    kept = sparse.support_sims > -1
    assert (kept.sum(axis=1) >= 4).all() and (sparse.support_sims[~kept] == -1).all()
    assert kept.mean() < 0.5 and len(raw[keep]) < 0.5 * len(raw[0.0]), (kept.mean(), len(raw[keep]), len(raw[0.0]))


def test_errors_are_replies(worker, rendered):
    ep, c, w = worker
    rgb, T, info = rendered
    tr = np.tile(T[:3, 3], (4, 1)).astype(np.float32)
    with CameraClient("camC", session=c) as cam:
        first = _publish(cam, rgb, w)
        _publish(cam, rgb, w, n=4)  # keep_frames=3: the first frame is evicted
        rep = score(c, ScoreRequest(4, "t", info.name, "camC", first, tr))
        assert not rep.ok and "gone" in rep.error
    rep = score(c, ScoreRequest(5, "t", "no_such_object", "camC", first, tr))
    assert not rep.ok and "unknown object" in rep.error
    rep = score(c, ScoreRequest(6, "t", info.name, "no_camera", 1, tr))
    assert not rep.ok and "unknown camera" in rep.error
    replies = list(c.get(keys.score("gpu0"), payload=b"\x93garbage", timeout=5))
    rep = ScoreReply.decode(replies[0].ok.payload.to_bytes())
    assert not rep.ok and "malformed" in rep.error
    assert w.bad.counts.get("score_request", 0) >= 1


def test_batched_and_unbatched_replies_identical(worker, rendered):
    _, c, w = worker
    rgb, T, info = rendered
    rng = np.random.default_rng(1)
    with CameraClient("camD", session=c) as cam:
        fid = _publish(cam, rgb, w)
        reqs = [ScoreRequest(100 + i, f"t{i}", info.name, "camD", fid,
                             (T[:3, 3] + rng.normal(0, 0.01, (100, 3))).astype(np.float32),
                             support=np.arange(200, dtype=np.int32), top_k=8) for i in range(8)]
        one_by_one = [score(c, r) for r in reqs]
        together: list = [None] * 8

        def go(i):
            together[i] = score(c, reqs[i])

        threads = [threading.Thread(target=go, args=(i,)) for i in range(8)]
        [t.start() for t in threads]
        [t.join() for t in threads]
    assert max(r.batch_rois for r in together) > 100, "the concurrent requests were not batched"
    for a, b in zip(one_by_one, together, strict=True):
        assert a.ok and b.ok
        assert np.array_equal(a.support_sims, b.support_sims)
        assert np.array_equal(a.top_idx, b.top_idx) and np.array_equal(a.best, b.best)


def test_killed_client_does_not_disturb_others(worker, rendered):
    ep, c, w = worker
    rgb, T, info = rendered
    with CameraClient("camE", session=c) as cam:
        fid = _publish(cam, rgb, w)
        code = textwrap.dedent(f"""
            import sys, numpy as np
            sys.path.insert(0, "tests")
            from busutil import peer_config
            from rbpose.common.bus import session
            from rbpose.proto import ScoreRequest, keys
            with session(peer_config({ep!r})) as s:
                req = ScoreRequest(9, "victim", {info.name!r}, "camE", {fid}, np.full((2000, 3), 0.7, np.float32),
                                   all_rotations=True)
                print("sending", flush=True)
                for r in s.get(keys.score("gpu0"), payload=req.encode(), timeout=30):
                    pass
        """)
        taken = w.counters["requests"]
        victim = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        assert victim.stdout.readline().strip() == "sending"
        # killed once the worker has taken its request in (it is batched or being scored: 2000 ROIs x every
        # rotation take a while), so that the reply goes to a client that is gone
        wait_until(lambda: w.counters["requests"] > taken, 20, what="the victim's request at the worker")
        victim.kill()
        victim.wait()
        tr = np.tile(T[:3, 3], (10, 1)).astype(np.float32)
        for i in range(3):
            rep = score(c, ScoreRequest(200 + i, "other", info.name, "camE", fid, tr))
            assert rep.ok, rep.error


def test_status_keeps_coming_while_the_worker_is_saturated(worker, rendered):
    """Operators need WorkerStatus most when the worker is overloaded: requests queued back to back from
    several tracks must not starve the 1 Hz status (it once went silent for the whole overload)."""
    from rbpose.common.bus import FifoSubscriber
    from rbpose.proto import WorkerStatus

    _, c, w = worker
    rgb, T, info = rendered
    statuses = FifoSubscriber(c, keys.worker_status("gpu0"), maxsize=1000)
    stop = threading.Event()
    with CameraClient("camF", session=c) as cam:
        fid = _publish(cam, rgb, w)

        def flood(i: int) -> None:
            tr = np.tile(T[:3, 3], (400, 1)).astype(np.float32)
            k = 0
            while not stop.is_set():
                k += 1
                score(c, ScoreRequest(10_000 * (i + 1) + k, f"flood{i}", info.name, "camF", fid, tr,
                                      support=np.arange(300, dtype=np.int32), top_k=8))

        taken = w.counters["requests"]
        threads = [threading.Thread(target=flood, args=(i,), daemon=True) for i in range(3)]
        [t.start() for t in threads]
        # saturated once each flooding thread has had a request taken in (each sends its next as soon as answered)
        wait_until(lambda: w.counters["requests"] - taken >= 3, 30, what="the three floods at the worker")
        while statuses.get(timeout=0) is not None:
            pass
        t0 = time.monotonic()
        seen = []
        while time.monotonic() - t0 < 4.0:
            item = statuses.get(timeout=0.1)
            if item is not None:
                seen.append(WorkerStatus.decode(item[1]))
        stop.set()
        [t.join(30) for t in threads]
    statuses.close()
    assert len(seen) >= 3, f"{len(seen)} status reports in 4 s of saturation"
    assert max(s.queue_depth for s in seen) >= 1  # it really was saturated


def test_a_request_with_a_pose_to_refine_gets_it_back_refined(worker, rendered):
    """refine_from: the worker refines the pose on the request's frame (region-based, docs/algorithm.md §15)
    and replies with it beside the scores; without it the reply carries none."""
    _, c, w = worker
    rgb, T, info = rendered
    wait_until(lambda: w.refinement.refiner(info.name) is not None, 180,
               what=f"the viewpoint model of {info.name} (loaded from the cache, or built once)")
    T0 = T.copy()
    T0[:3, 3] += [0.008, -0.006, 0.02]
    with CameraClient("camR", session=c) as cam:
        fid = _publish(cam, rgb, w)
        tr = np.tile(T[:3, :3] @ info.center_m + T[:3, 3], (10, 1)).astype(np.float32)
        rep = score(c, ScoreRequest(40, "tr", info.name, "camR", fid, tr, top_k=2, refine_from=T0))
        plain = score(c, ScoreRequest(41, "tr", info.name, "camR", fid, tr, top_k=2))
    assert rep.ok and rep.refined is not None and "refine" in rep.timings_ms
    before = np.linalg.norm(T0[:3, 3] - T[:3, 3])
    after = np.linalg.norm(rep.refined[:3, 3] - T[:3, 3])
    assert after < 0.3 * before, (before, after)
    assert 0.5 < rep.refined_contour <= 1.0 and rep.refine_available
    assert plain.ok and plain.refined is None and not plain.refine_available


def test_a_frame_with_depth_gets_depth_scores_and_one_without_none(worker, rendered):
    """The depth measurement (docs/algorithm.md §18) beside the colour scores: for a frame with depth every
    particle gets a depth score, the true translation above ones 2 cm deeper and 2 cm nearer; the same frame
    without depth gets a reply without any."""
    from rbpose.scene.renderer import Renderer, RenderMesh

    _, c, w = worker
    rgb, T, info = rendered
    r = Renderer(640, 480)
    depth = r.render([(RenderMesh.from_object(info, max_texture_px=256), T)], K, depth_only=True).depth
    r.close()
    depth = np.where(depth > 0, depth, np.float32(1.8)).astype(np.float32)  # a wall behind
    wait_until(lambda: w.depth.views(info.name) is not None, 120,
               what=f"the depth views of {info.name} (loaded from the cache, or rendered once)")
    t = T[:3, :3] @ info.center_m + T[:3, 3]
    tr = np.array([t, t + [0, 0, 0.02], t - [0, 0, 0.02]], np.float32)
    with CameraClient("camDepth", session=c) as cam:
        wait_for_matching(cam, what="the GPU worker")
        fid = cam.publish(rgb, K, depth=depth)
        wait_until(lambda: w.frames.get("camDepth", fid) is not None, 20, what="the depth frame at the worker")
        fid_plain = _publish(cam, rgb, w)
        rep = score(c, ScoreRequest(50, "td", info.name, "camDepth", fid, tr, top_k=2))
        plain = score(c, ScoreRequest(51, "td", info.name, "camDepth", fid_plain, tr, top_k=2))
        # Search candidates 15-30 cm off in depth, moved onto the observed surface (docs/algorithm.md §18.5).
        far = np.array([t * 1.3, t * 0.8], np.float32)
        moved = score(c, ScoreRequest(52, "td", info.name, "camDepth", fid, far, top_k=2, on_surface=True))
        unmoved = score(c, ScoreRequest(53, "td", info.name, "camDepth", fid_plain, far, top_k=2, on_surface=True))
    assert moved.ok and moved.translations is not None
    assert np.abs(moved.translations[:, 2] - t[2]).max() < 0.03, (moved.translations, t)
    assert np.allclose(np.cross(moved.translations, far), 0, atol=1e-4)  # along each one's camera ray
    assert (moved.depth_scores > 0.5).all()
    assert unmoved.ok and unmoved.translations is None  # no depth: scored where asked
    assert rep.ok and rep.depth_scores is not None and rep.depth_scores.shape == (3,) and "depth" in rep.timings_ms
    assert rep.translations is None
    assert rep.depth_scores[0] > rep.depth_scores[1] + 0.2 and rep.depth_scores[0] > rep.depth_scores[2] + 0.2
    assert plain.ok and plain.depth_scores is None and "depth" not in plain.timings_ms
    assert np.array_equal(plain.best, rep.best)  # colour scores do not depend on the depth


def test_a_frame_with_broken_depth_is_counted_and_tracked_on_its_colour(worker, rendered):
    """Depth with NaN or negative readings (a raw publisher, not the client, which sends 0 for NaN) is refused
    as ``frame_depth``, counted and logged; the frame itself is kept without depth, so the colour track goes
    on: its request is scored, with no depth scores."""
    from rbpose.proto import Frame

    _, c, w = worker
    rgb, T, info = rendered
    before = w.bad.counts.get("frame_depth", 0)
    t = T[:3, :3] @ info.center_m + T[:3, 3]
    pub = c.declare_publisher(keys.frame("camBad"))
    ids = []
    for fid, bad in ((900, np.nan), (901, -1.0)):
        depth = np.full(rgb.shape[:2], 0.8, np.float32)
        depth[10:20, 10:20] = bad
        pub.put(Frame.from_rgb("camBad", fid, 1, K, rgb, depth=depth).encode())
        ids.append(fid)
    wait_until(lambda: all(w.frames.get("camBad", f) is not None for f in ids), 20,
               what="the frames with broken depth at the worker, without their depth")
    assert w.bad.counts.get("frame_depth", 0) - before == 2
    assert all(w.frames.get("camBad", f).depth is None for f in ids)
    rep = score(c, ScoreRequest(60, "tb", info.name, "camBad", 901, np.array([t], np.float32), top_k=2))
    assert rep.ok and rep.depth_scores is None
    pub.undeclare()
