"""Results files (per-frame CSV, BOP CSV) and the metrics summary."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rbpose.common.geometry import axis_angle_to_matrix
from rbpose.evaluation import metrics
from rbpose.evaluation import results as r


def test_bop_csv_round_trip_and_format(tmp_path: Path) -> None:
    R = axis_angle_to_matrix(np.array([0.1, -0.2, 0.3]))
    ests = [
        r.BopEstimate(scene_id=48, im_id=1, obj_id=5, score=0.87, R=R, t_m=np.array([0.01, -0.02, 0.9]), time_s=0.033),
        r.BopEstimate(scene_id=48, im_id=2, obj_id=5, score=0.5, R=np.eye(3), t_m=np.array([0, 0, 1.0])),
    ]
    path = r.write_bop_csv(tmp_path / "sub" / "res_ycbv-test.csv", ests)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    cols = lines[2].split(",")
    assert cols[:4] == ["48", "2", "5", "0.5"]
    assert cols[4].split() == ["1", "0", "0", "0", "1", "0", "0", "0", "1"]  # row-major, space-separated
    assert [float(v) for v in cols[5].split()] == [0.0, 0.0, 1000.0]  # millimetres
    assert float(cols[6]) == -1.0
    back = r.read_bop_csv(path)
    assert len(back) == 2
    assert back[0].scene_id == 48 and back[0].im_id == 1 and back[0].obj_id == 5
    assert np.allclose(back[0].R, R, atol=1e-8)
    assert np.allclose(back[0].t_m, [0.01, -0.02, 0.9], atol=1e-9)
    assert back[0].time_s == pytest.approx(0.033)


def test_bop_csv_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="BOP results CSV not found"):
        r.read_bop_csv(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0 0 1 0 0 0,0 0 1,-1\n")
    with pytest.raises(r.ResultsFormatError, match="R has 8 values"):
        r.read_bop_csv(bad)
    bad.write_text("a,b\n")
    with pytest.raises(r.ResultsFormatError, match="header"):
        r.read_bop_csv(bad)
    with pytest.raises(r.ResultsFormatError, match="t_m"):
        r.BopEstimate(1, 1, 1, 1.0, np.eye(3), np.array([0.0, np.nan, 1.0]))


def test_frame_errors_csv_round_trip(tmp_path: Path) -> None:
    errs = metrics.PoseErrors(add_m=0.01, adds_m=0.005, rotation_error_deg=3.5, translation_error_m=0.008, mssd_m=0.02)
    recs = [
        r.FrameRecord.from_errors(
            "006_mustard_bottle", 0, errs, diameter_m=0.2, time_s=0.0, status="tracking", confidence=0.9
        ),
        r.FrameRecord.missing("024_bowl", 1, diameter_m=0.16, symmetric=True, status="lost"),
    ]
    path = r.write_frame_errors_csv(tmp_path / "errors.csv", recs)
    back = r.read_frame_errors_csv(path)
    assert len(back) == 2
    for got, want in zip(back, recs, strict=True):
        for field in dataclasses.fields(r.FrameRecord):
            g, w = getattr(got, field.name), getattr(want, field.name)
            assert g == w or (isinstance(w, float) and math.isnan(w) and math.isnan(g)), field.name
    assert back[1].symmetric is True and back[1].status == "lost" and math.isinf(back[1].add_m)
    with pytest.raises(FileNotFoundError):
        r.read_frame_errors_csv(tmp_path / "nope.csv")


def test_frame_errors_of_older_runs_read_without_the_later_columns(tmp_path: Path) -> None:
    errs = metrics.PoseErrors(add_m=0.01, adds_m=0.005, rotation_error_deg=3.5, translation_error_m=0.008)
    rec = r.FrameRecord.from_errors("006_mustard_bottle", 0, errs, diameter_m=0.2, status="ok", refined=True)
    path = r.write_frame_errors_csv(tmp_path / "errors.csv", [rec])
    assert r.read_frame_errors_csv(path)[0].refined is True
    lines = path.read_text().splitlines()
    col = lines[0].split(",").index("refined")
    old = "\n".join(",".join(v for i, v in enumerate(line.split(",")) if i != col) for line in lines)
    path.write_text(old + "\n")  # a file written before the column existed
    assert r.read_frame_errors_csv(path)[0].refined is False
    path.write_text(old.replace("status", "state", 1) + "\n")
    with pytest.raises(r.ResultsFormatError, match="header"):
        r.read_frame_errors_csv(path)


def _rec(
    obj: str,
    frame: int,
    add: float,
    adds: float,
    rot: float,
    trans: float,
    diameter: float = 0.1,
    symmetric: bool = False,
) -> r.FrameRecord:
    return r.FrameRecord(obj, frame, add, adds, rot, trans, diameter, symmetric)


def test_summarise_hand_computed() -> None:
    recs = [
        _rec("a", 0, 0.0, 0.0, 1.0, 0.001),
        _rec("a", 1, 0.2, 0.005, 3.0, 0.003),
        _rec("b", 0, 0.05, 0.0, 10.0, 0.02, diameter=1.0, symmetric=True),
        r.FrameRecord.missing("b", 1, diameter_m=1.0, symmetric=True),
    ]
    s = r.summarise(recs)
    json.dumps(s, allow_nan=False)  # JSON-ready: no NaN / inf
    a, b, all_ = s["objects"]["a"], s["objects"]["b"], s["all"]
    assert a["frames"] == 2 and b["frames"] == 2 and all_["frames"] == 4
    assert b["frames_without_estimate"] == 1
    assert a["add_auc"] == pytest.approx(metrics.auc_ycb([0.0, 0.2]))
    assert a["add_auc"] == pytest.approx(50.0)
    assert a["add_01d"] == pytest.approx(50.0)  # 0.0 < 0.01, 0.2 is not
    assert a["adds_01d"] == pytest.approx(100.0)
    assert b["add_01d"] == pytest.approx(50.0)  # 0.05 < 0.1 · 1.0; the missing frame fails
    assert b["add_or_adds_auc"] == pytest.approx(b["adds_auc"])  # b is symmetric: ADD-S
    assert a["add_or_adds_auc"] == pytest.approx(a["add_auc"])
    assert a["rotation_error_deg_mean"] == pytest.approx(2.0) and a["rotation_error_deg_median"] == 2.0
    assert b["translation_error_m_mean"] == pytest.approx(0.02)  # the missing frame has no error statistic
    assert all_["add_auc"] == pytest.approx(metrics.auc_ycb([0.0, 0.2, 0.05, math.inf]))
    assert s["mean_over_objects"]["add_auc"] == pytest.approx((a["add_auc"] + b["add_auc"]) / 2)
    assert s["auc_max_threshold_m"] == 0.1


def test_summarise_empty_and_bad_items() -> None:
    s = r.summarise([])
    assert s["objects"] == {} and s["all"]["frames"] == 0 and s["all"]["add_auc"] is None
    json.dumps(s, allow_nan=False)
    with pytest.raises(r.ResultsFormatError, match="FrameRecord"):
        r.summarise([{"add_m": 0.1}])  # type: ignore[list-item]
