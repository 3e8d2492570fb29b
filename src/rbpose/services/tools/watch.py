"""``rbpose watch``: the consumer — poses as a live table or JSON lines, optionally recorded.

``--record DIR`` writes ``poses.jsonl``, ``gt.jsonl`` (ground truth of synthetic cameras) and ``frames.jsonl``
(frame notices), which ``rbpose demo`` and ``rbpose eval`` score afterwards. ``--record FILE.mcap`` writes an
MCAP file instead, with the frames (pixels and depth, as sent), frame notices, ground truth, poses, track
commands and GPU worker statuses of every camera and track (format: :mod:`rbpose.scene.recording`; writer:
:mod:`rbpose.services.tools.record`); ``rbpose camera --source mcap --path FILE.mcap`` replays it. Malformed
messages are counted and skipped (never recorded).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from rbpose.common.bus import BadInputLog, FifoSubscriber, StopFlag, session
from rbpose.common.config import add_bus_arguments, bus_config_from_args
from rbpose.proto import FrameInfo, GroundTruth, PoseEstimate, ProtocolError, keys

log = logging.getLogger("rbpose.watch")


def pose_to_json(p: PoseEstimate) -> dict:
    """A JSON-able dict of an estimate (quaternion wxyz ``q``, translation ``t`` m, covariance row-major)."""
    return {
        "track": p.track,
        "object": p.object,
        "camera": p.camera,
        "frame_id": p.frame_id,
        "stamp_ns": p.stamp_ns,
        "publish_ns": p.publish_ns,
        "q": [round(float(v), 7) for v in p.quaternion_wxyz],
        "t": [round(float(v), 6) for v in p.translation_m],
        "cov": [float(v) for v in p.covariance.ravel()],
        "confidence": round(float(p.confidence), 5),
        "status": p.status,
        "latency_ms": {k: round(v, 3) for k, v in p.latency_ms.items()},
        "filter": p.filter_id,
        "refined": bool(p.refined),
        "depth_agreement": float(p.depth_agreement),
        "ambiguity": round(float(p.ambiguity), 4),
        "n_particles": int(p.n_particles),
        "budget_ms": round(float(p.budget_ms), 2),
    }


def gt_to_json(g: GroundTruth) -> dict:
    return {
        "camera": g.camera,
        "frame_id": g.frame_id,
        "stamp_ns": g.stamp_ns,
        "objects": [
            {
                "object": o.object,
                "q": [float(v) for v in o.quaternion_wxyz],
                "t": [float(v) for v in o.translation_m],
                "visib": float(o.visib_fract),
            }
            for o in g.objects
        ],
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    parser.add_argument("--track", help="only this track")
    parser.add_argument("--object", help="only this object")
    parser.add_argument("--camera", help="only this camera")
    parser.add_argument("--json", action="store_true", help="JSON lines on stdout instead of a table")
    parser.add_argument("--record", metavar="DIR|FILE.mcap",
                        help="record poses, ground truth and frame notices to DIR (JSON lines), or everything "
                             "(frames, notices, ground truth, poses, track commands, worker statuses) to an MCAP "
                             "file when the name ends in .mcap")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--quiet", action="store_true", help="no table / progress output")


class _Stats:
    def __init__(self) -> None:
        self.poses: dict[str, list[tuple[float, float, str, float, int, float]]] = {}
        self.frames = 0

    def add(self, p: PoseEstimate) -> None:
        self.poses.setdefault(p.track, []).append(
            (time.monotonic(), p.latency_ms.get("total", float("nan")), p.status, p.confidence, p.n_particles,
             p.budget_ms)
        )

    def table(self) -> str:
        now = time.monotonic()
        rows = [f"{'track':<16}{'rate Hz':>8}{'p50 ms':>9}{'p99 ms':>9}{'status':>14}{'conf':>7}"
                f"{'N':>6}{'budget ms':>10}"]
        for track, items in sorted(self.poses.items()):
            recent = [x for x in items if now - x[0] <= 2.0]
            lat = np.array([x[1] for x in recent if np.isfinite(x[1])])
            rate = len(recent) / 2.0
            last = items[-1]
            p50 = f"{np.percentile(lat, 50):9.1f}" if lat.size else f"{'-':>9}"
            p99 = f"{np.percentile(lat, 99):9.1f}" if lat.size else f"{'-':>9}"
            n = f"{last[4]:6d}" if last[4] else f"{'-':>6}"  # particles scored: the compute budget's choice
            budget = f"{last[5]:10.1f}" if last[5] else f"{'off':>10}"
            rows.append(f"{track:<16}{rate:8.1f}{p50}{p99}{last[2]:>14}{last[3]:7.3f}{n}{budget}")
        return "\n".join(rows)


def _recording_target(value: str | None) -> tuple[Path | None, Path | None]:
    """``(folder, mcap file)`` of ``--record``: a name ending in ``.mcap`` is an MCAP file, anything else a folder."""
    if not value:
        return None, None
    path = Path(value)
    if path.suffix.lower() == ".mcap":
        if path.is_dir():
            raise ValueError(f"--record {value}: a folder of that name exists; give a file name")
        return None, path
    return path, None


class _Watch:
    """One ``rbpose watch``: the subscriptions, what it prints, and what it records (JSON lines or MCAP)."""

    def __init__(self, args: argparse.Namespace, s, out_dir: Path | None, recorder) -> None:
        self.args, self.out_dir, self.recorder = args, out_dir, recorder
        self.bad = BadInputLog(log)
        self.stats = _Stats()
        self.recording = out_dir is not None or recorder is not None
        self.files = {}
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            self.files = {name: open(out_dir / f"{name}.jsonl", "w") for name in ("poses", "gt", "frames")}
        self.poses = FifoSubscriber(s, keys.pose(args.track) if args.track else keys.ALL_POSES, maxsize=100_000)
        self.gts = FifoSubscriber(s, keys.ALL_GROUND_TRUTH, maxsize=100_000) if self.recording else None
        self.infos = FifoSubscriber(s, keys.ALL_FRAME_INFOS, maxsize=100_000) if self.recording else None
        # MCAP only: the pixels (bounded: ~64 frames wait while the file is written), commands, statuses
        self.extra = [FifoSubscriber(s, k, maxsize=m) for k, m in (
            (keys.ALL_FRAMES, 64), (keys.ALL_TRACK_COMMANDS, 10_000), (keys.ALL_WORKER_STATUS, 10_000))
        ] if recorder is not None else []

    def close(self) -> None:
        for f in self.files.values():
            f.close()

    def _record(self, item: tuple[str, bytes]) -> None:
        try:
            self.recorder.add(item[0], item[1])
        except (ProtocolError, ValueError) as exc:
            self.bad.refuse("recording", f"{item[0]}: {exc}")

    def _wanted(self, p: PoseEstimate) -> bool:
        a = self.args
        return not ((a.object and p.object != a.object) or (a.camera and p.camera != a.camera))

    def _drain_poses(self, timeout: float) -> None:
        item = self.poses.get(timeout=timeout)
        while item is not None:
            p = self.bad.decode(PoseEstimate, item[1])
            if p is not None and self._wanted(p):
                self.stats.add(p)
                if self.args.json:
                    print(json.dumps(pose_to_json(p)), flush=True)
                if self.files:
                    self.files["poses"].write(json.dumps(pose_to_json(p)) + "\n")
                if self.recorder is not None:
                    self._record(item)
            item = self.poses.get(timeout=0)

    def _drain_frames_and_truth(self) -> None:
        for sub, name, cls, conv in ((self.gts, "gt", GroundTruth, gt_to_json), (self.infos, "frames", FrameInfo,
                                                                                 None)):
            while sub is not None and (it := sub.get(timeout=0)) is not None:
                m = self.bad.decode(cls, it[1])
                if m is None:
                    continue
                if self.recorder is not None:
                    self._record(it)
                if conv is None:
                    self.stats.frames += 1
                if not self.files:
                    continue
                row = conv(m) if conv is not None else {
                    "camera": m.camera, "frame_id": m.frame_id, "stamp_ns": m.stamp_ns, "publish_ns": m.publish_ns}
                self.files[name].write(json.dumps(row) + "\n")

    def drain(self, timeout: float) -> None:
        self._drain_poses(timeout)
        for sub in self.extra:
            while (it := sub.get(timeout=0)) is not None:
                self._record(it)
        self._drain_frames_and_truth()

    def loop(self, stop: StopFlag, end: float | None) -> None:
        next_table = time.monotonic() + 1.0
        while not stop.is_set() and (end is None or time.monotonic() < end):
            self.drain(0.05)
            if not self.args.json and not self.args.quiet and time.monotonic() >= next_table:
                next_table += 1.0
                head = f"frames seen: {self.stats.frames}  " if self.recording else ""
                print(f"{head}bad messages: {self.bad.total}\n{self.stats.table()}", file=sys.stderr, flush=True)
        self.drain(0)  # what arrived before the stop


def run(args: argparse.Namespace) -> int:
    out_dir, mcap_path = _recording_target(args.record)
    stop = StopFlag()
    recorder = None
    if mcap_path is not None:
        from .record import McapRecorder

        recorder = McapRecorder(mcap_path)
    recording = out_dir is not None or recorder is not None
    end = time.monotonic() + args.duration if args.duration else None
    watch = None
    try:
        with session(bus_config_from_args(args, role="monitor" if recording else "consumer")) as s:
            watch = _Watch(args, s, out_dir, recorder)
            token = s.liveliness().declare_token(keys.alive("consumer", f"watch-{os.getpid()}"))
            print(f"rbpose watch: listening{f', recording to {mcap_path}' if recorder else ''}", file=sys.stderr,
                  flush=True)
            watch.loop(stop, end)
            token.undeclare()
            dropped = sum(sub.dropped for sub in watch.extra)
    finally:
        if watch is not None:
            watch.close()
        if recorder is not None:
            recorder.close()
    if recorder is not None:
        print(json.dumps({"recording": str(mcap_path), "messages": dict(recorder.counts),
                          "frames_dropped_by_subscriber": dropped, "bad_messages": watch.bad.total}),
              file=sys.stderr, flush=True)
    return 0
