"""Recording what the bus carries during a load run (Zenoh callbacks only append) and the processes' CPU and
memory (psutil, 1 Hz)."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from rbpose.proto import keys


@dataclass
class PoseRecord:
    """One pose as received: track, camera, frame_id, publish_ns (wall ns), latency_ms total, status, and the
    GPU worker's encode time for the batch it was part of (ms; NaN for a pose without a reply): the same work
    taking longer means a slower machine, not a slower pipeline."""

    track: str
    camera: str
    frame_id: int
    publish_ns: int
    latency_ms: float
    status: str
    encode_ms: float = float("nan")


@dataclass
class Recorder:
    """Poses, frame notices and worker statuses received on one session (thread-safe lists)."""

    poses: list[PoseRecord] = field(default_factory=list)
    frames: list[tuple[str, int, int]] = field(default_factory=list)  # (camera, frame_id, publish_ns)
    statuses: list[tuple[int, object]] = field(default_factory=list)  # (receive wall ns, WorkerStatus)
    bad: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)
    _subs: list = field(default_factory=list)

    def attach(self, s) -> Recorder:
        from rbpose.proto import FrameInfo, PoseEstimate, ProtocolError, WorkerStatus

        def listener(cls, into: list, record):
            """A callback decoding ``cls`` messages and appending ``record(message)`` to ``into`` (bad ones
            counted)."""

            def on_sample(sample) -> None:
                try:
                    msg = cls.decode(sample.payload.to_bytes())
                except ProtocolError:
                    self.bad += 1
                    return
                item = record(msg)
                with self.lock:
                    into.append(item)

            return on_sample

        def pose_record(p) -> PoseRecord:
            return PoseRecord(p.track, p.camera, p.frame_id, p.publish_ns, p.latency_ms.get("total", float("nan")),
                              p.status, p.latency_ms.get("worker_encode", float("nan")))

        self._subs = [
            s.declare_subscriber(keys.ALL_POSES, listener(PoseEstimate, self.poses, pose_record)),
            s.declare_subscriber(keys.ALL_FRAME_INFOS,
                                 listener(FrameInfo, self.frames, lambda f: (f.camera, f.frame_id, f.publish_ns))),
            s.declare_subscriber(keys.ALL_WORKER_STATUS,
                                 listener(WorkerStatus, self.statuses, lambda st: (time.time_ns(), st))),
        ]
        return self

    def tracks_with_poses(self, tracks: Sequence[str]) -> set[str]:
        wanted = set(tracks)
        with self.lock:
            return {p.track for p in self.poses if p.track in wanted}

    def snapshot(self) -> tuple[list[PoseRecord], list[tuple[str, int, int]], list[tuple[int, object]]]:
        with self.lock:
            return list(self.poses), list(self.frames), list(self.statuses)

    def clear(self) -> None:
        with self.lock:
            self.poses.clear()
            self.frames.clear()
            self.statuses.clear()

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._subs = []


class ProcessSampler:
    """Samples CPU (% of one core) and resident memory (MiB) of named processes once per ``period_s`` in a
    thread: ``samples[name] = [(wall ns, cpu %, rss MiB)]``; also the whole machine's CPU % (of all cores) and
    the CPU time stolen by the hypervisor (%; 0 where the kernel does not report it):
    ``machine = [(wall ns, cpu %, steal %)]``."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._procs: dict[str, object] = {}
        self.samples: dict[str, list[tuple[int, float, float]]] = {}
        self.machine: list[tuple[int, float, float]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="load-sampler", daemon=True)

    def watch(self, name: str, pid: int) -> None:
        """Sample process ``pid`` under ``name`` from now on (a process that is gone is skipped)."""
        import psutil

        try:
            p = psutil.Process(pid)
            p.cpu_percent(None)  # primes the counter: the next call measures from here
        except psutil.Error:
            return
        with self._lock:
            self._procs[name] = p

    def unwatch(self, name: str) -> None:
        with self._lock:
            self._procs.pop(name, None)

    def start(self) -> ProcessSampler:
        import psutil

        psutil.cpu_percent(None)
        psutil.cpu_times_percent(None)
        self._thread.start()
        return self

    def _loop(self) -> None:
        import psutil

        while not self._stop.wait(self.period_s):
            now = time.time_ns()
            with self._lock:
                procs = list(self._procs.items())
            for name, p in procs:
                try:
                    with p.oneshot():
                        cpu, rss = p.cpu_percent(None), p.memory_info().rss / 2**20
                except psutil.Error:
                    continue
                self.samples.setdefault(name, []).append((now, cpu, rss))
            steal = getattr(psutil.cpu_times_percent(None), "steal", 0.0)
            self.machine.append((now, psutil.cpu_percent(None), float(steal)))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2 * self.period_s + 1)


def local_rbpose_processes(exclude: set[int]) -> dict[str, int]:
    """``{role:pid: pid}`` of the rbpose service processes on this machine (``rbpose <service>`` or
    ``python -m rbpose.services.cli <service>``), other than the pids in ``exclude``."""
    import psutil

    services = {"gpu-worker", "filter-worker", "router", "up", "camera", "watch", "view", "demo"}
    out = {}
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            cmd = p.info["cmdline"] or []
        except psutil.Error:
            continue
        if p.info["pid"] in exclude or not any("rbpose" in c for c in cmd[:3]):
            continue
        role = next((c for c in cmd[1:] if c in services), None)
        if role is not None:
            out[f"{role}:{p.info['pid']}"] = p.info["pid"]
    return out


# -------------------------------------------------------------------------------------------------------------
# Summaries (pure functions over what was recorded)
