"""Start tracks and receive poses from your own code: :class:`TrackerClient`.

A *track* is one object followed on one camera by a filter worker. ``TrackerClient.start`` sends the command
(any live filter worker picks it up), and the poses of every track are published on the bus; ``poses()``
subscribes to them. Three ways to consume them:

- blocking: ``for est in client.poses(track="t1"): ...`` or ``sub.get(timeout=0.1)``;
- callback: ``client.on_pose(fn, track="t1")`` calls ``fn(est)`` from Zenoh's thread;
- asyncio: ``async for est in client.poses(): ...``.

Each ends cleanly when its subscription (or the client) is closed. Malformed messages on the pose keys are
skipped and counted (``PoseSubscription.malformed``), never raised into user code.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
import weakref
from collections.abc import AsyncIterator, Callable, Iterator

import numpy as np
import zenoh

from rbpose.common.bus import BadInputLog, LivelinessWatcher, data_publisher, open_session
from rbpose.common.config import BusConfig, bus_config_from
from rbpose.common.geometry import matrix_to_quaternion
from rbpose.proto import PoseEstimate, ProtocolError, TrackCommand, TrackList, keys

__all__ = ["NotReachableError", "PoseSubscription", "TrackerClient"]

log = logging.getLogger("rbpose.client")


class NotReachableError(TimeoutError):
    """No GPU worker or filter worker answered within the timeout (or a track was not taken up)."""


class PoseSubscription:
    """A live subscription to pose estimates; iterate over it (blocking or ``async for``), or :meth:`close` it.

    Created by :meth:`TrackerClient.poses` / :meth:`TrackerClient.on_pose`. Counters: ``arrived`` messages on
    the subscription's key, whatever became of them (after :meth:`close` too; each subscription is served by
    its own thread, in the order its messages were published), ``received`` estimates that passed the filters,
    ``malformed`` payloads skipped because they did not decode, ``dropped`` estimates discarded because the
    queue (``maxsize``) was full (the oldest goes first: a slow reader sees the newest).
    """

    def __init__(
        self,
        client: TrackerClient,
        track: str | None,
        object: str | None,
        camera: str | None,
        callback: Callable[[PoseEstimate], None] | None,
        maxsize: int,
    ) -> None:
        for value, what in ((track, "track"), (object, "object"), (camera, "camera")):
            if value is not None:
                keys.check_id(value, what)
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self._filter = (track, object, camera)
        self._callback = callback
        self._queue: queue.Queue[PoseEstimate | None] = queue.Queue(maxsize)
        self._closed = threading.Event()
        self._callback_thread: int | None = None
        self.skipped = client.bad  # the client's per-kind log of refused messages (shared by its subscriptions)
        self.arrived = 0
        self.received = 0
        self.malformed = 0
        self.dropped = 0
        key = keys.pose(track) if track else keys.ALL_POSES
        self._sub = client.session.declare_subscriber(key, self._on_sample)

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called (iterators then end after the queued estimates)."""
        return self._closed.is_set()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.arrived += 1
        if self._closed.is_set():
            return
        try:
            est = PoseEstimate.decode(sample.payload.to_bytes())
        except ProtocolError as exc:
            self.malformed += 1
            self.skipped.refuse("pose_estimate", f"{sample.key_expr}: {exc}")
            return
        track, obj, cam = self._filter
        if (track and est.track != track) or (obj and est.object != obj) or (cam and est.camera != cam):
            return
        self.received += 1
        if self._callback is not None:
            self._callback_thread = threading.get_ident()
            try:
                self._callback(est)
            except Exception:  # a user callback must not break the session's thread
                log.exception("pose callback failed")
            finally:
                self._callback_thread = None
            return
        while True:
            try:
                self._queue.put_nowait(est)
                return
            except queue.Full:  # latest wins: drop the oldest
                try:
                    self._queue.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def get(self, timeout: float | None = None) -> PoseEstimate | None:
        """The next estimate, or None after ``timeout`` s (None: wait until one comes or the subscription is
        closed) or once closed and drained."""
        if self._closed.is_set() and self._queue.empty():
            return None
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            step = 0.1 if end is None else min(0.1, max(0.0, end - time.monotonic()))
            try:
                est = self._queue.get(timeout=step)
            except queue.Empty:
                est = None
            if est is not None:
                return est
            if self._closed.is_set() and self._queue.empty():
                return None
            if end is not None and time.monotonic() >= end:
                return None

    def __iter__(self) -> Iterator[PoseEstimate]:
        """Yield estimates until the subscription is closed (then the queued ones, then stop)."""
        while True:
            est = self.get(timeout=0.1)
            if est is not None:
                yield est
            elif self._closed.is_set() and self._queue.empty():
                return

    async def __aiter__(self) -> AsyncIterator[PoseEstimate]:
        """``async for est in sub``: like iteration, without blocking the event loop."""
        while True:
            try:
                est = self._queue.get_nowait()
            except queue.Empty:
                est = None
            if est is not None:
                yield est
            elif self._closed.is_set() and self._queue.empty():
                return
            else:
                await asyncio.to_thread(self._wait_not_empty, 0.1)

    def _wait_not_empty(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while self._queue.empty() and not self._closed.is_set() and time.monotonic() < end:
            time.sleep(0.005)

    def close(self) -> None:
        """Stop the subscription (idempotent); iterators end cleanly after the estimates already queued."""
        if self._closed.is_set():
            return
        self._closed.set()
        if self._callback_thread == threading.get_ident():
            # Closed from inside its own callback: undeclaring there would wait for the callback to finish.
            threading.Thread(target=self._undeclare, daemon=True).start()
        else:
            self._undeclare()
        try:
            self._queue.put_nowait(None)  # wakes a blocked get()
        except queue.Full:
            pass

    def _undeclare(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # already undeclared, or the session is closed
            pass

    def __enter__(self) -> PoseSubscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TrackerClient:
    """Control tracks and read poses.

    ``start(track, object, camera, bbox=(x, y, w, h) | pose=T_cam_obj (4x4) or (quaternion_wxyz, translation_m)
    | neither)``; ``stop(track)``; ``reset(track, ...)``; ``workers()`` / ``filters()`` list live services;
    ``wait_ready()`` waits for both; ``tracks()`` asks the filters; ``wait_track(track)`` waits until a filter
    hosts it; ``poses(...)`` returns a :class:`PoseSubscription` (blocking iterator / asyncio ``async for``);
    ``on_pose(callback, ...)`` calls ``callback(estimate)`` for each estimate (from Zenoh's thread: keep it
    short). Each :class:`PoseEstimate` offers ``matrix()`` (4x4 ``T_cam_obj``, metres), ``quaternion_wxyz``
    and ``translation_m`` (metres, OpenCV camera frame), ``covariance`` (6x6 over x, y, z, rx, ry, rz; m², rad²),
    ``confidence`` and ``status`` ("initialising" | "ok" | "stale" | "lost").

    ``config``: connection settings (default :func:`rbpose.common.config.bus_config_from`); ``session``: share
    an open Zenoh session instead (not closed by :meth:`close`). Closing the client closes its subscriptions.
    """

    def __init__(self, config: BusConfig | None = None, *, session: zenoh.Session | None = None) -> None:
        self._own = session is None
        #: the connection settings when this client opened its own session (None on a shared session)
        self.config: BusConfig | None = None
        if session is None:
            self.config = config or bus_config_from()
            session = open_session(self.config)
        self.session = session
        self.bad = BadInputLog(log)
        self._gpus = LivelinessWatcher(self.session, "gpu")
        # Tracks this client started, re-announced (same command, same seq) whenever a filter joins: a
        # restarted filter re-creates its tracks from them; filters ignore a command they already hold.
        self._active: dict[str, bytes] = {}
        self._announce = threading.Event()
        self._filters = LivelinessWatcher(
            self.session, "filter", on_change=lambda _id, joined: joined and self._announce.set()
        )
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscriptions: weakref.WeakSet[PoseSubscription] = weakref.WeakSet()
        self._seq = 0
        self._closed = False
        self._lock = threading.Lock()
        self._announcer = threading.Thread(target=self._announce_loop, name="rbpose-announce", daemon=True)
        self._announcer.start()

    def _announce_loop(self) -> None:
        while not self._closed:
            if not self._announce.wait(0.2):
                continue
            self._announce.clear()
            time.sleep(0.2)  # let the new filter declare its subscribers
            with self._lock:
                items = list(self._active.items())
            for track, payload in items:
                if self._closed:
                    return
                try:
                    self._publisher(track).put(payload)
                except Exception as exc:  # the session is closing
                    log.debug("re-announcing %s failed: %s", track, exc)

    # -- discovery ------------------------------------------------------------------------------------------
    def workers(self) -> list[str]:
        """Ids of the live GPU workers."""
        return self._gpus.alive()

    def filters(self) -> list[str]:
        """Ids of the live filter workers."""
        return self._filters.alive()

    def _where(self) -> str:
        if self.config is None:
            return "on the shared session"
        c = self.config
        return f"as a Zenoh {c.mode} connecting to {', '.join(c.connect) or 'nothing'}"

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Block until at least one GPU worker and one filter worker are alive (liveliness tokens).

        Raises NotReachableError after ``timeout`` s, naming what is missing and where this client looked.
        """
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.workers() and self.filters():
                return
            time.sleep(0.05)
        missing = [
            (name, cmd)
            for name, cmd, ids in (
                ("GPU worker", "rbpose gpu-worker", self.workers()),
                ("filter worker", "rbpose filter-worker", self.filters()),
            )
            if not ids
        ]
        if not missing:
            return
        raise NotReachableError(
            f"no {' and no '.join(n for n, _ in missing)} reachable within {timeout:.1f} s "
            f"({self._where()}); start {' and '.join(f'`{c}`' for _, c in missing)} on the same Zenoh network "
            "(or `rbpose up`), or pass the right --connect / --mode / --config"
        )

    def tracks(self, timeout: float = 2.0) -> list[dict[str, str]]:
        """Tracks hosted by the live filters: ``[{track, object, camera, status, filter}]`` sorted by track."""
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

    def wait_track(self, track: str, timeout: float = 10.0) -> dict[str, str]:
        """Block until a filter hosts ``track``; returns its :meth:`tracks` entry.

        Raises NotReachableError after ``timeout`` s (no filter up, or the filter refused the start: an
        object without a model folder, a malformed box; the filter's log says which).
        """
        keys.check_id(track, "track")
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            for t in self.tracks(timeout=max(0.1, min(1.0, left))):
                if t["track"] == track:
                    return t
            if time.monotonic() >= end:
                break
            time.sleep(0.05)
        hint = "no filter worker is up" if not self.filters() else "the filters refused it (see their log)"
        raise NotReachableError(f"track {track!r} is not hosted by any filter after {timeout:.1f} s: {hint}")

    # -- commands -------------------------------------------------------------------------------------------
    def _send(self, cmd: TrackCommand) -> None:
        if self._closed:
            raise RuntimeError("the tracker client is closed")
        cmd.seq = self._seq + 1
        cmd.stamp_ns = time.time_ns()
        payload = cmd.encode()
        try:
            TrackCommand.decode(payload)  # validate here: a bad command raises in the caller, not in a filter
        except ProtocolError as exc:
            raise ValueError(f"invalid {cmd.action} command for track {cmd.track!r}: {exc}") from None
        self._seq = cmd.seq  # numbers only the commands actually sent
        with self._lock:
            if cmd.action == "stop":
                self._active.pop(cmd.track, None)
            else:
                self._active[cmd.track] = payload
        self._publisher(cmd.track).put(payload)

    def _publisher(self, track: str) -> zenoh.Publisher:
        with self._lock:
            pub = self._publishers.get(track)
            if pub is None:
                pub = self._publishers[track] = data_publisher(
                    self.session, keys.track_command(track), reliable_block=True
                )
            return pub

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
        """Start ``track`` of ``object`` on ``camera``, from a 2D box, a pose, or (neither) a global search.

        ``bbox``: (x, y, w, h) pixels; ``pose``: (4, 4) ``T_cam_obj`` in metres or ``(quaternion_wxyz (4,),
        translation_m (3,))``; ``image_size`` (width, height) lets the box be checked against the image;
        ``params``: per-track filter parameter overrides. Raises ValueError for a malformed command. Call
        :meth:`wait_ready` first: a command sent while no filter listens is lost.
        """
        self._send(self._command("start", track, object, camera, bbox, pose, image_size, params))

    def reset(
        self,
        track: str,
        object: str | None = None,
        camera: str | None = None,
        *,
        bbox: tuple[float, float, float, float] | None = None,
        pose: np.ndarray | tuple[np.ndarray, np.ndarray] | None = None,
        image_size: tuple[int, int] | None = None,
        params: dict[str, float] | None = None,
    ) -> None:
        """Re-initialise ``track`` (arguments as :meth:`start`; object and camera default to the track's)."""
        self._send(self._command("reset", track, object, camera, bbox, pose, image_size, params))

    def stop(self, track: str) -> None:
        """Stop ``track``."""
        self._send(TrackCommand("stop", keys.check_id(track, "track")))

    @staticmethod
    def _command(action, track, object, camera, bbox, pose, image_size, params) -> TrackCommand:
        q = t = None
        if pose is not None:
            if isinstance(pose, tuple):
                if len(pose) != 2:
                    raise ValueError("pose as a tuple must be (quaternion_wxyz, translation_m)")
                q, t = np.asarray(pose[0], np.float64), np.asarray(pose[1], np.float64)
                if q.shape != (4,) or t.shape != (3,):
                    raise ValueError(f"pose needs a (4,) quaternion and a (3,) translation, got {q.shape}, {t.shape}")
            else:
                T = np.asarray(pose, np.float64)
                if T.shape != (4, 4):
                    raise ValueError(f"pose must be a 4x4 matrix or (quaternion_wxyz, translation_m), got {T.shape}")
                q, t = matrix_to_quaternion(T[:3, :3]), T[:3, 3].copy()
            if not (np.isfinite(q).all() and np.isfinite(t).all()):
                raise ValueError("pose contains NaN or infinite values")
        if bbox is not None and len(bbox) != 4:
            raise ValueError(f"bbox must be (x, y, w, h) pixels, got {bbox!r}")
        return TrackCommand(
            action,
            keys.check_id(track, "track"),
            None if object is None else keys.check_id(object, "object"),
            None if camera is None else keys.check_id(camera, "camera"),
            bbox=None if bbox is None else tuple(float(v) for v in bbox),
            quaternion_wxyz=q,
            translation_m=t,
            image_size=None if image_size is None else (int(image_size[0]), int(image_size[1])),
            params=params,
        )

    # -- poses ----------------------------------------------------------------------------------------------
    def poses(
        self, track: str | None = None, object: str | None = None, camera: str | None = None, maxsize: int = 1000
    ) -> PoseSubscription:
        """Subscribe to estimates (optionally of one track / object / camera); iterate over the result.

        At most ``maxsize`` estimates wait in the queue (then the oldest are dropped)."""
        sub = PoseSubscription(self, track, object, camera, None, maxsize)
        self._subscriptions.add(sub)
        return sub

    def on_pose(
        self,
        callback: Callable[[PoseEstimate], None],
        track: str | None = None,
        object: str | None = None,
        camera: str | None = None,
    ) -> PoseSubscription:
        """Call ``callback(estimate)`` for each estimate; returns the subscription (``close()`` to stop).

        The callback runs on Zenoh's thread: keep it short; an exception in it is logged, not raised."""
        sub = PoseSubscription(self, track, object, camera, callback, 1)
        self._subscriptions.add(sub)
        return sub

    def close(self) -> None:
        """Close the subscriptions (their iterators end), the publishers, and the session if this client
        opened it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for sub in list(self._subscriptions):
            sub.close()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._gpus.close()
        self._filters.close()
        self._announcer.join(timeout=1.0)
        if self._own:
            self.session.close()

    def __enter__(self) -> TrackerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
