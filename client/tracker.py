"""Start tracks and receive poses from your own code: :class:`TrackerClient`."""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator

import numpy as np
import zenoh

from rbpose.common.bus import BadInputLog, LivelinessWatcher, data_publisher, open_session
from rbpose.common.config import BusConfig, bus_config_from
from rbpose.common.geometry import matrix_to_quaternion
from rbpose.proto import PoseEstimate, ProtocolError, TrackCommand, TrackList, keys

log = logging.getLogger("rbpose.client")


class NotReachableError(TimeoutError):
    """No GPU worker or filter worker answered within the timeout."""


class PoseSubscription:
    """A live subscription to pose estimates; iterate over it, or :meth:`close` it."""

    def __init__(
        self,
        client: TrackerClient,
        track: str | None,
        object: str | None,
        camera: str | None,
        callback: Callable[[PoseEstimate], None] | None,
        maxsize: int,
    ) -> None:
        self._filter = (track, object, camera)
        self._callback = callback
        self._queue: queue.Queue[PoseEstimate | None] = queue.Queue(maxsize)
        self._closed = threading.Event()
        self.skipped = client.bad  # malformed poses are counted, never raised into user code
        self.received = 0
        key = keys.pose(track) if track else keys.ALL_POSES
        self._sub = client.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            est = PoseEstimate.decode(sample.payload.to_bytes())
        except ProtocolError as exc:
            self.skipped.refuse("pose_estimate", str(exc))
            return
        track, obj, cam = self._filter
        if (track and est.track != track) or (obj and est.object != obj) or (cam and est.camera != cam):
            return
        self.received += 1
        if self._callback is not None:
            try:
                self._callback(est)
            except Exception:  # a user callback must not break the session's thread
                log.exception("pose callback failed")
            return
        try:
            self._queue.put_nowait(est)
        except queue.Full:  # latest wins: drop the oldest
            try:
                self._queue.get_nowait()
            except queue.Empty:
                pass
            self._queue.put_nowait(est)

    def get(self, timeout: float | None = None) -> PoseEstimate | None:
        """The next estimate, or None after ``timeout`` s or once closed."""
        if self._closed.is_set() and self._queue.empty():
            return None
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def __iter__(self) -> Iterator[PoseEstimate]:
        while not self._closed.is_set() or not self._queue.empty():
            est = self.get(timeout=0.1)
            if est is not None:
                yield est

    async def __aiter__(self) -> AsyncIterator[PoseEstimate]:
        while not self._closed.is_set() or not self._queue.empty():
            est = await asyncio.to_thread(self.get, 0.1)
            if est is not None:
                yield est

    def close(self) -> None:
        """Stop the subscription; iterators end cleanly."""
        if not self._closed.is_set():
            self._closed.set()
            try:
                self._sub.undeclare()
            except Exception:
                pass
            try:
                self._queue.put_nowait(None)
            except queue.Full:
                pass

    def __enter__(self) -> PoseSubscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TrackerClient:
    """Control tracks and read poses.

    ``start(track, object, camera, bbox=(x, y, w, h) | pose=T_cam_obj (4x4) | neither)``; ``stop(track)``;
    ``reset(track, ...)``; ``workers()`` / ``filters()`` list live services; ``tracks()`` asks the filters;
    ``poses(...)`` returns a :class:`PoseSubscription` (blocking iterator / asyncio ``async for``);
    ``on_pose(callback, ...)`` calls ``callback(estimate)`` for each estimate (from Zenoh's thread: keep it
    short). Each :class:`PoseEstimate` offers ``matrix()``, ``quaternion_wxyz``, ``translation_m``,
    ``covariance`` (6x6) and ``status``.
    """

    def __init__(self, config: BusConfig | None = None, *, session: zenoh.Session | None = None) -> None:
        self._own = session is None
        self.session = session if session is not None else open_session(config or bus_config_from())
        self.bad = BadInputLog(log)
        self._gpus = LivelinessWatcher(self.session, "gpu")
        self._filters = LivelinessWatcher(self.session, "filter")
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._seq = 0

    # -- discovery ------------------------------------------------------------------------------------------
    def workers(self) -> list[str]:
        """Ids of the live GPU workers."""
        return self._gpus.alive()

    def filters(self) -> list[str]:
        """Ids of the live filter workers."""
        return self._filters.alive()

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Block until at least one GPU worker and one filter worker are alive; NotReachableError otherwise."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.workers() and self.filters():
                return
            time.sleep(0.05)
        missing = [n for n, ids in (("GPU worker", self.workers()), ("filter worker", self.filters())) if not ids]
        raise NotReachableError(f"no {' and no '.join(missing)} reachable within {timeout:.1f} s")

    def tracks(self, timeout: float = 2.0) -> list[dict[str, str]]:
        """Tracks hosted by the live filters: ``[{track, object, camera, status, filter}]``."""
        out = []
        for reply in self.session.get(keys.ALL_FILTER_TRACKS, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                tl = TrackList.decode(reply.ok.payload.to_bytes())
            except ProtocolError as exc:
                self.bad.refuse("track_list", str(exc))
                continue
            out += [{**t, "filter": tl.filter_id} for t in tl.tracks]
        return sorted(out, key=lambda t: t["track"])

    # -- commands -------------------------------------------------------------------------------------------
    def _send(self, cmd: TrackCommand) -> None:
        self._seq += 1
        cmd.seq = self._seq
        cmd.stamp_ns = time.time_ns()
        payload = cmd.encode()
        TrackCommand.decode(payload)  # validate here: a bad command raises in the caller, not in a filter
        pub = self._publishers.get(cmd.track)
        if pub is None:
            pub = self._publishers[cmd.track] = data_publisher(
                self.session, keys.track_command(cmd.track), reliable_block=True
            )
        pub.put(payload)

    def start(
        self,
        track: str,
        object: str,
        camera: str,
        *,
        bbox: tuple[float, float, float, float] | None = None,
        pose: np.ndarray | tuple[np.ndarray, np.ndarray] | None = None,
        image_size: tuple[int, int] | None = None,
        params: dict[str, float] | None = None,
    ) -> None:
        """Start ``track`` of ``object`` on ``camera``, from a 2D box, a pose, or (neither) a global search."""
        self._send(self._command("start", track, object, camera, bbox, pose, image_size, params))

    def reset(self, track: str, object: str, camera: str, **kw) -> None:
        """Re-initialise ``track`` (same arguments as :meth:`start`)."""
        self._send(
            self._command(
                "reset", track, object, camera, kw.get("bbox"), kw.get("pose"), kw.get("image_size"), kw.get("params")
            )
        )

    def stop(self, track: str) -> None:
        """Stop ``track``."""
        self._send(TrackCommand("stop", keys.check_id(track, "track")))

    @staticmethod
    def _command(action, track, object, camera, bbox, pose, image_size, params) -> TrackCommand:
        q = t = None
        if pose is not None:
            if isinstance(pose, tuple):
                q, t = np.asarray(pose[0], np.float64), np.asarray(pose[1], np.float64)
            else:
                T = np.asarray(pose, np.float64)
                if T.shape != (4, 4):
                    raise ValueError(f"pose must be a 4x4 matrix or (quaternion_wxyz, translation_m), got {T.shape}")
                q, t = matrix_to_quaternion(T[:3, :3]), T[:3, 3].copy()
        return TrackCommand(
            action,
            keys.check_id(track, "track"),
            object,
            camera,
            bbox=None if bbox is None else tuple(float(v) for v in bbox),
            quaternion_wxyz=q,
            translation_m=t,
            image_size=image_size,
            params=params,
        )

    # -- poses ----------------------------------------------------------------------------------------------
    def poses(
        self, track: str | None = None, object: str | None = None, camera: str | None = None, maxsize: int = 1000
    ) -> PoseSubscription:
        """Subscribe to estimates (optionally of one track / object / camera); iterate over the result."""
        return PoseSubscription(self, track, object, camera, None, maxsize)

    def on_pose(
        self,
        callback: Callable[[PoseEstimate], None],
        track: str | None = None,
        object: str | None = None,
        camera: str | None = None,
    ) -> PoseSubscription:
        """Call ``callback(estimate)`` for each estimate; returns the subscription (``close()`` to stop)."""
        return PoseSubscription(self, track, object, camera, callback, 1)

    def close(self) -> None:
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._gpus.close()
        self._filters.close()
        if self._own:
            self.session.close()

    def __enter__(self) -> TrackerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
