"""The filter worker's decisions, without a bus and without the wall clock: a fake monotonic clock, the
synthetic measurement model in the GPU worker's place (``rbpose.filter_worker.synthetic``), real trackers.

Every timing here is exact: the clock moves only when a test moves it, so these tests pass on any machine.
"""

from __future__ import annotations

import numpy as np
import pytest
from filter_fixtures import HEIGHT, WIDTH, K, MovingObject, box_around, grid_codebook

from rbpose.common.geometry import quaternion_multiply
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.scheduler import (
    LOCKSTEP_REPLY_S,
    FilterOptions,
    FilterScheduler,
    ModelCatalog,
    PublishPose,
    SendScore,
    owner_of,
    reply_limits,
)
from rbpose.filter_worker.synthetic import SyntheticSimilarity, synthetic_codebook
from rbpose.proto import FrameInfo, ScoreReply, TrackCommand
from rbpose.proto.messages import MAX_TOP_K

OBJ = "synthetic_obj"
DT_NS = 33_333_333


class Rig:
    """A scheduler with a fake clock, one object served from a synthetic codebook, and a scorer that answers
    requests with the synthetic measurement model for a known true pose."""

    def __init__(self, filter_id: str = "f0", gpus=("gpuA",), reply_timeout_ms: float = 250.0, seed: int = 0,
                 max_in_flight: int = 1, params: FilterParams | None = None, budget_fraction: float | None = 0.8,
                 lockstep: bool = False):
        self.t = 100.0
        self.refused: list[tuple[str, str]] = []
        catalog = ModelCatalog()
        catalog.add(OBJ, grid_codebook())
        self.sched = FilterScheduler(
            FilterOptions(filter_id, params=params or FilterParams(), reply_timeout_ms=reply_timeout_ms, seed=seed,
                          max_in_flight=max_in_flight, budget_fraction=budget_fraction, lockstep=lockstep),
            catalog,
            clock=lambda: self.t,
            wall_ns=lambda: int(self.t * 1e9),
            refuse=lambda kind, why: self.refused.append((kind, why)),
        )
        self.gpus = list(gpus)
        self.filters = [filter_id]
        self.sched.set_live(self.filters, self.gpus)
        self.model = SyntheticSimilarity(grid_codebook(), K)
        self.rng = np.random.default_rng(seed)
        self.obj = MovingObject(seed)

    def live(self, filters=None, gpus=None) -> None:
        self.filters = self.filters if filters is None else list(filters)
        self.gpus = self.gpus if gpus is None else list(gpus)
        self.sched.set_live(self.filters, self.gpus)

    def start(self, track: str = "t1", stamp_ns: int = 1, **kw) -> None:
        T = self.obj.pose(0)
        cmd = TrackCommand("start", track, kw.pop("object", OBJ), "cam0",
                           quaternion_wxyz=kw.pop("q", None), translation_m=kw.pop("t", None), stamp_ns=stamp_ns, **kw)
        if cmd.quaternion_wxyz is None and cmd.bbox is None:
            from rbpose.common.geometry import matrix_to_quaternion

            cmd.quaternion_wxyz, cmd.translation_m = matrix_to_quaternion(T[:3, :3]), T[:3, 3].copy()
        self.sched.on_command(cmd)
        self.sched.set_live(self.filters, self.gpus)

    def frame(self, fid: int, stamp_ns: int | None = None) -> list:
        info = FrameInfo("cam0", fid, DT_NS * fid + 1 if stamp_ns is None else stamp_ns, K, WIDTH, HEIGHT,
                         publish_ns=int(self.t * 1e9))
        return self.sched.on_frame(info, received_ns=int(self.t * 1e9))

    def answer(self, send: SendScore, present: bool = True, encode_ms: float = 15.0) -> ScoreReply:
        req = send.request
        T = self.obj.pose(req.frame_id) if present else None
        full = self.model.similarities(req.translations, T, self.rng)
        support = np.arange(full.shape[1]) if req.support is None else req.support
        k = min(req.top_k, full.shape[1])
        top = np.argsort(-full, axis=1)[:, :k].astype(np.int32)
        sims = np.zeros((full.shape[0], 0), np.float16) if req.support is None else full[:, support]
        return ScoreReply(req.request_id, req.track, req.frame_id, ok=True, support_sims=sims.astype(np.float16),
                          top_idx=top, top_sims=np.take_along_axis(full, top, 1).astype(np.float16),
                          best=full.max(axis=1).astype(np.float32), worker=send.worker,
                          timings_ms={"queue": 1.0, "crop": 2.0, "encode": encode_ms, "compare": 3.0})  # 20 ms of work

    def reply(self, send: SendScore, present: bool = True, encode_ms: float = 15.0) -> list:
        return self.sched.on_reply(send.track, send.request.request_id, self.answer(send, present, encode_ms))

    def tracked(self, frames: int) -> int:
        """Start the track and track it on frames 0 .. ``frames`` − 1, each answered; the next frame id."""
        self.start()
        for fid in range(frames):
            (send,) = sends(self.frame(fid))
            self.reply(send)
        return frames


def sends(actions) -> list[SendScore]:
    return [a for a in actions if isinstance(a, SendScore)]


def poses(actions) -> list:
    return [a.estimate for a in actions if isinstance(a, PublishPose)]


def test_owner_is_one_consistent_hash_for_filters_and_workers():
    live = ["f1", "f0", "f2"]
    owners = [owner_of(f"track{i}", live) for i in range(60)]
    assert owners == [owner_of(f"track{i}", sorted(live)) for i in range(60)]
    assert set(owners) == set(live)
    assert owner_of("x", []) is None


def test_reply_limits_are_one_rule():
    o = FilterOptions(reply_timeout_ms=200, search_timeout_factor=8)
    track, search = reply_limits(o, "track"), reply_limits(o, "search")
    assert track.late_s == pytest.approx(0.2) and track.abandon_s == pytest.approx(0.8) and track.query_s == 1.0
    assert search.late_s == pytest.approx(1.6) and search.abandon_s == pytest.approx(6.4)
    assert reply_limits(o, "init") == search
    two = FilterOptions(reply_timeout_ms=200, search_timeout_factor=8, max_in_flight=2)
    assert reply_limits(two, "track").late_s == pytest.approx(0.4) and reply_limits(two, "search") == search


def test_frame_reply_pose_and_latest_wins_while_outstanding():
    rig = Rig()
    rig.start()
    (send,) = sends(rig.frame(0))
    assert send.worker == "gpuA" and send.request.frame_id == 0 and send.request.translations.shape == (100, 3)
    assert send.query_timeout_s == reply_limits(rig.sched.options, "track").query_s
    # Frames 1..3 arrive while frame 0 is being scored: nothing is sent, only the newest is kept.
    rig.t += 0.05
    for fid in (1, 2, 3):
        assert rig.frame(fid) == []
    assert rig.sched.tracks["t1"].counters["skipped_frames"] == 2
    rig.t += 0.01
    actions = rig.reply(send)
    (pose,) = poses(actions)
    (nxt,) = sends(actions)  # the newest waiting frame is planned as soon as the reply is in
    assert pose.frame_id == 0 and pose.status in ("ok", "initialising")
    assert pose.latency_ms["score_roundtrip"] == pytest.approx(60.0)
    assert nxt.request.frame_id == 3
    pose3 = poses(rig.reply(nxt))[0]
    assert pose3.frame_id == 3 and pose3.status == "ok"
    T = rig.obj.pose(3)
    assert np.linalg.norm(pose3.translation_m - T[:3, 3]) < 0.02


def test_two_in_flight_a_frame_goes_out_before_the_reply_and_each_reply_publishes_its_frame():
    """max_in_flight 2: the round trip no longer sets the pose period. Once the worker's time per request is
    known (20 ms here, from the replies' timings), a frame arriving while one request has been out that long
    goes out at once; one arriving sooner, or while two are out, waits (latest wins); every frame gets a pose."""
    rig = Rig(max_in_flight=2)
    rig.start()
    (s0,) = sends(rig.frame(0))
    rig.t += 0.033
    assert rig.frame(1) == []  # the worker's time is not known yet: one at a time
    (s1,) = sends(rig.reply(s0))  # frame 1 goes out with the reply
    assert rig.sched.tracks["t1"].worker_s == pytest.approx(0.020)
    rig.t += 0.010
    assert rig.frame(2) == []  # out for 10 ms < 20 ms: it would only wait in the worker's queue
    rig.t += 0.015
    (s2,) = sends(rig.frame(3))  # out for 25 ms: planned on top of frame 1's unmeasured prediction
    assert s2.request.frame_id == 3 and rig.sched.tracks["t1"].counters["skipped_frames"] == 1
    rig.t += 0.033
    assert rig.frame(4) == []  # two out: waits
    out = rig.reply(s1)
    (s3,) = sends(out)
    assert [p.frame_id for p in poses(out)] == [1] and s3.request.frame_id == 4
    (pose3,) = poses(rig.reply(s2))
    for fid, send in ((3, None), (4, s3)):
        pose = pose3 if send is None else poses(rig.reply(send))[0]
        assert pose.frame_id == fid and pose.status == "ok"
        assert np.linalg.norm(pose.translation_m - rig.obj.pose(fid)[:3, 3]) < 0.02
    assert rig.sched.counters["pipelined"] == 2
    tracker = rig.sched.tracks["t1"].tracker
    assert tracker.counters["missed_replies"] == 0 and tracker.counters["late_replies"] == 0
    assert tracker.counters["updates"] == 4


def test_two_in_flight_a_newer_reply_supersedes_the_older_request():
    rig = Rig(max_in_flight=2)
    rig.start()
    (s0,) = sends(rig.frame(0))
    rig.reply(s0)
    (s1,) = sends(rig.frame(1))
    rig.t += 0.05
    (s2,) = sends(rig.frame(2))
    (pose,) = poses(rig.reply(s2))  # the reply to frame 1 is overtaken
    assert pose.frame_id == 2 and pose.status == "ok" and not rig.sched.tracks["t1"].in_flight
    assert rig.reply(s1) == []  # and ignored when it comes
    assert rig.sched.tracks["t1"].tracker.counters["missed_replies"] == 1
    # one at a time (the default) the second frame waits instead
    one = Rig()
    one.start()
    sends(one.frame(0))
    one.t += 0.05
    assert one.frame(1) == []


def test_late_reply_is_given_up_and_the_frame_published_stale():
    rig = Rig(reply_timeout_ms=250)
    rig.start()
    for fid in range(3):  # a few good frames
        (send,) = sends(rig.frame(fid))
        rig.t += 0.03
        rig.reply(send)
    (send,) = sends(rig.frame(3))
    rig.t += 0.2  # not late yet: the next frame waits
    assert rig.frame(4) == []
    rig.t += 0.1  # 0.3 s > 0.25 s: late; the next frame gives it up and goes out stale
    actions = rig.frame(5)
    (stale,) = poses(actions)
    assert stale.frame_id == 5 and stale.status == "stale" and sends(actions) == []
    assert rig.sched.counters["timeouts"] == 1 and rig.sched.tracks["t1"].counters["stale"] == 1
    assert rig.reply(send) == []  # the abandoned reply, arriving after all, is ignored
    (send6,) = sends(rig.frame(6))  # and the track is scored again
    assert poses(rig.reply(send6))[0].status == "ok"


def test_reply_that_never_comes_is_abandoned_without_new_frames():
    rig = Rig(reply_timeout_ms=250)
    rig.start()
    sends(rig.frame(0))
    rig.t += 0.99
    rig.sched.expire()
    assert rig.sched.tracks["t1"].in_flight
    rig.t += 0.02  # > 4 × 0.25 s
    rig.sched.expire()
    assert not rig.sched.tracks["t1"].in_flight and rig.sched.counters["timeouts"] == 1


def test_lockstep_waits_for_a_slow_reply_instead_of_giving_it_up():
    """In lockstep the figures must not depend on the machine's load: a reply 5 s late is still the frame's
    measurement (at a camera rate it would have been abandoned after 1 s and the frame published stale)."""
    rig = Rig(reply_timeout_ms=250, lockstep=True, budget_fraction=None)
    rig.start()
    (send,) = sends(rig.frame(0))
    assert send.query_timeout_s == LOCKSTEP_REPLY_S
    rig.t += 5.0
    rig.sched.expire()
    assert rig.sched.tracks["t1"].in_flight and rig.sched.counters["timeouts"] == 0
    (est,) = poses(rig.reply(send))
    assert est.frame_id == 0 and est.status == "ok"
    assert reply_limits(rig.sched.options, "search") == reply_limits(rig.sched.options, "track")


def test_worker_failover_and_no_worker():
    rig = Rig(gpus=("gpuA", "gpuB"))
    rig.start("tA")
    (send,) = sends(rig.frame(0))
    first = send.worker
    rig.reply(send)
    (send,) = sends(rig.frame(1))
    other = ({"gpuA", "gpuB"} - {first}).pop()
    rig.live(gpus=[other])  # the worker dies with a request outstanding
    actions = rig.frame(2)  # given up at once (not late: gone), predicted, published stale
    assert [p.status for p in poses(actions)] == ["stale"]
    (send3,) = sends(rig.frame(3))
    assert send3.worker == other
    rig.reply(send3)
    rig.live(gpus=[])
    actions = rig.frame(4)
    assert [p.status for p in poses(actions)] == ["stale"] and rig.sched.counters["no_worker"] == 1


def test_duplicate_and_older_frames_are_ignored_and_a_gap_uses_the_real_interval():
    rig = Rig()
    rig.tracked(3)
    assert rig.frame(2) == [] and rig.frame(1) == []
    c = rig.sched.tracks["t1"].counters
    assert c["duplicate_frames"] == 1 and c["old_frames"] == 1
    tracker = rig.sched.tracks["t1"].tracker
    spread_before = np.std(tracker.particles.uvz[:, 0])
    (send,) = sends(rig.frame(33))  # a 1 s stall: 31 frames dropped
    spread_after = np.std(send.request.translations[:, 0] / send.request.translations[:, 2] * K[0, 0])
    assert spread_after > 3 * spread_before  # motion noise grew with the real interval
    assert poses(rig.reply(send))[0].frame_id == 33


def test_commands_re_announcement_reset_stop_and_refusals():
    rig = Rig()
    rig.start("t2", stamp_ns=5)
    (send,) = sends(rig.frame(0))
    rig.reply(send)
    tracker = rig.sched.tracks["t2"].tracker
    rig.start("t2", stamp_ns=5)  # the same command again (a client re-announcing): nothing changes
    assert rig.sched.tracks["t2"].tracker is tracker and rig.sched.counters["commands"] == 1
    rig.sched.on_command(TrackCommand("reset", "t2", bbox=(300.0, 200.0, 60.0, 80.0), stamp_ns=6))
    rig.live()
    assert rig.sched.tracks["t2"].tracker is None  # re-initialised on the next frame, object and camera kept
    (send,) = sends(rig.frame(1))
    assert send.request.top_k == MAX_TOP_K and send.request.support is None  # a box start scores the codebook
    rig.sched.on_command(TrackCommand("start", "t3", "no_such_object", "cam0", stamp_ns=7))
    rig.sched.on_command(TrackCommand("reset", "t4", stamp_ns=8))
    assert [k for k, _ in rig.refused] == ["track_command", "track_command"]
    assert "no_such_object" in rig.refused[0][1] and "without object and camera" in rig.refused[1][1]
    assert set(rig.sched.known) == {"t2"}
    rig.sched.on_command(TrackCommand("stop", "t2", stamp_ns=9))
    assert rig.sched.tracks == {} and rig.sched.known == {}


def test_tracks_move_between_filters_by_ownership():
    rig = Rig(filter_id="f0")
    names = [f"t{i}" for i in range(12)]
    for i, t in enumerate(names):
        rig.start(t, stamp_ns=i + 1)
    assert set(rig.sched.tracks) == set(names)
    rig.live(filters=["f0", "f1"])
    mine = {t for t in names if owner_of(t, ["f0", "f1"]) == "f0"}
    assert set(rig.sched.tracks) == mine and 0 < len(mine) < len(names)
    rig.live(filters=["f0"])  # f1 died: its tracks come here
    assert set(rig.sched.tracks) == set(names)


def test_error_and_malformed_replies_leave_the_track_stale_not_broken():
    rig = Rig()
    rig.start()
    (send,) = sends(rig.frame(0))
    rig.reply(send)
    (send,) = sends(rig.frame(1))
    fail = ScoreReply.failure(send.request.request_id, "t1", 1, "scoring failed: boom", "gpuA")
    (pose,) = poses(rig.sched.on_reply("t1", send.request.request_id, fail))
    assert pose.status == "stale" and rig.sched.counters["reply_errors"] == 1
    (send,) = sends(rig.frame(2))
    bad = rig.answer(send)
    bad.best[0] = np.nan
    (pose,) = poses(rig.sched.on_reply("t1", send.request.request_id, bad))
    assert pose.status == "stale" and rig.refused and rig.refused[-1][0] == "score_reply"
    (send,) = sends(rig.frame(3))
    assert poses(rig.reply(send))[0].status == "ok"


def test_lost_track_is_searched_and_found_again():
    params = FilterParams()
    rig = Rig()
    # A measurement whose peak is as wide as the coarse search grid's cells (the default synthetic one is
    # sharper than the grid: it would be missed by every search, which is the grid's business, not this test's).
    rig.model = SyntheticSimilarity(grid_codebook(), K, centre_sigma=0.4, scale_sigma=0.3)
    fid = rig.tracked(3)
    statuses, searches = [], []
    for _ in range(params.lost_after_frames + 2 * params.search_interval_frames + 2):  # the object is gone
        actions = rig.frame(fid)
        for s in sends(actions):
            if s.request.support is None:
                searches.append(s)
                actions += rig.reply(s, present=False)
            else:
                actions += rig.reply(s, present=False)
        statuses += [p.status for p in poses(actions)]
        fid += 1
    assert "lost" in statuses and len(searches) >= 2, statuses
    assert all(s.request.translations.shape[0] > 100 for s in searches)  # a grid over the image
    # The object is back: a search finds it and the track is scored again (on probation first).
    after = []
    for _ in range(3 * params.search_interval_frames):
        actions = rig.frame(fid)
        for s in sends(actions):
            actions += rig.reply(s, present=True)
        after += [(p.status, p.frame_id) for p in poses(actions)]
        fid += 1
    assert rig.sched.tracks["t1"].tracker.counters["recoveries"] >= 1, after
    assert after[-1][0] in ("initialising", "ok"), after
    est = rig.sched.tracks["t1"].tracker.estimate()
    assert np.linalg.norm(est.translation - rig.obj.pose(fid - 1)[:3, 3]) < 0.05


def test_a_find_of_a_track_without_a_confident_level_is_not_ok_before_a_refined_pose_of_it_is_agreed():
    """A track that never scored confidently has no level for a find's probation to meet (lifecycle.py), so a
    search's find — a lookalike as easily as the object — was `ok` at once, on frames no refinement had checked
    (measured: a held-out fast scene, 524 mm off). Now no frame after a find is `ok` until the filter agrees
    with a refined pose of it; a worker that refines, but whose refinement disagrees, keeps it so."""
    params = FilterParams()
    rig = Rig()
    rig.model = SyntheticSimilarity(grid_codebook(), K, centre_sigma=0.4, scale_sigma=0.3)
    rig.start()
    fid = 0
    for _ in range(params.lost_after_frames + 2 * params.search_interval_frames + 2):  # gone from the start
        actions = rig.frame(fid)
        for s in sends(actions):
            actions += rig.reply(s, present=False)
        fid += 1
    tr = rig.sched.tracks["t1"]
    assert tr.tracker.life.reference is None and tr.tracker.status == "lost"
    after, agreed_from = [], None
    for _ in range(4 * params.search_interval_frames):
        actions = rig.frame(fid)
        for s in sends(actions):
            reply = rig.answer(s, present=True)
            if s.request.refine_from is not None:  # a tracking request: the worker refines
                reply.refine_available, reply.refined_contour = True, 0.95
                truth = rig.obj.pose(s.request.frame_id)
                if tr.tracker.counters["recoveries"] and sum(1 for st, _ in after if st != "lost") >= 3:
                    reply.refined, agreed_from = truth.copy(), agreed_from or s.request.frame_id
                else:
                    reply.refined = truth.copy()
                    reply.refined[0, 3] += 0.3  # off the filter's pose: rejected
            actions += rig.sched.on_reply(s.track, s.request.request_id, reply)
        after += [(p.status, p.frame_id) for p in poses(actions)]
        fid += 1
    assert tr.tracker.counters["recoveries"] >= 1 and agreed_from is not None, after
    before = [st for st, f in after if f < agreed_from]
    assert "ok" not in before and {"initialising", "stale"} & set(before), after
    assert "ok" in [st for st, f in after if f >= agreed_from], after


@pytest.mark.parametrize("limit", [30, None])
def test_a_track_its_refinement_keeps_contradicting_is_given_up_after_doubt_lost_frames_and_searched(limit):
    """A track measured frame after frame above its thresholds but never confirmed (here: its refinement
    disagrees on every frame) stayed `stale` for good; a consumer saw a track that neither worked nor looked
    again (the two-host link cut in CI: 60 s of `stale` after the link came back). Now the doubt_lost_frames-th
    doubted frame in a row loses it and a global search follows at once; with the rule off (None) it stays
    `stale`, as before."""
    rig = Rig(params=FilterParams(doubt_lost_frames=limit))
    fid = rig.tracked(3)
    tr = rig.sched.tracks["t1"]
    statuses, searches = [], []
    for _ in range(40):
        actions = rig.frame(fid)
        for s in sends(actions):
            if s.request.support is None:
                searches.append(fid)
            reply = rig.answer(s, present=True)
            if s.request.refine_from is not None:  # the worker refines, always 0.3 m off the filter: rejected
                reply.refine_available, reply.refined_contour = True, 0.95
                reply.refined = rig.obj.pose(s.request.frame_id).copy()
                reply.refined[0, 3] += 0.3
            actions += rig.sched.on_reply(s.track, s.request.request_id, reply)
        statuses += [p.status for p in poses(actions)]
        fid += 1
    assert "ok" not in statuses, statuses
    if limit is None:
        assert set(statuses) == {"stale"} and not searches and tr.tracker.counters["doubt_losses"] == 0
        return
    assert statuses[:limit] == ["stale"] * limit, statuses  # the limit-th doubted frame's pose goes out stale ...
    assert statuses[limit] in ("lost", "initialising"), statuses  # ... and the track is lost after it
    assert searches and searches[0] == 3 + limit, (searches, statuses)  # searched on the next frame
    assert tr.tracker.counters["doubt_losses"] >= 1


@pytest.mark.parametrize("lockstep", [False, True])
def test_in_lockstep_a_search_frames_pose_goes_out_with_the_searchs_result(lockstep):
    """A lost track publishes its predicted pose of a frame it searches at once — unless the cameras are in
    lockstep: then that frame's pose goes out when the search's reply is in (the camera holds the next frame
    until then), so the frame a find lands on does not depend on how long the search took. Every frame gets
    exactly one pose either way."""
    params = FilterParams()
    rig = Rig(lockstep=lockstep)
    fid = rig.tracked(3)
    held = []  # (frame, poses published on the frame's arrival, poses after its search's reply)
    published: list[int] = []
    for _ in range(params.lost_after_frames + 2 * params.search_interval_frames + 2):  # the object is gone
        actions = rig.frame(fid)
        on_arrival = [p.frame_id for p in poses(actions)]
        after = []
        for snd in sends(actions):
            replied = rig.reply(snd, present=False)
            if snd.request.support is None:  # a global search
                after = [p.frame_id for p in poses(replied)]
                held.append((fid, on_arrival, after))
            actions += replied
        published += [p.frame_id for p in poses(actions)]
        fid += 1
    assert len(held) >= 2, held
    for frame, on_arrival, after in held[1:]:  # searches while lost (the first may come before a loss)
        if lockstep:
            assert on_arrival == [] and after == [frame], held
        else:
            assert on_arrival == [frame] and after == [], held
    assert sorted(published) == sorted(set(published)) and set(published) >= {h[0] for h in held}


def test_refinement_the_agreed_refined_pose_is_published_a_disagreeing_one_is_not():
    """refine_gate_d set: each tracking request asks to refine the chain's pose (the filter's estimate first); a
    refined pose near the filter's is published as the frame's pose and starts the next request; one 20 cm off
    is not, and the next request goes back to the filter's estimate."""
    from rbpose.common.geometry import quaternion_to_matrix

    rig = Rig()
    rig.start(params={"refine_gate_d": 0.5})
    (send,) = sends(rig.frame(0))
    assert send.request.refine_from is not None and send.request.refine_from.shape == (4, 4)
    truth = rig.obj.pose(0)
    reply = rig.answer(send)
    reply.refined, reply.refined_contour, reply.refine_available = truth.copy(), 0.95, True
    (pose,) = poses(rig.sched.on_reply(send.track, send.request.request_id, reply))
    assert np.allclose(pose.translation_m, truth[:3, 3]) and np.allclose(
        quaternion_to_matrix(pose.quaternion_wxyz), truth[:3, :3], atol=1e-9)
    assert pose.refined
    # with the contour's covariance (refinement.refined_covariance), not the particle cloud's
    from rbpose.filter_worker.refinement import refined_covariance

    tr = rig.sched.tracks["t1"]
    expected = refined_covariance(tr.tracker.estimate().covariance, truth, tr.tracker.K, tr.tracker.codebook,
                                  tr.tracker.params)
    assert np.allclose(pose.covariance[:3, :3], expected[:3, :3], rtol=1e-5, atol=1e-12)
    assert not np.allclose(pose.covariance[:3, :3], tr.tracker.estimate().covariance[:3, :3])
    (send,) = sends(rig.frame(1))
    assert np.allclose(send.request.refine_from, truth)  # the chain's pose, not the filter's
    reply = rig.answer(send)
    far = rig.obj.pose(1)
    far[0, 3] += 0.2
    reply.refined, reply.refined_contour, reply.refine_available = far, 0.95, True
    (pose,) = poses(rig.sched.on_reply(send.track, send.request.request_id, reply))
    assert np.linalg.norm(pose.translation_m - far[:3, 3]) > 0.1 and not pose.refined
    assert pose.status == "stale"  # the two measurements disagree: not `ok`
    assert rig.sched.tracks["t1"].refined.counts == {"agreed": 1, "disagreed": 1, "held": 0, "unrefined": 0}
    (send,) = sends(rig.frame(2))
    est = rig.sched.tracks["t1"].tracker.estimate().T_cam_obj
    assert np.allclose(send.request.refine_from, est)
    # a worker without the object's viewpoint model refines nothing: the filter's own status stands
    (pose,) = poses(rig.reply(send))
    assert pose.status == "ok" and not pose.refined
    (send,) = sends(rig.frame(3))
    reply = rig.answer(send)
    reply.refine_available = True  # asked and able, but it did not converge: a contradiction
    (pose,) = poses(rig.sched.on_reply(send.track, send.request.request_id, reply))
    assert pose.status == "stale"


def test_refinement_turned_off_asks_for_nothing():
    rig = Rig(params=FilterParams(refine_gate_d=None))
    rig.start()
    (send,) = sends(rig.frame(0))
    assert send.request.refine_from is None
    rig = Rig()
    rig.start()
    (send,) = sends(rig.frame(0))
    assert send.request.refine_from is not None  # on by default


def test_the_compute_budget_fits_the_round_trip_to_the_camera_period_and_says_so():
    """A worker computing 0.5 ms per RoI (crop + encode + compare) behind 10 ms of bus and queue, on a 30 Hz
    camera: 100 particles take 60 ms, so every other frame would be skipped; the budget brings the round trip
    under 0.8 × 33 ms. Each pose says the count it scored and the target; turned off, every frame scores 100."""
    for fraction in (0.8, None):
        rig = Rig(budget_fraction=fraction)
        rig.start()
        fid = 0
        (send,) = sends(rig.frame(fid))
        counts, published = [], []
        for _ in range(40):
            n = send.request.translations.shape[0]
            counts.append(n)
            rtt_s = 0.010 + 0.0005 * n
            rig.t += rtt_s
            for _ in range(int(rtt_s * 30)):  # the camera's frames meanwhile: latest wins
                fid += 1
                assert not sends(rig.frame(fid))
            actions = rig.reply(send, encode_ms=0.5 * n - 5.0)
            published += poses(actions)
            if not sends(actions):  # no frame waiting: the next one
                fid += 1
                actions = rig.frame(fid)
            (send,) = sends(actions)
        last = published[-1]
        if fraction is None:
            assert counts == [100] * len(counts) and last.n_particles == 100 and last.budget_ms == 0.0
            continue
        fit = int((0.8 / 30 - 0.010) / 0.0005)  # what fits the target: 33
        assert counts[:3] == [100, 75, 56] and counts[-10:] == [fit] * 10, counts  # one step at a time, then there
        assert last.n_particles == fit and last.budget_ms == pytest.approx(0.8 / 30 * 1e3, rel=0.02)
        truth = rig.obj.pose(last.frame_id)[:3, 3]
        assert last.status != "lost" and np.linalg.norm(last.translation_m - truth) < 0.03


def test_a_tracks_random_numbers_depend_on_the_seed_and_its_id_not_on_which_tracks_started_first():
    """Evaluation runs several scenes on one filter at once, and which track starts first depends on timing: a
    track's draws must not (else lockstep runs are not reproducible)."""
    alone, after_another, other_seed = Rig(seed=0), Rig(seed=0), Rig(seed=1)
    after_another.start("t0")
    after_another.frame(0)  # t0's tracker is made (and draws) first
    for rig in (alone, after_another, other_seed):
        rig.start("t1")
    first = {}
    for name, rig in (("alone", alone), ("after", after_another), ("other", other_seed)):
        (send,) = [s for s in sends(rig.frame(1)) if s.track == "t1"]
        first[name] = send.request.translations
    assert np.array_equal(first["alone"], first["after"])
    assert not np.array_equal(first["alone"], first["other"])


def test_box_starts_ask_for_the_surface_and_tracking_requests_do_not():
    """A box start's candidates may be moved onto the observed surface by the worker (docs/algorithm.md §18.5:
    the request says so; a frame without depth is scored as asked); tracking requests keep their particles."""
    rig = Rig()
    rig.start()
    (track,) = sends(rig.frame(0))
    assert not track.request.on_surface
    rig.reply(track)
    rig.sched.on_command(TrackCommand("reset", "t1", bbox=(300.0, 200.0, 60.0, 80.0), stamp_ns=6))
    rig.live()
    (box,) = sends(rig.frame(1))
    assert box.request.support is None and box.request.on_surface


def test_a_refined_pose_whose_range_is_too_vague_is_published_but_not_ok():
    """ok_max_range_sigma_d: the refined pose is still the frame's pose, but `stale` when its range σ is above
    that many diameters (here a bound no colour image meets; the default lets this scene's pose be `ok`)."""
    for bound, expected in ((1e-4, "stale"), (None, "ok")):
        rig = Rig()
        rig.start(params={"refine_gate_d": 0.5, "ok_max_range_sigma_d": bound})
        (send,) = sends(rig.frame(0))
        truth = rig.obj.pose(0)
        reply = rig.answer(send)
        reply.refined, reply.refined_contour, reply.refine_available = truth.copy(), 0.95, True
        (pose,) = poses(rig.sched.on_reply(send.track, send.request.request_id, reply))
        assert pose.refined and np.allclose(pose.translation_m, truth[:3, 3])
        assert pose.status == expected, (bound, pose.status)


def test_a_pose_another_rotation_explains_as_well_is_published_but_not_ok():
    """ok_max_ambiguity (docs/algorithm.md §10.2): an object whose 180° twin looks the same while its codebook
    does not say so, started from a box, keeps two equal rotation modes (ambiguity ~0.4-0.5): never `ok` under
    the default bound, `ok` with the rule off — and `ok` when its codebook states the symmetry (§10.3: the two
    modes are one pose). A plain object from the same box becomes `ok`."""
    flip = np.array([0.0, 0.0, 0.0, 1.0])  # wxyz: 180° about the object's z axis
    grid = grid_codebook().quaternions.astype(np.float64)
    twins = synthetic_codebook(quaternions=np.concatenate([grid, quaternion_multiply(grid, flip)]))
    stated = synthetic_codebook(quaternions=twins.quaternions)
    stated.symmetry = {"type": "discrete", "rotations": [np.diag([-1.0, -1.0, 1.0]).reshape(-1).tolist()]}
    default = FilterParams().ok_max_ambiguity
    for twin, bound, declared in ((True, default, False), (True, None, False), (False, default, False),
                                  (True, default, True)):
        rig = Rig(params=FilterParams(ok_max_ambiguity=bound))
        if twin:
            rig.sched.catalog.add(OBJ, stated if declared else twins)
            rig.model = SyntheticSimilarity(twins, K, symmetries=np.array([[1.0, 0.0, 0.0, 0.0], flip]))
        rig.start(bbox=box_around(rig.obj.pose(0), offset_px=(0, 0), scale=1.0))
        published = []
        for fid in range(15):
            rig.t += DT_NS / 1e9
            for send in sends(rig.frame(fid)):
                published += poses(rig.reply(send))
        statuses = [p.status for p in published[1:]]
        ambiguity = np.array([p.ambiguity for p in published[1:]])
        assert len(statuses) == 14
        if not twin or declared:
            assert np.median(ambiguity) < 0.05 and statuses.count("ok") >= 10, (statuses, ambiguity)
        elif bound is None:
            assert ambiguity.min() > 0.3 and statuses.count("ok") >= 10, (statuses, ambiguity)
        else:
            assert ambiguity.min() > 0.3 and "ok" not in statuses, (statuses, ambiguity)


def test_a_worker_too_slow_for_the_full_count_is_learned_from_late_replies_and_tracking_resumes():
    """A worker that needs 10 ms + 4 ms per RoI (100 particles: 410 ms, later than the 250 ms limit, every
    time) on a 30 Hz camera. Given-up requests used to teach the budget nothing: it kept asking for 100, every
    reply came late and every pose went out stale, for good (seen on a slow 2-core machine after a worker
    restart). Now a give-up says the round trip was at least that long, a late reply is still measured, and the
    count falls to what fits: measured poses again."""
    rig = Rig(reply_timeout_ms=250)
    rig.start()
    pending: list[tuple[float, SendScore]] = []  # (reply arrives at, request)
    statuses, counts = [], []
    for fid in range(150):
        t_frame = 100.0 + fid / 30.0

        def act(actions) -> None:
            nonlocal statuses
            statuses += [e.status for e in poses(actions)]
            for send in sends(actions):
                n = send.request.translations.shape[0]
                counts.append(n)
                pending.append((rig.t + 0.010 + 0.004 * n, send))

        while any(p[0] <= t_frame for p in pending):
            arrive, send = min((p for p in pending if p[0] <= t_frame), key=lambda p: p[0])
            pending.remove((arrive, send))
            rig.t = arrive
            act(rig.reply(send, encode_ms=4.0 * send.request.translations.shape[0]))
        rig.t = t_frame
        act(rig.frame(fid))
    assert counts[0] == 100 and counts[-1] == 25, counts  # down to the floor (25 RoIs: 110 ms, not late)
    tail = statuses[-20:]
    assert tail.count("ok") >= 10, tail  # measured again (13 of 20 here), not stale for good (0 before)
    assert rig.sched.counters["timeouts"] >= 1
