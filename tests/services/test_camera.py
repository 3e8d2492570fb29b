"""``rbpose camera --source mcap``: a recording goes out with its frame ids, pixels, depth, ground truth and the
recorded intervals between capture stamps (a real camera process, a real loopback bus, a real MCAP file)."""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np
import pytest
from busutil import hub_config, wait_until

from rbpose.common.bus import FifoSubscriber, session
from rbpose.proto import Frame, GroundTruth, ObjectPose, keys
from rbpose.services import camera
from rbpose.services.tools.record import McapRecorder

K = np.array([[300.0, 0.0, 16.0], [0.0, 300.0, 12.0], [0.0, 0.0, 1.0]])
STEP_NS = 50_000_000


def _recording(path, first_id: int = 7, n: int = 5, smooth: bool = False) -> list[Frame]:
    """An MCAP file of ``n`` random frames with depth (random per pixel, or a smooth ramp) and ground truth."""
    rng = np.random.default_rng(1)
    ramp = np.linspace(0.6, 0.9, 32, dtype=np.float32)[None].repeat(24, 0)
    frames = []
    with McapRecorder(path) as rec:
        for i in range(n):
            fid, stamp = first_id + i, 1_700_000_000_000_000_000 + i * STEP_NS + (i == 3) * 1234
            f = Frame.from_rgb("cam0", fid, stamp, K, rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                               depth=ramp + 0.01 * i if smooth else rng.uniform(0.4, 1.0, (24, 32)).astype(np.float32))
            rec.add(keys.frame("cam0"), f.encode())
            rec.add(keys.ground_truth("cam0"), GroundTruth("cam0", fid, stamp, [
                ObjectPose("obj", np.array([1.0, 0, 0, 0]), np.array([0.0, 0.0, 0.5 + 0.01 * i]), 1.0)]).encode())
            frames.append(f)
    return frames


def test_mcap_source_replays_ids_pixels_depth_ground_truth_and_intervals(tmp_path, endpoint, bus_env):
    path = tmp_path / "rec.mcap"
    recorded = _recording(path)
    with session(hub_config(endpoint)) as s:
        frames = FifoSubscriber(s, keys.frame("camX"))
        gts = FifoSubscriber(s, keys.ground_truth("camX"))
        proc = subprocess.run(
            [sys.executable, "-m", "rbpose.services.cli", "camera", "--source", "mcap", "--path", str(path),
             "--camera", "camX", "--depth", "--wait-subscribers", "20"],
            env=bus_env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-3000:]
        got: list[Frame] = []
        truth: list[GroundTruth] = []
        wait_until(lambda: frames.queue.qsize() >= len(recorded) and gts.queue.qsize() >= len(recorded), 10)
        while (it := frames.get(timeout=0)) is not None:
            got.append(Frame.decode(it[1]))
        while (it := gts.get(timeout=0)) is not None:
            truth.append(GroundTruth.decode(it[1]))
    assert [f.frame_id for f in got] == [f.frame_id for f in recorded] == [7, 8, 9, 10, 11]
    assert all(f.camera == "camX" for f in got)
    shift = {g.stamp_ns - r.stamp_ns for g, r in zip(got, recorded, strict=True)}
    assert len(shift) == 1, "every stamp is shifted by the same constant: the recorded intervals are kept"
    assert abs(got[0].stamp_ns - time.time_ns()) < 600e9, "stamped 'now', not in the recording's past"
    for g, r in zip(got, recorded, strict=True):
        assert np.array_equal(g.rgb(), r.rgb()) and np.array_equal(g.depth, r.depth) and np.array_equal(g.K, K)
    assert [t.frame_id for t in truth] == [7, 8, 9, 10, 11]
    assert [round(t.objects[0].translation_m[2], 6) for t in truth] == [0.5, 0.51, 0.52, 0.53, 0.54]
    assert {t.stamp_ns for t in truth} == {f.stamp_ns for f in got}


def test_recorded_timing_is_the_default_pace_of_an_mcap_source():
    parser = argparse.ArgumentParser()
    camera.add_arguments(parser)
    default = camera._pacer(parser.parse_args(["--source", "mcap", "--path", "x.mcap"]))
    assert default.recorded and default.period_s == 0
    now = [100.0]
    pacer = camera._Pacer(0.0, recorded=True, clock=lambda: now[0])  # a fake clock: no wall-clock timing here

    def frame(stamp_s: float) -> camera.CameraFrame:
        return camera.CameraFrame(np.zeros((2, 2, 3), np.uint8), K, stamp_ns=int(stamp_s * 1e9))

    assert pacer.delay(frame(1.0)) == 0
    now[0] += 0.1  # publishing took 0.1 s
    assert pacer.delay(frame(1.4)) == pytest.approx(0.3)  # the recorded 0.4 s interval, less that
    now[0] += 2.0  # running 1.7 s late: no burst to catch up, the next interval counts from now
    assert pacer.delay(frame(1.5)) == 0
    assert pacer.delay(frame(1.6)) == pytest.approx(0.1)
    assert pacer.delay(frame(60.0)) == pytest.approx(0.1 + 5.0)  # a gap in the recording is cut to 5 s
    assert camera._pacer(parser.parse_args(["--source", "mcap", "--path", "x", "--fps", "0"])).period_s == 0
    assert not camera._pacer(parser.parse_args(["--source", "mcap", "--path", "x", "--fps", "0"])).recorded
    assert camera._pacer(parser.parse_args(["--source", "synthetic"])).period_s == pytest.approx(1 / 30)


@pytest.mark.parametrize("extra, message", [((), "needs --path"), (("--path", "missing.mcap"), "not found")])
def test_mcap_source_errors_are_clear(tmp_path, extra, message):
    proc = subprocess.run([sys.executable, "-m", "rbpose.services.cli", "camera", "--source", "mcap", *extra],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]


def _stamps(endpoint: str, bus_env: dict, extra: list[str], n: int = 6, least: int | None = None) -> list[int]:
    """Stamps of the frames a camera process published (all ``n``, or at least ``least`` of them)."""
    with session(hub_config(endpoint)) as s:
        frames = FifoSubscriber(s, keys.frame("camL"))
        proc = subprocess.run(
            [sys.executable, "-m", "rbpose.services.cli", "camera", "--source", "synthetic", "--frames", str(n),
             "--width", "160", "--height", "120", "--camera", "camL", "--wait-subscribers", "20", *extra],
            env=bus_env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-3000:]
        wait_until(lambda: frames.queue.qsize() >= (n if least is None else least), 10)
        got = []
        while (it := frames.get(timeout=0.2)) is not None:
            got.append(Frame.decode(it[1]).stamp_ns)
        return got


def test_lockstep_frames_carry_the_scenes_time_not_the_machines(endpoint, bus_env):
    """In lockstep a frame waits for its poses as long as the machine takes; its stamp must still say when the
    scene captured it (the filter's time step is the stamp difference), so stamps advance by exactly 1 / fps."""
    stamps = _stamps(endpoint, bus_env, ["--fps", "15", "--lockstep", "0.3"])  # no track: each waits 0.3 s
    assert len(stamps) == 6 and set(np.diff(stamps)) <= {66_666_666, 66_666_667}, np.diff(stamps)
    assert abs(stamps[0] - time.time_ns()) < 600e9
    assert set(np.diff(_stamps(endpoint, bus_env, ["--fps", "0", "--lockstep", "0.3", "--stamp-fps", "40"]))) == {
        25_000_000}
    # paced in real time: stamped at publication (wall clock), so not all on the 30 Hz grid to the nanosecond
    # (a frame published before the subscription reached the camera may be missed: at least three)
    paced = np.diff(_stamps(endpoint, bus_env, ["--fps", "30"], n=10, least=3))
    assert len(paced) >= 2 and not set(paced) <= {33_333_333, 33_333_334}, paced


def test_a_bad_stamp_rate_is_a_clear_error(bus_env):
    proc = subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "camera", "--source", "synthetic", "--frames", "2",
         "--lockstep", "1", "--stamp-fps", "nan"], env=bus_env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "--stamp-fps must be a positive number" in proc.stderr, proc.stderr[-2000:]


def test_a_stereo_sensors_errors_are_added_to_the_depth_when_asked(tmp_path, endpoint, bus_env):
    """``--depth-noise stereo``: the published depth is the source's with a stereo camera's errors (1 mm steps,
    noise, holes), the same in two runs with the same seed; without it the depth goes out as recorded."""
    path = tmp_path / "rec.mcap"
    recorded = _recording(path, smooth=True)

    def depths(extra: list[str]) -> list[np.ndarray]:
        with session(hub_config(endpoint)) as s:
            frames = FifoSubscriber(s, keys.frame("camN"))
            proc = subprocess.run(
                [sys.executable, "-m", "rbpose.services.cli", "camera", "--source", "mcap", "--path", str(path),
                 "--camera", "camN", "--depth", "--wait-subscribers", "20", *extra],
                env=bus_env, capture_output=True, text=True, timeout=120)
            assert proc.returncode == 0, proc.stderr[-3000:]
            wait_until(lambda: frames.queue.qsize() >= len(recorded), 10, what="every frame")
            out = []
            while (it := frames.get(timeout=0)) is not None:
                out.append(Frame.decode(it[1]).depth)
        return out

    plain = depths([])
    noisy = depths(["--depth-noise", "stereo", "--seed", "3"])
    again = depths(["--depth-noise", "stereo", "--seed", "3"])
    assert all(np.array_equal(p, r.depth) for p, r in zip(plain, recorded, strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(noisy, again, strict=True))
    for n, r in zip(noisy, recorded, strict=True):
        have = n > 0
        assert have.mean() > 0.9 and not np.array_equal(n, r.depth)
        assert np.allclose(n[have] * 1000, np.round(n[have] * 1000), atol=1e-2)
        assert np.abs(n[have] - r.depth[have]).max() < 0.03
