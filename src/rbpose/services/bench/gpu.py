"""GPU worker benchmark through Zenoh: scoring latency and throughput end to end (client ``get`` to reply).

Starts a real GPU worker process (the shipped model of ``--object`` by default), publishes one rendered frame,
then measures: latency of single requests vs particle count; throughput; the cross-track batching gain
(``--tracks`` concurrent requests of ``--particles`` each, batched by the worker, vs the same requests sent one
at a time), as a ratio measured in one run; and what depth adds (``depth``: the same requests on the frame with
and without a depth image, alternated). Prints one JSON object.

The frame is rendered in a child process (with a time limit, so that a broken GL driver can neither crash nor hang
the benchmark). Scoring latency does not depend on the image: when rendering fails, or with ``--no-render``, a
synthetic frame (deterministic texture, the object's place at the same pose) is used instead, and the JSON says
so: ``"frame": "synthetic"`` with ``"render_error"`` giving the reason (``"frame": "rendered"`` otherwise).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from rbpose.common.bus import LivelinessWatcher, session
from rbpose.common.config import BusConfig
from rbpose.common.paths import model_folder
from rbpose.proto import ScoreReply, ScoreRequest, WorkerStatus, keys
from rbpose.services.launcher import ProcessGroup, bus_env, free_port


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--object", default="006_mustard_bottle")
    parser.add_argument("--model", help="model folder (default: the shipped model of --object)")
    parser.add_argument("--sizes", default="1,10,50,100,200,400,800", help="particles per request")
    parser.add_argument("--repeats", type=int, default=30, help="requests per size")
    parser.add_argument("--tracks", type=int, default=8)
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=10, help="rounds of the batching comparison")
    parser.add_argument("--device", help="worker device (default: auto)")
    parser.add_argument("--support", type=int, default=300, help="support-set size per request")
    parser.add_argument("--no-render", action="store_true",
                        help="do not render the test frame: use the synthetic one (the scoring cost is the same)")
    parser.add_argument("--render-timeout", type=float, default=120.0, help="seconds allowed for rendering the frame")


K_BENCH = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
T_BENCH = np.array([0.0, 0.0, 0.7])  # the object 0.7 m in front of the camera, on the optical axis


def _render_frame(object_name: str) -> np.ndarray:
    """(480, 640, 3) uint8: the object rendered at ``T_BENCH`` through ``K_BENCH`` (needs EGL and the assets)."""
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh

    T = np.eye(4)
    T[:3, 3] = T_BENCH
    r = Renderer(640, 480)
    try:
        return r.render([(RenderMesh.from_object(get_object(object_name), max_texture_px=1024), T)], K_BENCH).rgb
    finally:
        r.close()


def _render_child(object_name: str, path: str) -> int:
    """Entry of the rendering child process: the frame into ``path`` (.npy), or one JSON line with the error."""
    try:
        np.save(path, _render_frame(object_name))
    except Exception as e:  # noqa: BLE001 - any failure is reported to the parent, which falls back
        print(json.dumps({"error": f"{type(e).__name__}: {e}"}))
        return 1
    return 0


def synthetic_frame(K: np.ndarray = K_BENCH, t: np.ndarray = T_BENCH, size: tuple[int, int] = (480, 640)) -> np.ndarray:
    """A deterministic (H, W, 3) uint8 frame: textured background and an object-sized textured blob at the
    projection of ``t`` (about a 0.2 m × 0.1 m object), standing in for a rendered frame."""
    import cv2

    h, w = size
    rng = np.random.default_rng(0)
    img = cv2.resize(rng.uniform(40, 200, (h // 32 + 1, w // 32 + 1, 3)).astype(np.float32), (w, h),
                     interpolation=cv2.INTER_CUBIC)
    img += rng.normal(0, 10, img.shape).astype(np.float32)
    u, v = K[0, 0] * t[0] / t[2] + K[0, 2], K[1, 1] * t[1] / t[2] + K[1, 2]
    ax = (max(2, int(K[0, 0] * 0.05 / t[2])), max(2, int(K[1, 1] * 0.1 / t[2])))
    blob = np.zeros((h, w), np.uint8)
    cv2.ellipse(blob, (int(round(u)), int(round(v))), ax, 0, 0, 360, 255, -1)
    yy = np.arange(h, dtype=np.float32)[:, None]
    stripes = 0.5 + 0.5 * np.sin(yy / 6.0)  # horizontal bands: a label-like texture
    obj = np.stack([220 * stripes + 30, 190 * stripes + 20, 40 * np.ones_like(stripes)], -1)
    obj = np.broadcast_to(obj, img.shape) + rng.normal(0, 6, img.shape)
    img = np.where(blob[..., None] > 0, obj, img)
    return np.clip(img, 0, 255).astype(np.uint8)


def _frame(object_name: str, render: bool = True, timeout_s: float = 120.0) -> tuple[np.ndarray, dict]:
    """The test frame and how it was made: ``{"frame": "rendered"}`` or ``{"frame": "synthetic", "render_error":
    reason}``. Rendering runs in a child process so that a GL crash or hang cannot end the benchmark."""
    if not render:
        return synthetic_frame(), {"frame": "synthetic", "render_error": "rendering disabled (--no-render)"}
    with tempfile.TemporaryDirectory(prefix="rbpose-bench-gpu-") as d:
        path = Path(d) / "frame.npy"
        code = f"import sys; from {__name__} import _render_child; sys.exit(_render_child(*sys.argv[1:]))"
        try:
            p = subprocess.run([sys.executable, "-c", code, object_name, str(path)], capture_output=True, text=True,
                               timeout=timeout_s)
        except subprocess.TimeoutExpired:
            error = f"rendering took over {timeout_s:g} s (stopped)"
        else:
            if p.returncode == 0 and path.is_file():
                return np.load(path), {"frame": "rendered"}
            error = None
            for line in reversed(p.stdout.splitlines()):
                try:
                    error = json.loads(line)["error"]
                    break
                except (ValueError, KeyError, TypeError):
                    continue
            if error is None:
                tail = p.stderr.strip()[-400:]
                error = f"the rendering process exited with status {p.returncode}" + (f": {tail}" if tail else "")
    return synthetic_frame(), {"frame": "synthetic", "render_error": error}


def _get(s, req: ScoreRequest) -> tuple[float, ScoreReply]:
    t0 = time.perf_counter()
    replies = list(s.get(keys.score("bench-gpu"), payload=req.encode(), timeout=30))
    dt = time.perf_counter() - t0
    if not replies or replies[0].ok is None:
        raise RuntimeError("no reply from the GPU worker")
    return dt, ScoreReply.decode(replies[0].ok.payload.to_bytes())


def _stats(x: list[float]) -> dict:
    a = np.asarray(x) * 1e3
    return {"median_ms": round(float(np.median(a)), 2), "p90_ms": round(float(np.percentile(a, 90)), 2)}


def _latency_vs_particles(s, request, sizes: list[int], repeats: int) -> dict:
    """Median / p90 round trip and the worker's parts per request size (``request(rid, n)`` builds one)."""
    latency = {}
    rid = 1
    for n in sizes:
        times, parts = [], []
        for _ in range(repeats):
            dt, rep = _get(s, request(rid, n))
            rid += 1
            times.append(dt)
            parts.append(rep.timings_ms)
        latency[str(n)] = {**_stats(times), "rois_per_s": round(n / float(np.median(times)), 1),
                           "worker_ms": {k: round(float(np.median([p.get(k, 0) for p in parts])), 2)
                                         for k in ("queue", "crop", "encode", "compare", "depth")}}
    return latency


def _depth_cost(s, request, fid_rgb: int, fid_depth: int, sizes: list[int], repeats: int) -> dict:
    """The same requests on the frame without depth and on a copy with depth, alternated: the round trip and the
    worker's depth time per request size (docs/algorithm.md §18.1). Waits for the object's depth views first."""
    deadline = time.monotonic() + 120
    while _get(s, request(1, 1, fid=fid_depth))[1].depth_scores is None:  # views loaded or rendered once
        if time.monotonic() > deadline:
            return {"error": "no depth scores within 120 s (no depth views for the object?)"}
        time.sleep(0.2)
    out = {}
    for n in sizes:
        rgb_t, rgbd_t, depth_ms = [], [], []
        for r in range(repeats):
            rgb_t.append(_get(s, request(2 * r, n, fid=fid_rgb))[0])
            dt, rep = _get(s, request(2 * r + 1, n, fid=fid_depth))
            rgbd_t.append(dt)
            depth_ms.append(rep.timings_ms.get("depth", 0.0))
        out[str(n)] = {"rgb": _stats(rgb_t), "rgbd": _stats(rgbd_t),
                       "worker_depth_ms": round(float(np.median(depth_ms)), 2)}
    return out


def _batching(s, request, tracks: int, particles: int, rounds: int) -> dict:
    """Cross-track batching: ``tracks`` concurrent requests vs the same requests one at a time."""
    seq, par = [], []
    rid = 1_000_000
    batch_sizes: list[int] = []
    for _ in range(rounds):
        # one at a time: one track name, so the worker never waits for company (pure unbatched cost)
        reqs = [request(rid + i, particles) for i in range(tracks)]
        rid += tracks
        t0 = time.perf_counter()
        for r in reqs:
            _get(s, r)
        seq.append(time.perf_counter() - t0)
        reqs = [request(rid + i, particles, f"t{i}") for i in range(tracks)]
        rid += tracks
        batch_sizes = []

        def go(r: ScoreRequest, batch_sizes: list[int] = batch_sizes) -> None:
            batch_sizes.append(_get(s, r)[1].batch_rois)

        threads = [threading.Thread(target=go, args=(r,)) for r in reqs]
        t0 = time.perf_counter()
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        par.append(time.perf_counter() - t0)
    return {
        "tracks": tracks, "particles": particles,
        "one_at_a_time_ms": round(float(np.median(seq)) * 1e3, 2),
        "concurrent_batched_ms": round(float(np.median(par)) * 1e3, 2),
        "gain": round(float(np.median(seq) / np.median(par)), 2),
        "mean_batch_rois": round(float(np.mean(batch_sizes)), 1),
    }


def run(args: argparse.Namespace) -> int:
    from rbpose.client import CameraClient

    folder = args.model or str(model_folder(args.object))
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = bus_env(ep)
    rgb, frame_info = _frame(args.object, render=not args.no_render, timeout_s=args.render_timeout)
    K, t = K_BENCH, T_BENCH
    rng = np.random.default_rng(0)
    out: dict = {"benchmark": "gpu", "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                 "model": folder, "support": args.support, **frame_info}
    worker_args = ["gpu-worker", "--id", "bench-gpu", "--model", folder, "--max-wait-ms", "2"]
    if args.device:
        worker_args += ["--device", args.device]
    with session(BusConfig(listen=(ep,), connect=())) as s, ProcessGroup(env, echo=False) as group:
        group.start("gpu", worker_args)
        status: list[WorkerStatus] = []
        s.declare_subscriber(keys.worker_status("bench-gpu"),
                             lambda smp: status.append(WorkerStatus.decode(smp.payload.to_bytes())))
        if not LivelinessWatcher(s, "gpu").wait_for(1, 120):
            raise RuntimeError("the GPU worker did not start")
        with CameraClient("bench", session=s) as cam:
            cam.wait_for_subscribers(10)
            fid = cam.publish(rgb, K)
            # the same image with depth: a plane 0.7 m away (the cost does not depend on the values)
            fid_depth = cam.publish(rgb, K, depth=np.full(rgb.shape[:2], t[2], np.float32))
            time.sleep(0.3)
            support = np.arange(args.support, dtype=np.int32)

            def request(rid: int, n: int, track: str = "bench", fid: int = fid) -> ScoreRequest:
                tr = (t + rng.normal(0, 0.01, (n, 3))).astype(np.float32)
                return ScoreRequest(rid, track, args.object, "bench", fid, tr, support=support, top_k=8)

            for _ in range(5):  # warm up
                _get(s, request(0, 100))
            out["latency_vs_particles"] = _latency_vs_particles(s, request, [int(v) for v in args.sizes.split(",")],
                                                                args.repeats)
            out["batching"] = _batching(s, request, args.tracks, args.particles, args.rounds)
            out["depth"] = _depth_cost(s, request, fid, fid_depth, [1, 100, 400], args.repeats)
            time.sleep(1.2)
        if status:
            st = status[-1]
            out["worker"] = {"device": st.device, "dtype": st.dtype, "rois_per_s_last_5s": round(st.rois_per_s, 1)}
    out["note"] = ("latency = client get -> reply through Zenoh on loopback (shared memory on), "
                   f"one {out['frame']} frame 640x480")
    print(json.dumps(out, indent=2))
    return 0
