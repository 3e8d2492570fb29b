"""GPU worker benchmark through Zenoh: scoring latency and throughput end to end (client ``get`` to reply).

Starts a real GPU worker process (the shipped model of ``--object`` by default), publishes one rendered frame,
then measures: latency of single requests vs particle count; throughput; and the cross-track batching gain
(``--tracks`` concurrent requests of ``--particles`` each, batched by the worker, vs the same requests sent one
at a time), as a ratio measured in one run. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import threading
import time

import numpy as np

from rbpose.common.bus import LivelinessWatcher, session
from rbpose.common.config import BusConfig
from rbpose.common.paths import model_folder
from rbpose.proto import ScoreReply, ScoreRequest, WorkerStatus, keys

from .launcher import ProcessGroup, bus_env, free_port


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


def _frame(object_name: str):
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh

    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    info = get_object(object_name)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.7]
    r = Renderer(640, 480)
    rgb = r.render([(RenderMesh.from_object(info, max_texture_px=1024), T)], K).rgb
    r.close()
    return rgb, K, T[:3, 3]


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


def run(args: argparse.Namespace) -> int:
    from rbpose.client import CameraClient

    folder = args.model or str(model_folder(args.object))
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = bus_env(ep)
    rgb, K, t = _frame(args.object)
    rng = np.random.default_rng(0)
    out: dict = {"benchmark": "gpu", "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                 "model": folder, "support": args.support}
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
            time.sleep(0.3)
            support = np.arange(args.support, dtype=np.int32)

            def request(rid: int, n: int, track: str = "bench") -> ScoreRequest:
                tr = (t + rng.normal(0, 0.01, (n, 3))).astype(np.float32)
                return ScoreRequest(rid, track, args.object, "bench", fid, tr, support=support, top_k=8)

            for _ in range(5):  # warm up
                _get(s, request(0, 100))
            latency = {}
            rid = 1
            for n in (int(v) for v in args.sizes.split(",")):
                times, parts = [], []
                for _ in range(args.repeats):
                    dt, rep = _get(s, request(rid, n))
                    rid += 1
                    times.append(dt)
                    parts.append(rep.timings_ms)
                latency[str(n)] = {**_stats(times), "rois_per_s": round(n / float(np.median(times)), 1),
                                   "worker_ms": {k: round(float(np.median([p.get(k, 0) for p in parts])), 2)
                                                 for k in ("queue", "crop", "encode", "compare")}}
            out["latency_vs_particles"] = latency
            # Cross-track batching: T concurrent requests vs the same requests one at a time.
            seq, par = [], []
            for _ in range(args.rounds):
                # one at a time: one track name, so the worker never waits for company (pure unbatched cost)
                reqs = [request(rid + i, args.particles) for i in range(args.tracks)]
                rid += args.tracks
                t0 = time.perf_counter()
                for r in reqs:
                    _get(s, r)
                seq.append(time.perf_counter() - t0)
                reqs = [request(rid + i, args.particles, f"t{i}") for i in range(args.tracks)]
                rid += args.tracks
                batch_sizes: list[int] = []

                def go(r: ScoreRequest, batch_sizes: list[int] = batch_sizes) -> None:
                    batch_sizes.append(_get(s, r)[1].batch_rois)

                threads = [threading.Thread(target=go, args=(r,)) for r in reqs]
                t0 = time.perf_counter()
                for th in threads:
                    th.start()
                for th in threads:
                    th.join()
                par.append(time.perf_counter() - t0)
            out["batching"] = {
                "tracks": args.tracks, "particles": args.particles,
                "one_at_a_time_ms": round(float(np.median(seq)) * 1e3, 2),
                "concurrent_batched_ms": round(float(np.median(par)) * 1e3, 2),
                "gain": round(float(np.median(seq) / np.median(par)), 2),
                "mean_batch_rois": round(float(np.mean(batch_sizes)), 1),
            }
            time.sleep(1.2)
        if status:
            st = status[-1]
            out["worker"] = {"device": st.device, "dtype": st.dtype, "rois_per_s_last_5s": round(st.rois_per_s, 1)}
    out["note"] = "latency = client get -> reply through Zenoh on loopback (shared memory on), one frame 640x480"
    print(json.dumps(out, indent=2))
    return 0
