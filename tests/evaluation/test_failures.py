"""The figures of rbpose.evaluation.failures on hand-made frame sequences (diameter 0.2 m: wrong above 2 cm)."""

from __future__ import annotations

import math

import pytest

from rbpose.evaluation.failures import (
    confidently_wrong_rate,
    failure_summary,
    pooled_rate,
    reacquisitions,
    slide_offs,
    wrong_frames,
)

D = 0.2  # m: wrong above 0.02 m
OK, LOST, INIT, MISSING = "ok", "lost", "initialising", "missing"
R, W = 0.01, 0.05  # a right and a wrong error (m)


def test_wrong_frames_threshold_and_missing_estimates() -> None:
    assert wrong_frames([0.0199, 0.02, 0.0201, math.inf, math.nan], D).tolist() == [False, False, True, True, True]
    with pytest.raises(ValueError):
        wrong_frames([0.0], 0.0)


def test_confidently_wrong_counts_only_ok_frames_that_are_wrong() -> None:
    status = [OK, OK, OK, LOST, INIT, OK, MISSING, OK]
    error = [R, W, W, W, W, R, math.inf, W]
    assert confidently_wrong_rate(status, error, D) == pytest.approx(3 / 8)
    assert confidently_wrong_rate(status, error, D, fraction=0.5) == 0.0  # 5 cm is not half the diameter off
    assert confidently_wrong_rate([OK, OK, LOST], [0.11, 0.09, 0.2], D, fraction=0.5) == pytest.approx(1 / 3)
    assert confidently_wrong_rate([LOST] * 4, [W] * 4, D) == 0.0
    assert confidently_wrong_rate([], [], D) is None
    with pytest.raises(ValueError):
        confidently_wrong_rate([OK, OK], [R], D)


def test_reacquisition_from_half_visible_to_first_ok_and_right_frame() -> None:
    #        0    1    2    3    4    5    6    7    8    9
    visib = [1.0, 1.0, 0.0, 0.0, 0.3, 0.6, 1.0, 1.0, 1.0, 1.0]
    status = [OK, OK, LOST, LOST, LOST, LOST, INIT, OK, OK, OK]
    error = [R, R, W, W, W, W, R, W, R, R]  # frame 6 right but initialising, frame 7 ok but wrong
    (r,) = reacquisitions(status, error, visib, D, fps=10.0)
    assert (r.hidden_from, r.visible_from, r.reacquired_at, r.frames) == (2, 5, 8, 3)
    assert r.seconds == pytest.approx(0.3)


def test_reacquisition_at_once_never_and_leaking_frames() -> None:
    visib = [1.0, 0.0, 0.01, 0.0, 0.2, 0.0, 0.8, 1.0]  # a few leaking pixels and a partial view: one occlusion
    right_at_once = reacquisitions([OK] * 8, [R] * 8, visib, D, fps=30.0)
    assert [(r.hidden_from, r.visible_from, r.frames) for r in right_at_once] == [(1, 6, 0)]
    (never,) = reacquisitions([OK] * 8, [W] * 8, visib, D, fps=30.0)
    assert never.reacquired_at is None and never.seconds is None
    # two occlusions; the second one lasts to the end (never visible again)
    visib2 = [1.0, 0.0, 1.0, 1.0, 0.0, 0.0]
    rs = reacquisitions([OK] * 6, [R] * 6, visib2, D, fps=30.0)
    assert [(r.hidden_from, r.visible_from) for r in rs] == [(1, 2), (4, None)]
    assert reacquisitions([OK] * 3, [R] * 3, [1.0, 1.0, 1.0], D, fps=30.0) == []
    # a first frame already hidden starts no occlusion
    assert reacquisitions([OK] * 3, [R] * 3, [0.0, 1.0, 1.0], D, fps=30.0) == []


def test_slide_off_lost_after_some_frames_never_and_only_while_visible() -> None:
    n = 30
    visib = [1.0] * n
    error = [R] * 5 + [W] * 20 + [R] * 5  # wrong 5..24
    status = [OK] * 12 + [LOST] * 13 + [OK] * 5  # lost from 12
    (s,) = slide_offs(status, error, visib, D, min_frames=10)
    assert (s.start, s.end, s.lost_at, s.frames_to_lost, s.recovered) == (5, 25, 12, 7, True)
    # never lost, wrong to the end
    (s,) = slide_offs([OK] * n, [R] * 5 + [W] * 25, visib, D, min_frames=10)
    assert (s.start, s.end, s.lost_at, s.frames_to_lost, s.recovered) == (5, 30, None, None, False)
    # wrong for 9 frames only: no episode
    assert slide_offs([OK] * n, [R] * 5 + [W] * 9 + [R] * 16, visib, D, min_frames=10) == []
    # wrong while hidden, then 10 visible wrong frames: the episode starts when it is visible
    visib2 = [1.0] * 5 + [0.0] * 8 + [1.0] * 17
    (s,) = slide_offs([OK] * 5 + [LOST] * 25, [R] * 5 + [W] * 25, visib2, D, min_frames=10)
    assert (s.start, s.lost_at, s.frames_to_lost) == (13, 13, 0)
    # visible frames broken by a hidden one do not add up
    visib3 = [1.0] * 9 + [0.0] + [1.0] * 9 + [0.0] * 11
    assert slide_offs([OK] * n, [W] * n, visib3, D, min_frames=10) == []


def test_summary_and_pooled_rates() -> None:
    visib = [1.0] * 5 + [0.0] * 5 + [1.0] * 30
    status = [OK] * 5 + [LOST] * 5 + [LOST] * 3 + [OK] * 27
    error = [R] * 5 + [W] * 8 + [R] * 27
    s = failure_summary(status, error, visib, D, fps=30.0, lost_within=30)
    assert s["frames"] == 40 and s["confidently_wrong_rate"] == 0.0
    assert s["wrong_rate"] == pytest.approx(8 / 40)
    assert [r["frames"] for r in s["reacquisitions"]] == [3] and s["reacquired_within_1s"] == 1.0
    assert s["slide_offs"] == [] and s["lost_within_rate"] is None
    # a slow re-acquisition (> 1 s) and a slide-off never declared lost
    status = [OK] * 5 + [LOST] * 5 + [OK] * 30
    error = [R] * 5 + [W] * 35
    s = failure_summary(status, error, visib, D, fps=30.0)
    assert s["reacquired_within_1s"] == 0.0 and s["confidently_wrong_rate"] == pytest.approx(30 / 40)
    assert len(s["slide_offs"]) == 1 and s["lost_within_rate"] == 0.0
    assert pooled_rate([0.5, None, 0.0], [10, 5, 30]) == pytest.approx(5 / 40)
    assert pooled_rate([None], [3]) is None
