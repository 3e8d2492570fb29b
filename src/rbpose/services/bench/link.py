"""Link benchmark: the pipeline split over two "hosts" joined by an emulated slow link (delay, bandwidth cap).

Prints one JSON object. Host A runs a router, the camera (synthetic, ``--fps``), a filter worker and this
process (the consumer); host B a router and the GPU worker. Both hosts are on this machine's loopback with
Zenoh shared memory off; router B connects to router A through the link relay (``link_relay.py``), which
delays each direction by the one-way delay, caps it at the rate and counts its bytes. For each frame encoding
(``--encodings``: jpeg70, jpeg90, raw) the camera is started once; for each rate (``--rates``, Mbit/s per
direction, 0 = no cap) and one-way delay (``--delays``, ms) the relay is reshaped, the track is reset from the
scene's ground truth, and after ``--settle`` s one window of ``--seconds`` s is measured:

- pose rate (all poses of the track, and ``ok`` ones), latency p50 / p99 (``latency_ms.total`` of the ``ok``
  poses: frame published on A -> pose published on A, one clock), the score round trip p50;
- frames published (notices on A) and frames that reached the GPU worker (its status counters), the difference
  as frames dropped;
- bytes per second each way on the link (relay counters), and per frame (A -> B) and per score reply (B -> A,
  less the worker's status).

``message_bytes`` gives the encoded size of each message kind of the running system: frames as sent (sampled on
A per encoding), frame notices, poses and worker status as received, and a real score request and its reply for
N particles and S support rotations (sent to the GPU worker by this process). The synthetic scene loops every
``--frames`` frames; the track is reset from the ground truth when it jumps back (``scene_loop_resets``), so the
windows measure the link rather than re-acquisition. ``--quick``: one encoding, two settings, short windows (the
test's mode).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rbpose.common.bus import session
from rbpose.common.config import BusConfig
from rbpose.filter_worker.likelihood import likelihood_reach
from rbpose.filter_worker.params import FilterParams
from rbpose.proto import (
    FrameInfo,
    GroundTruth,
    PoseEstimate,
    ProtocolError,
    ScoreReply,
    ScoreRequest,
    WorkerStatus,
    keys,
)
from rbpose.proto.messages import DROPPED_SIMILARITY

from ..launcher import ProcessGroup, free_port

ENCODINGS = {"jpeg70": 70, "jpeg90": 90, "raw": None}
# One camera id and track per encoding: a camera restarted under the same id counts its frames from 0 again, and
# the GPU worker's frame store refuses frames older than the newest it holds of that camera.


def _floats(value: str) -> list[float]:
    try:
        out = [float(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {value!r}") from None
    if not out or any(v < 0 for v in out):
        raise argparse.ArgumentTypeError(f"expected non-negative numbers, got {value!r}")
    return out


def _encodings(value: str) -> list[str]:
    out = [v.strip() for v in value.split(",") if v.strip()]
    bad = [v for v in out if v not in ENCODINGS]
    if not out or bad:
        raise argparse.ArgumentTypeError(f"encodings are {', '.join(ENCODINGS)}; got {value!r}")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--delays", type=_floats, default=[0.0, 10.0, 20.0, 50.0], help="one-way delays, ms")
    parser.add_argument("--rates", type=_floats, default=[100.0, 20.0], help="caps, Mbit/s each way (0: none)")
    parser.add_argument("--encodings", type=_encodings, default=list(ENCODINGS), help="jpeg70,jpeg90,raw")
    parser.add_argument("--seconds", type=float, default=8.0, help="measured window per setting")
    parser.add_argument("--settle", type=float, default=3.0, help="seconds after each change before measuring")
    parser.add_argument("--fps", type=float, default=30.0, help="camera rate")
    parser.add_argument("--frames", type=int, default=300, help="synthetic scene length (it loops)")
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--in-flight", type=int, choices=(1, 2), default=1, dest="in_flight",
                        help="tracking requests in flight per track (the filter's --in-flight)")
    parser.add_argument("--object", default="006_mustard_bottle")
    parser.add_argument("--threads", type=int, help="GPU worker torch threads (default: all cores)")
    parser.add_argument("--buffer-kb", type=float, default=256.0, help="relay bottleneck buffer each way (KiB)")
    parser.add_argument("--support", type=_floats, default=[300.0, 1000.0, 2100.0],
                        help="support sizes S of the score requests sent to measure request / reply bytes")
    parser.add_argument("--logs", help="folder for the services' logs")
    parser.add_argument("--quick", action="store_true",
                        help="jpeg90; 100 Mbit/s at 0 and 20 ms; 3 s windows; a 90-frame scene (for tests)")


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None


class Relay:
    """The link relay as a child process, reshaped and read over its stdin / stdout (JSON lines)."""

    def __init__(self, target_port: int, buffer_kb: float, env: dict[str, str]) -> None:
        cmd = [sys.executable, "-m", "rbpose.services.cli", "bench", "link_relay", "--target",
               f"127.0.0.1:{target_port}", "--buffer-kb", str(buffer_kb), "--control"]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        ready = json.loads(self._line(60))
        self.port = int(ready["port"])

    def _line(self, timeout: float) -> str:
        out: list[str] = []
        t = threading.Thread(target=lambda: out.append(self.proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout)
        if not out or not out[0]:
            raise RuntimeError("the link relay did not answer")
        return out[0]

    def command(self, cmd: dict[str, Any]) -> dict[str, Any]:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        reply = json.loads(self._line(10))
        if not reply.get("ok"):
            raise RuntimeError(f"link relay refused {cmd}: {reply.get('error')}")
        return reply

    def shape(self, delay_ms: float, rate_mbit: float) -> None:
        s = {"delay_ms": delay_ms, "rate_mbit": rate_mbit}
        self.command({"cmd": "set", "forward": s, "backward": s})

    def stats(self) -> dict[str, Any]:
        return self.command({"cmd": "stats"})

    def close(self) -> dict[str, Any] | None:
        final = None
        try:
            self.proc.stdin.close()
            final = json.loads(self._line(10))
        except (OSError, RuntimeError, ValueError):
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return final


@dataclass
class Observed:
    """What this process (on host A) receives, appended from Zenoh's threads (short callbacks)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    camera: str = ""  # the camera and track of the encoding being measured
    track: str = ""
    infos: list[tuple[float, int, int]] = field(default_factory=list)  # (arrival, frame_id, bytes)
    poses: list[tuple[float, PoseEstimate, int]] = field(default_factory=list)
    status: list[tuple[float, WorkerStatus, int]] = field(default_factory=list)
    gt: tuple[int, np.ndarray, np.ndarray] | None = None  # frame id, quaternion, translation of the object
    gt_jumped: bool = False

    def since(self, items: list, t0: float, t1: float) -> list:
        with self.lock:
            return [x for x in items if t0 <= x[0] < t1]


def _subscribe(s, obs: Observed, obj: str) -> list:
    def on_info(sample) -> None:
        data = sample.payload.to_bytes()
        try:
            info = FrameInfo.decode(data)
        except ProtocolError:
            return
        with obs.lock:
            if info.camera == obs.camera:
                obs.infos.append((time.monotonic(), info.frame_id, len(data)))

    def on_pose(sample) -> None:
        data = sample.payload.to_bytes()
        try:
            est = PoseEstimate.decode(data)
        except ProtocolError:
            return
        with obs.lock:
            if est.track == obs.track:
                obs.poses.append((time.monotonic(), est, len(data)))

    def on_status(sample) -> None:
        data = sample.payload.to_bytes()
        try:
            st = WorkerStatus.decode(data)
        except ProtocolError:
            return
        with obs.lock:
            obs.status.append((time.monotonic(), st, len(data)))

    def on_gt(sample) -> None:
        try:
            gt = GroundTruth.decode(sample.payload.to_bytes())
        except ProtocolError:
            return
        if gt.camera != obs.camera:
            return
        for o in gt.objects:
            if o.object == obj:
                t = np.asarray(o.translation_m, np.float64)
                with obs.lock:
                    if obs.gt is not None and np.linalg.norm(t - obs.gt[2]) > 0.05:
                        obs.gt_jumped = True  # the scene looped
                    obs.gt = (gt.frame_id, np.asarray(o.quaternion_wxyz, np.float64), t)

    return [
        s.declare_subscriber(keys.ALL_FRAME_INFOS, on_info),
        s.declare_subscriber(keys.ALL_POSES, on_pose),
        s.declare_subscriber(keys.ALL_WORKER_STATUS, on_status),
        s.declare_subscriber(keys.ALL_GROUND_TRUTH, on_gt),
    ]


def _sample_frame_bytes(s, seconds: float) -> list[int]:
    sizes: list[int] = []
    sub = s.declare_subscriber(keys.ALL_FRAMES, lambda smp: sizes.append(len(smp.payload)))
    time.sleep(seconds)
    sub.undeclare()
    return list(sizes)


def _status_rate(status: list[tuple[float, WorkerStatus, int]], counter: str) -> float | None:
    """Per-second rate of a worker counter between the first and last status of a window (their own stamps)."""
    if len(status) < 2:
        return None
    a, b = status[0][1], status[-1][1]
    dt = (b.stamp_ns - a.stamp_ns) / 1e9
    return (b.counters.get(counter, 0.0) - a.counters.get(counter, 0.0)) / dt if dt > 0 else None


def measure_window(obs: Observed, relay: Relay, seconds: float, on_tick: Callable[[], None]) -> dict[str, Any]:
    """Measure one window of ``seconds`` (``on_tick`` runs every 0.1 s: scene-loop resets)."""
    s0, t0 = relay.stats(), time.monotonic()
    while time.monotonic() < t0 + seconds:
        time.sleep(0.1)
        on_tick()
    s1, t1 = relay.stats(), time.monotonic()
    dt = s1["t"] - s0["t"]
    poses = obs.since(obs.poses, t0, t1)
    infos = obs.since(obs.infos, t0, t1)
    status = obs.since(obs.status, t0 - 0.5, t1 + 0.5)
    counts: dict[str, int] = {}
    for _, est, _ in poses:
        counts[est.status] = counts.get(est.status, 0) + 1
    ok = [est for _, est, _ in poses if est.status == "ok"]
    lat = [float(est.latency_ms["total"]) for est in ok if "total" in est.latency_ms]
    rtt = [float(est.latency_ms["score_roundtrip"]) for est in ok if "score_roundtrip" in est.latency_ms]
    a2b = (s1["backward"]["bytes_out"] - s0["backward"]["bytes_out"]) / dt  # router A -> router B
    b2a = (s1["forward"]["bytes_out"] - s0["forward"]["bytes_out"]) / dt
    published = len(infos) / (t1 - t0)
    at_gpu = _status_rate(status, "frames")
    replies = _status_rate(status, "replies_ok")
    status_bps = (sum(n for _, _, n in status) / max(1e-3, status[-1][0] - status[0][0])) if len(status) > 1 else 0
    return {
        "seconds": round(t1 - t0, 2),
        "poses": len(poses),
        "status_counts": counts,
        "pose_rate_hz": round(len(poses) / (t1 - t0), 2),
        "ok_rate_hz": round(len(ok) / (t1 - t0), 2),
        "latency_ms": {"p50": _pct(lat, 50), "p99": _pct(lat, 99)},
        "score_roundtrip_ms_p50": _pct(rtt, 50),
        "frames_published_per_s": round(published, 2),
        "frames_at_gpu_per_s": None if at_gpu is None else round(at_gpu, 2),
        "frames_dropped_per_s": None if at_gpu is None else round(max(0.0, published - at_gpu), 2),
        "frames_dropped": None if at_gpu is None else int(round(max(0.0, published - at_gpu) * (t1 - t0))),
        "score_replies_per_s": None if replies is None else round(replies, 2),
        "a_to_b_bytes_per_s": int(a2b),
        "b_to_a_bytes_per_s": int(b2a),
        "a_to_b_mbit_s": round(a2b * 8 / 1e6, 2),
        "b_to_a_mbit_s": round(b2a * 8 / 1e6, 2),
        "a_to_b_bytes_per_frame": int(a2b / published) if published > 0 else None,
        "b_to_a_bytes_per_reply": int((b2a - status_bps) / replies) if replies else None,
        "a_to_b_max_backlog_bytes": s1["backward"]["max_backlog_bytes"],
        "b_to_a_max_backlog_bytes": s1["forward"]["max_backlog_bytes"],
    }


def _probe(
    s, worker: str, obs: Observed, obj: str, n: int, support: np.ndarray | None, rid: int, top_k: int = 8,
    keep_within: float = 0.0,
) -> tuple[ScoreRequest, bytes | None, ScoreReply | None, str | None]:
    """One real score request for N particles around the object's true position on the newest frame."""
    with obs.lock:  # the newest frame: the worker keeps only the last few
        gt, frame_id, camera = obs.gt, obs.infos[-1][1] if obs.infos else 0, obs.camera
    centre = gt[2] if gt is not None else np.array([0.0, 0.0, 0.75])
    t = (centre + np.random.default_rng(rid).normal(0, 0.005, (n, 3))).astype(np.float32)
    req = ScoreRequest(rid, "link-probe", obj, camera, frame_id, t, support=support, top_k=top_k,
                       sent_ns=time.time_ns(), keep_within=keep_within)
    for reply in s.get(keys.score(worker), payload=req.encode(), timeout=5.0):
        if reply.ok is None:
            continue
        data = reply.ok.payload.to_bytes()
        try:
            return req, data, ScoreReply.decode(data), None
        except ProtocolError as exc:
            return req, data, None, str(exc)
    return req, None, None, "no reply"


def _probe_retrying(*args: Any, tries: int = 5) -> tuple[ScoreRequest, bytes | None, ScoreReply | None, str | None]:
    """:func:`_probe` again while the worker answers that the frame is gone (it keeps only the last few)."""
    for _ in range(tries):
        req, data, reply, err = _probe(*args)
        if reply is None or reply.ok or "is gone" not in (reply.error or ""):
            break
    return req, data, reply, err


def shrink_estimates(reply: ScoreReply, payload: bytes, sigma: float = 0.02) -> dict[str, Any]:
    """What the reply's similarities would weigh in other encodings (computed here; the format is unchanged).

    The filter's likelihood is ``exp(-(s / s_max - 1)² / 2σ²)`` (σ = 0.02): an entry below 0.88 s_max weighs
    less than 1e-7 of the best, so only the entries above it carry information, and 8 bits over
    [0.88 s_max, s_max] resolve 0.0005 (σ / 40)."""
    sims = reply.support_sims.astype(np.float32)
    n, size = sims.shape
    s_max = float(np.max(reply.best)) if reply.best is not None and reply.best.size else float(sims.max())
    keep = sims >= 0.88 * s_max
    return {
        "fp16_dense_bytes": int(sims.size * 2),
        "uint8_dense_bytes": int(sims.size),
        "fraction_above_0.88_smax": round(float(keep.mean()), 4),
        "sparse_uint8_above_0.88_smax_bytes": int(keep.sum() * 3 + n * 2),  # value + uint16 index, a count a row
        "top32_per_particle_fp16_bytes": int(n * min(32, size) * 4),  # fp16 value + uint16 index
        "reply_zlib1_bytes": len(zlib.compress(payload, 1)),
    }


def _nearest_rotations(obj: str, centre: int, count: int) -> np.ndarray:
    """The ``count`` codebook rotations closest to rotation ``centre`` (a support like the filter's: a
    neighbourhood of the posterior's mode)."""
    from rbpose.aae.codebook import RotationCodebook
    from rbpose.common.paths import model_folder

    q = RotationCodebook.load(model_folder(obj)).quaternions.astype(np.float64)
    angle = np.abs(q @ q[centre])
    return np.sort(np.argsort(-angle)[: min(count, len(q))]).astype(np.int32)


def _score_sizes(s, worker: str, obs: Observed, obj: str, n: int, supports: list[int]) -> list[dict[str, Any]]:
    """Real score requests of N particles at the object, on supports of S rotations around the best one (found by
    a first request's global top-k), and their replies weighed."""
    _, _, first, err = _probe_retrying(s, worker, obs, obj, n, None, 1_000_000)
    if first is None or not first.ok:
        return [{"error": err or (first.error if first else "no reply")}]
    best = int(first.top_idx[int(np.argmax(first.best)), 0])
    p = FilterParams()
    keep = likelihood_reach(p.likelihood_sigma, p.reply_likelihood_floor)
    out = []
    for i, size in enumerate(supports):
        support = _nearest_rotations(obj, best, size)
        req, data, reply, err = _probe_retrying(s, worker, obs, obj, n, support, 1_000_001 + 2 * i)
        row: dict[str, Any] = {"particles": n, "support": int(req.support.size), "top_k": req.top_k,
                               "request_bytes": len(req.encode())}
        if reply is not None:
            row.update({"reply_bytes": len(data), "reply_ok": reply.ok, "error": reply.error})
            if reply.ok:
                row["shrink"] = shrink_estimates(reply, data)
        else:
            row["error"] = err
        # The filter's own form: a sparse reply (keep_within from its default parameters, docs/algorithm.md §8.1).
        _, sdata, sreply, serr = _probe_retrying(s, worker, obs, obj, n, support, 1_000_002 + 2 * i, 8, keep)
        row["sparse"] = ({"keep_within": round(keep, 4), "reply_bytes": len(sdata), "reply_ok": sreply.ok,
                          "kept_fraction": round(float((sreply.support_sims != DROPPED_SIMILARITY).mean()), 4)
                          if sreply.ok else None}
                         if sreply is not None else {"error": serr})
        out.append(row)
    return out


def _sizes(values: list[int]) -> dict[str, Any] | None:
    return {"mean": int(np.mean(values)), "min": int(min(values)), "max": int(max(values)), "n": len(values)} \
        if values else None


class LinkBench:
    """One run: the services of both hosts, the relay, and this process's session on host A."""

    def __init__(self, args: argparse.Namespace, group: ProcessGroup, relay: Relay, ep_a: str) -> None:
        self.args, self.group, self.relay = args, group, relay
        self.client_a = ["--mode", "client", "--connect", ep_a]
        self.obs = Observed()
        self.rows: list[dict[str, Any]] = []
        self.frame_bytes: dict[str, Any] = {}
        self.score_bytes: list[dict[str, Any]] = []
        self.resets = 0
        self.client: Any = None  # the TrackerClient, while running

    def reset_from_gt(self) -> None:
        obs = self.obs
        with obs.lock:
            gt, obs.gt_jumped = obs.gt, False
        if gt is not None:
            self.client.reset(obs.track, self.args.object, obs.camera, pose=(gt[1], gt[2]))

    def tick(self) -> None:
        """Every 0.1 s: stop if a service died; reset the track from the ground truth when the scene looped."""
        if self.group.failed():
            raise RuntimeError(f"{', '.join(self.group.failed())} failed (see --logs)")
        if self.obs.gt_jumped:
            self.reset_from_gt()
            self.resets += 1

    def start_camera(self, enc: str, s) -> None:
        args, obs = self.args, self.obs
        with obs.lock:
            obs.camera, obs.track, obs.gt = f"cam-{enc}", f"link-{enc}", None
        cam = ["camera", *self.client_a, "--camera", obs.camera, "--source", "synthetic", "--objects", args.object,
               "--frames", str(args.frames), "--fps", str(args.fps), "--loop"]
        self.relay.shape(0.0, 0.0)
        n0 = len(obs.infos)
        self.group.start("camera", cam + ([] if ENCODINGS[enc] is None else ["--jpeg", str(ENCODINGS[enc])]))
        end = time.monotonic() + 300  # it renders the scene first
        while (len(obs.infos) <= n0 + 5 or obs.gt is None) and time.monotonic() < end:
            if self.group.failed():
                raise RuntimeError(f"{', '.join(self.group.failed())} failed (see --logs)")
            time.sleep(0.2)
        if len(obs.infos) <= n0 + 5 or obs.gt is None:
            raise RuntimeError("the camera published no frames within 300 s")
        self.frame_bytes[enc] = _sizes(_sample_frame_bytes(s, 1.5))
        with obs.lock:
            gt = obs.gt
        self.client.start(obs.track, args.object, obs.camera, pose=(gt[1], gt[2]))

    def measure(self, enc: str, rate: float, delay: float) -> dict[str, Any]:
        self.relay.shape(delay, rate)
        self.reset_from_gt()
        t_settle = time.monotonic() + self.args.settle
        while time.monotonic() < t_settle:
            time.sleep(0.1)
            self.tick()
        resets = self.resets
        row: dict[str, Any] = {"encoding": enc, "delay_ms": delay, "rate_mbit": rate}
        row.update(measure_window(self.obs, self.relay, self.args.seconds, self.tick))
        row["scene_loop_resets"] = self.resets - resets
        return row

    def run(self, s) -> None:
        from rbpose.client import TrackerClient

        args = self.args
        with TrackerClient(session=s) as client:
            self.client = client
            subs = _subscribe(s, self.obs, args.object)
            client.wait_ready(timeout=180)
            worker = client.workers()[0]
            for enc in args.encodings:
                self.start_camera(enc, s)
                for rate in args.rates:
                    for delay in args.delays:
                        self.rows.append(self.measure(enc, rate, delay))
                        print(_row_line(self.rows[-1]), file=sys.stderr, flush=True)
                client.stop(self.obs.track)
                if enc == args.encodings[-1]:  # request / reply sizes: the camera still runs, the worker is idle
                    self.relay.shape(0.0, 0.0)
                    time.sleep(1.0)
                    self.score_bytes = _score_sizes(s, worker, self.obs, args.object, args.particles,
                                                    [int(v) for v in args.support])
                self.group.stop("camera")
            for sub in subs:
                sub.undeclare()


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    if args.quick:
        args.delays, args.rates, args.encodings = [0.0, 20.0], [100.0], ["jpeg90"]
        args.seconds, args.settle, args.frames = 3.0, 2.0, 90
    load_before = os.getloadavg()
    pa, pb = free_port(), free_port()
    ep_a, ep_b = f"tcp/127.0.0.1:{pa}", f"tcp/127.0.0.1:{pb}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("RBPOSE_ZENOH_") and k != "RBPOSE_CONFIG"}
    env.update(RBPOSE_ZENOH_SHM="0", RBPOSE_ZENOH_MULTICAST="0", RBPOSE_ZENOH_LISTEN="", PYTHONUNBUFFERED="1")
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    client_a, client_b = ["--mode", "client", "--connect", ep_a], ["--mode", "client", "--connect", ep_b]
    with ProcessGroup(env, args.logs, echo=False) as group:
        group.start("router-a", ["router", "--listen", ep_a, "--no-shm"])
        time.sleep(0.5)
        relay = Relay(pa, args.buffer_kb, env)
        try:
            group.start("router-b", ["router", "--listen", ep_b, "--connect", f"tcp/127.0.0.1:{relay.port}",
                                     "--no-shm"])
            gpu = ["gpu-worker", *client_b, "--id", "gpu-b", "--model", args.object]
            group.start("gpu", gpu + (["--threads", str(args.threads)] if args.threads else []))
            group.start("filter", ["filter-worker", *client_a, "--id", "filter-a", "--particles", str(args.particles),
                                   "--in-flight", str(args.in_flight)])
            bench = LinkBench(args, group, relay, ep_a)
            with session(BusConfig(mode="client", connect=(ep_a,), listen=(), shared_memory=False)) as s:
                bench.run(s)
        finally:
            final = relay.close()
    obs = bench.obs
    with obs.lock:
        infos, poses, status = list(obs.infos), list(obs.poses), list(obs.status)
    return {
        "bench": "link",
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "loadavg_1m_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)]},
        "topology": "host A (router, camera, filter, consumer) <-> relay <-> host B (router, GPU worker); loopback",
        "shared_memory": False,
        "settings": {"delays_ms": args.delays, "rates_mbit": args.rates, "encodings": args.encodings,
                     "seconds": args.seconds, "settle_s": args.settle, "fps": args.fps, "frames": args.frames,
                     "particles": args.particles, "object": args.object, "buffer_kb": args.buffer_kb,
                     "in_flight": args.in_flight},
        "message_bytes": {
            "frame": bench.frame_bytes,
            "frame_info": _sizes([n for _, _, n in infos]),
            "pose_estimate": _sizes([n for _, _, n in poses]),
            "worker_status": _sizes([n for _, _, n in status]),
            "score": bench.score_bytes,
        },
        "rows": bench.rows,
        "relay_total": final,
    }


def _row_line(r: dict[str, Any]) -> str:
    lat = r["latency_ms"]
    return (f"{r['encoding']:>6} {r['rate_mbit']:>5g} Mbit/s {r['delay_ms']:>4g} ms: {r['pose_rate_hz']:5.1f} poses/s "
            f"({r['ok_rate_hz']:4.1f} ok), p50 {lat['p50']} / p99 {lat['p99']} ms, dropped "
            f"{r['frames_dropped_per_s']}/s, A->B {r['a_to_b_mbit_s']} / B->A {r['b_to_a_mbit_s']} Mbit/s")


def run(args: argparse.Namespace) -> int:
    print(json.dumps(run_bench(args)), flush=True)
    return 0
