"""The GPU worker service: frames in, RoI scores out.

A thin loop around :class:`rbpose.gpu_worker.scorer.Scorer`: it keeps the latest frames of every camera
(a bounded queue decoded in order into a short history by frame id, uploaded to the device once), takes scoring queries
from a queryable that only enqueues, forms one batch from all pending requests (any objects, any cameras,
:class:`rbpose.gpu_worker.batcher.Batcher`), scores it and replies to each query from this same thread.
It declares a liveliness token and publishes a ``WorkerStatus`` once a second from a timer thread of its own, so
the report keeps its period however long a batch takes (a saturated worker on a slow CPU spends seconds per
batch, and operators need the status most then). Bad input is answered with an error reply and counted; nothing
a client sends can stop the loop.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import zenoh

from rbpose.common.bus import BadInputLog, DeferredQueryable, FifoSubscriber, StopFlag, data_publisher
from rbpose.proto import Frame, ProtocolError, ScoreReply, ScoreRequest, WorkerStatus, compact_support, keys

from .batcher import Batcher, BatchPolicy, Pending
from .depth import DepthScoring
from .frames import FrameStore, StoredFrame
from .refine import RefinementService
from .scorer import ScoreJob, Scorer

log = logging.getLogger("rbpose.gpu_worker")


@dataclass
class WorkerOptions:
    """Settings of one GPU worker process."""

    worker_id: str = "gpu0"
    keep_frames: int = 8
    policy: BatchPolicy = None  # type: ignore[assignment]
    status_period_s: float = 1.0
    frame_queue: int = 32  # frames (all cameras) waiting to be decoded; the oldest are dropped beyond it

    def __post_init__(self) -> None:
        keys.check_id(self.worker_id, "worker id")
        if self.policy is None:
            self.policy = BatchPolicy()


class GpuWorker:
    """Serves ``rbpose/@v1/gpu/<worker>/score`` on an open session until ``stop`` is set."""

    def __init__(self, session: zenoh.Session, scorer: Scorer, options: WorkerOptions | None = None) -> None:
        self.session = session
        self.scorer = scorer
        self.options = options or WorkerOptions()
        self.frames = FrameStore(self.options.keep_frames)
        self.batcher = Batcher(self.frames, self.options.policy)
        self.bad = BadInputLog(log)
        self.refinement = RefinementService(getattr(scorer, "folders", {}))
        # One thread refines while this one scores (a track's refinements stay in order: one thread, FIFO).
        self._refine_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="refine")
        self.depth = DepthScoring({name: (folder, scorer[name].spacing_deg)
                                   for name, folder in getattr(scorer, "folders", {}).items()})
        self.depth.load_cached()  # those missing are rendered on the first frame with depth
        self.counters: dict[str, float] = {"requests": 0, "replies_ok": 0, "replies_error": 0, "frames": 0}
        self._batch_sizes: deque[tuple[float, int, int]] = deque(maxlen=4096)  # (time, rois, requests)
        self._started = time.monotonic()
        self._wake = threading.Event()
        self._scoring = 0  # requests in the batch being scored now
        self._arrived: DeferredQueryable | None = None  # queries received, not yet taken in (set by run)
        first = next(iter(scorer.objects.values()), None)
        self.device = str(first.device) if first is not None else "cpu"
        self.dtype = getattr(first.encoder, "precision", "float32") if first else "-"
        # On a GPU each frame is uploaded once, on arrival; every job cropping it then reads the device copy.
        self._upload_to = first.device if first is not None and first.device.type == "cuda" else None

    # -- inputs ---------------------------------------------------------------------------------------------
    def _ingest_frames(self, frames: FifoSubscriber) -> None:
        # Every frame that arrived is decoded (the store keeps the last few per camera): a burst of invalid
        # messages on a camera's key cannot push out the valid frame before it was seen.
        items = []
        while (item := frames.get(timeout=0)) is not None:
            items.append(item)
        for key, payload in items:
            f = self._decode_frame(key, payload)
            if f is None:
                continue
            try:
                image = f.rgb()
            except ProtocolError as exc:  # a JPEG that does not decode to its announced size
                self.bad.refuse("frame", str(exc))
                continue
            if self._upload_to is not None:
                import torch

                image = torch.from_numpy(np.ascontiguousarray(image)).to(self._upload_to, non_blocking=True)
            if self.frames.put(StoredFrame(f.camera, f.frame_id, f.stamp_ns, f.K, image, time.monotonic(), f.depth)):
                self.counters["frames"] += 1
        if items:
            self.batcher.on_frame()

    def _decode_frame(self, key: str, payload: bytes) -> Frame | None:
        """The frame of ``payload``, or None (refused and counted). A frame whose only fault is its depth image
        (NaN, negative, wrong shape or dtype) is refused as ``frame_depth`` and kept without it: the colour
        tracks go on (RGB only) while the camera's depth is broken."""
        try:
            f = Frame.decode(payload)
        except ProtocolError as exc:
            if getattr(exc, "field", "") != "depth":
                self.bad.refuse(Frame.KIND, str(exc))
                return None
            self.bad.refuse("frame_depth", str(exc))
            import msgpack

            m = msgpack.unpackb(payload, raw=False, strict_map_key=True)
            m.pop("depth", None)
            return self.bad.decode(Frame, msgpack.packb(m, use_bin_type=True), key, lambda m: keys.frame(m.camera))
        if keys.frame(f.camera) != key:
            self.bad.refuse(Frame.KIND, f"message for {keys.frame(f.camera)} published on {key}")
            return None
        return f

    def _make_reply_fn(self, query: zenoh.Query):
        def reply(payload: bytes) -> None:
            try:
                query.reply(query.key_expr, payload)
            except Exception as exc:  # the client may be gone: nothing to do
                log.debug("reply failed: %s", exc)

        return reply

    def _ingest_queries(self, dq: DeferredQueryable) -> None:
        while True:
            item = dq.get_nowait()
            if item is None:
                return
            query, payload, arrival = item
            self.counters["requests"] += 1
            reply = self._make_reply_fn(query)
            try:
                req = ScoreRequest.decode(payload)
            except ProtocolError as exc:
                self.bad.refuse("score_request", str(exc))
                self._fail(reply, 0, "?", 0, f"malformed request: {exc}")
                continue
            if req.object not in self.scorer:
                self._fail(
                    reply,
                    req.request_id,
                    req.track,
                    req.frame_id,
                    f"unknown object {req.object!r}; this worker serves {', '.join(self.scorer.object_names)}",
                )
                continue
            obj = self.scorer[req.object]
            if req.support is not None and req.support.size and int(req.support.max()) >= obj.num_codes:
                self._fail(
                    reply,
                    req.request_id,
                    req.track,
                    req.frame_id,
                    f"support index {int(req.support.max())} >= codebook size {obj.num_codes}",
                )
                continue
            err = self.batcher.add(Pending(req, arrival, reply))
            if err is not None:
                self._fail(reply, req.request_id, req.track, req.frame_id, err)

    # -- outputs --------------------------------------------------------------------------------------------
    def _fail(self, reply, request_id: int, track: str, frame_id: int, error: str) -> None:
        self.counters["replies_error"] += 1
        track = track if track != "?" else "unknown"
        reply(ScoreReply.failure(request_id, track, frame_id, error, self.options.worker_id).encode())

    def _score(self, batch: list[Pending]) -> None:
        self._scoring = len(batch)
        try:
            self._score_batch(batch)
        finally:
            self._scoring = 0

    def _score_batch(self, batch: list[Pending]) -> None:
        t0 = time.monotonic()
        for p in batch:  # refinements need the frame and the pose asked for, not the scores: they run meanwhile
            if p.request.refine_from is not None:
                p.extra["refine"] = self._refine_pool.submit(self._refine, p)
        jobs = []
        for p in batch:
            r = p.request
            obj = self.scorer[r.object]
            if r.all_rotations:
                support = np.arange(obj.num_codes, dtype=np.int32)
            else:
                support = r.support
            top_k = 0 if r.reduction == "best" else r.top_k
            jobs.append(ScoreJob(r.object, p.frame.image, p.frame.K, self._scored_translations(p), support, top_k))
        try:
            results = self.scorer.score(jobs)
        except Exception as exc:  # a bad job must not take the others down: score them one by one
            log.warning("batch of %d failed (%s); retrying one by one", len(batch), exc)
            for p, job in zip(batch, jobs, strict=True):
                try:
                    self._send(p, self.scorer.score([job])[0], t0, len(batch))
                except Exception as exc2:
                    self._fail(
                        p.reply, p.request.request_id, p.request.track, p.request.frame_id, f"scoring failed: {exc2}"
                    )
            return
        rois = sum(p.rois for p in batch)
        self._batch_sizes.append((time.monotonic(), rois, len(batch)))
        for p, res in zip(batch, results, strict=True):
            self._send(p, res, t0, rois)

    def _scored_translations(self, p: Pending) -> np.ndarray:
        """The request's translations, moved onto the frame's observed surface when it asks for that and the frame
        has depth (kept in ``p.extra["translations"]`` for the reply)."""
        r = p.request
        if not r.on_surface or p.frame.depth is None:
            return r.translations
        t0 = time.monotonic()
        moved = self.depth.on_surface(r.object, p.frame.depth, p.frame.K, r.translations,
                                      self.scorer[r.object].geometry)
        p.extra["on_surface_ms"] = (time.monotonic() - t0) * 1e3
        if moved is None:
            return r.translations
        p.extra["translations"] = moved
        return moved

    def _refine(self, p: Pending) -> tuple:
        """(refined pose result or None, whether the object has a refiner, ms) of ``p``'s ``refine_from``."""
        r, t_ref = p.request, time.monotonic()
        refined, available = self.refinement.refine(r.track, r.object, p.frame.image, p.frame.K, r.refine_from)
        return refined, available, (time.monotonic() - t_ref) * 1e3

    def _send(self, p: Pending, res, t0: float, batch_rois: int) -> None:
        r = p.request
        scored = p.extra.get("translations", r.translations)
        timings = {k: float(v) for k, v in res.timings.items()}
        timings["queue"] = (t0 - p.arrival_s) * 1e3
        timings["worker_total"] = (time.monotonic() - p.arrival_s) * 1e3
        sims = res.support_sims if r.reduction != "best" else np.zeros((r.translations.shape[0], 0), np.float16)
        # A sparse reply when asked for: only the similarities the filter's likelihood can tell from zero.
        s_max = float(res.best.max()) if res.best.size else 0.0
        sparse = None
        if r.keep_within > 0 and sims.shape[1] > 0 and s_max > 0 and not r.all_rotations:
            sparse = compact_support(sims, s_max, r.keep_within)
        depth = None
        if p.frame.depth is not None and res.top_idx.shape[1] > 0:
            t_depth = time.monotonic()
            obj = self.scorer[r.object]
            depth = self.depth.score(r.object, p.frame.depth, p.frame.K, scored, res.top_idx[:, 0],
                                     obj.geometry, obj.num_codes)
            timings["depth"] = (time.monotonic() - t_depth) * 1e3 + p.extra.get("on_surface_ms", 0.0)
        refined, available = None, False
        if r.refine_from is not None:
            refined, available, timings["refine"] = p.extra["refine"].result()  # submitted by _score_batch
        reply = ScoreReply(
            r.request_id,
            r.track,
            r.frame_id,
            ok=True,
            support_sims=None if sparse else sims,
            **(sparse or {}),
            top_idx=res.top_idx,
            top_sims=res.top_sims,
            best=res.best,
            timings_ms=timings,
            batch_rois=batch_rois,
            worker=self.options.worker_id,
            refined=None if refined is None else refined.pose,
            refined_contour=0.0 if refined is None else float(np.clip(refined.contour_fraction, 0.0, 1.0)),
            refine_available=available,
            depth_scores=depth,
            translations=p.extra.get("translations"),
        )
        try:
            payload = reply.encode()
        except ProtocolError as exc:
            self._fail(p.reply, r.request_id, r.track, r.frame_id, f"reply too large: {exc}")
            return
        self.counters["replies_ok"] += 1
        p.reply(payload)

    def status(self) -> WorkerStatus:
        now = time.monotonic()
        recent = [(t, n, k) for t, n, k in self._batch_sizes if now - t <= 5.0]
        span = max(min(5.0, now - self._started), 1e-3)
        rois = sum(n for _, n, _ in recent)
        return WorkerStatus(
            worker=self.options.worker_id,
            device=self.device,
            dtype=self.dtype,
            objects=self.scorer.object_names,
            cameras=self.frames.cameras,
            # every request not yet answered: waiting in the batcher, being scored, or received and not taken in
            queue_depth=len(self.batcher) + self._scoring + (self._arrived.queue.qsize() if self._arrived else 0),
            rois_per_s=rois / span,
            mean_batch_rois=(rois / len(recent)) if recent else 0.0,
            max_batch_rois=max((n for _, n, _ in recent), default=0),
            requests_per_s=sum(k for _, _, k in recent) / span,
            uptime_s=now - self._started,
            stamp_ns=time.time_ns(),
            counters={
                **self.counters,
                **{f"bad_{k}": float(v) for k, v in self.bad.counts.items()},
                "duplicate_frames": float(self.frames.duplicates),
                "out_of_order_frames": float(self.frames.out_of_order),
            },
        )

    def _status_snapshot(self) -> WorkerStatus:
        """:meth:`status` read from the timer thread while the serving thread runs: a dict or deque that grew
        during the read raises RuntimeError; read again (the serving thread only appends and counts)."""
        for _ in range(10):
            try:
                return self.status()
            except RuntimeError:
                time.sleep(0.001)
        return self.status()

    def _publish_status(self, publisher, stop: threading.Event) -> None:
        """Timer thread: publish :meth:`status` every ``status_period_s`` until ``stop`` is set."""
        while True:
            try:
                publisher.put(self._status_snapshot().encode())
            except Exception as exc:  # session closing under us: the loop ends with it
                log.debug("status not published: %s", exc)
            if stop.wait(self.options.status_period_s):
                return

    # -- loop -----------------------------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Score one dummy request per object, so the first real request does not pay for kernel selection
        and allocation (seconds on a CPU); done before the liveliness token says the worker is there."""
        image = np.zeros((64, 64, 3), np.uint8)
        K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
        for name, obj in self.scorer.objects.items():
            n = getattr(obj, "chunk_rois", 1)
            job = ScoreJob(name, image, K, np.tile([[0.0, 0.0, 1.0]], (n, 1)).astype(np.float32),
                           np.arange(min(8, obj.num_codes), dtype=np.int32), 8)
            self.scorer.score([job])

    def _turn(self, frames_in: FifoSubscriber, dq: DeferredQueryable) -> None:
        """One turn of the serving loop: wait for work (at most until the batcher's next deadline), take frames
        and queries in, fail expired requests, score every batch that is due."""
        deadline = self.batcher.next_deadline()
        now = time.monotonic()
        timeout = 0.05 if deadline is None else max(0.0, min(0.05, deadline - now))
        self._wake.wait(timeout)
        self._wake.clear()
        self._ingest_frames(frames_in)
        self._ingest_queries(dq)
        now = time.monotonic()
        for p, reason in self.batcher.expired(now):
            self._fail(p.reply, p.request.request_id, p.request.track, p.request.frame_id, reason)
        while True:
            batch = self.batcher.take_batch(time.monotonic())
            if not batch:
                break
            self._score(batch)
            # Frames and queries that arrived while scoring join the next batch.
            self._ingest_frames(frames_in)
            self._ingest_queries(dq)

    def run(self, stop: StopFlag | threading.Event) -> None:
        """Serve until ``stop`` is set. Decode, batch, score and reply run in this thread; the status has a
        timer thread of its own."""
        wid = self.options.worker_id
        self.warm_up()
        frames_in = FifoSubscriber(self.session, keys.ALL_FRAMES, maxsize=self.options.frame_queue, wake=self._wake)
        dq = self._arrived = DeferredQueryable(self.session, keys.score(wid), wake=self._wake)
        status_pub = data_publisher(self.session, keys.worker_status(wid))
        token = self.session.liveliness().declare_token(keys.alive("gpu", wid))
        log.info("gpu worker %s serving %s on %s (%s)", wid, self.scorer.object_names, self.device, self.dtype)
        for name, obj in self.scorer.objects.items():
            log.info("encoder of %s: %s %s (%s)", name, obj.device, getattr(obj.encoder, "precision", "?"),
                     getattr(obj.encoder, "reason", "") or "chosen by the caller")
        status_stop = threading.Event()
        status_thread = threading.Thread(target=self._publish_status, args=(status_pub, status_stop),
                                         name=f"{wid}-status", daemon=True)
        status_thread.start()
        try:
            while not stop.is_set():
                try:
                    self._turn(frames_in, dq)
                except Exception:  # a bug must not silently end the worker (its status thread would go on)
                    self.counters["loop_errors"] = self.counters.get("loop_errors", 0) + 1
                    log.exception("gpu worker %s: unexpected error in the serving loop (continuing)", wid)
        finally:
            status_stop.set()
            status_thread.join(5.0)
            self._refine_pool.shutdown(wait=True)
            for p in self.batcher.ready + self.batcher.waiting:
                self._fail(p.reply, p.request.request_id, p.request.track, p.request.frame_id, "worker stopping")
            token.undeclare()
            dq.close()
            frames_in.close()
