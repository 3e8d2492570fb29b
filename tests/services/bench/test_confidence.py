"""``rbpose bench confidence`` on a hand-made bench-accuracy run: the threshold chosen on the calibration scenes
and the figures re-reported on the check scenes."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rbpose.services.bench.confidence import (
    choose_margin,
    choose_threshold,
    figures,
    load_frames,
    ok_at_margin,
    ok_at_threshold,
)

HEADER = ["object_name", "frame", "add_m", "adds_m", "rotation_error_deg", "translation_error_m", "diameter_m",
          "symmetric", "time_s", "status", "confidence", "mssd_m", "mspd_px"]


def _write_run(root: Path) -> None:
    """Two families, three scenes each. Right frames (0.02 d) score 0.95-0.99, grossly wrong ones (2 d) 0.90-0.93
    while still reported ok, a few stale frames at 0.80."""
    rng = np.random.default_rng(0)
    for family in ("plain", "passes"):
        for scene in range(3):
            d = root / family / f"scene_{scene:06d}"
            d.mkdir(parents=True)
            with (d / "frame_errors.csv").open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(HEADER)
                for frame in range(100):
                    kind = frame % 10
                    gross = kind in (4, 5, 6)  # the first frame of a track is right: it sets the level
                    err = 2.0 * 0.2 if gross else 0.02 * 0.2
                    conf = rng.uniform(0.90, 0.93) if gross else rng.uniform(0.95, 0.99)
                    status = "stale" if kind == 9 else "ok"
                    w.writerow(["obj", frame, err, err, 5.0, err, 0.2, 0, "nan", status,
                                0.80 if kind == 9 else conf, "nan", "nan"])


def test_the_lowest_threshold_that_meets_the_target_is_chosen(tmp_path):
    _write_run(tmp_path)
    frames = load_frames(tmp_path)
    assert len(frames["ok"]) == 600
    before = figures(frames, frames["ok"], 0.1, 0.5)
    assert before["ok_while_grossly_wrong"] == pytest.approx(0.3) and before["ok"] == pytest.approx(0.9)
    grid = np.round(np.arange(0.85, 0.99, 0.005), 4)
    tau = choose_threshold(frames, grid, 0.01, 0.1, 0.5)
    assert 0.925 <= tau <= 0.95
    after = figures(frames, ok_at_threshold(frames, tau), 0.1, 0.5)
    assert after["ok_while_grossly_wrong"] <= 0.01 and after["ok_of_right_frames"] > 0.85
    assert choose_threshold(frames, np.array([0.85, 0.9]), 0.01, 0.1, 0.5) is None


def test_the_command_chooses_on_some_seeds_and_checks_on_the_others(tmp_path):
    _write_run(tmp_path / "run")
    r = subprocess.run([sys.executable, "-m", "rbpose.services.cli", "bench", "confidence", "--run",
                        str(tmp_path / "run"), "--calibrate-scenes", "0,1"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(r.stdout)
    assert rep["calibrate_scenes"] == [0, 1] and rep["check_scenes"] == [2]
    assert rep["as_run"]["check"]["frames"] == 200 and rep["chosen"]["check"]["ok_while_grossly_wrong"] <= 0.01
    assert rep["check_per_object"]["obj"]["before"]["ok"] > rep["check_per_object"]["obj"]["after"]["ok"]
    assert set(rep["chosen"]["check_per_kind"]) == {"plain", "passes"}
    assert rep["chosen_margin_rule"]["margin"] > 0 and rep["margin_rule"]["check"]["frames"] == 200


def _write_slides(root: Path) -> None:
    """Per scene, a bright track that slides off (right at 0.97, then grossly wrong at 0.91 while still
    reported ok) and a dim track right at 0.89 throughout: no one threshold serves both, a level relative to
    each track's own does."""
    rng = np.random.default_rng(1)
    for scene in range(3):
        d = root / "slides" / f"scene_{scene:06d}"
        d.mkdir(parents=True)
        with (d / "frame_errors.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(HEADER)
            for frame in range(100):
                slid = frame >= 60
                err = 2.0 * 0.2 if slid else 0.02 * 0.2
                conf = rng.uniform(0.90, 0.92) if slid else rng.uniform(0.965, 0.975)
                w.writerow(["bright", frame, err, err, 5.0, err, 0.2, 0, "nan", "ok", conf, "nan", "nan"])
                w.writerow(["dim", frame, 0.004, 0.004, 1.0, 0.004, 0.2, 0, "nan", "ok",
                            rng.uniform(0.885, 0.895), "nan", "nan"])


def test_a_level_relative_to_each_track_serves_a_bright_and_a_dim_scene(tmp_path):
    _write_slides(tmp_path)
    frames = load_frames(tmp_path)
    assert len(frames["ok"]) == 600 and len(set(frames["track"].tolist())) == 6
    dim = frames["object"] == "dim"
    # an absolute threshold that removes the slide removes the dim track too
    tau = choose_threshold(frames, np.round(np.arange(0.85, 0.99, 0.005), 4), 0.01, 0.1, 0.5)
    assert ok_at_threshold(frames, tau)[dim].mean() == 0.0
    rule = choose_margin(frames, np.round(np.arange(0.005, 0.06, 0.005), 4), [0.05], [0.0], 0.01, 0.1, 0.5)
    assert rule is not None and rule["margin"] >= 0.01
    too_wide = ok_at_margin(frames, 0.08, 0.05, 0.0)  # wide enough to follow the slide: it fails the target
    assert figures(frames, too_wide, 0.1, 0.5)["ok_while_grossly_wrong"] >= 0.19
    ok = ok_at_margin(frames, rule["margin"], rule["follow"], rule["decay"])
    assert ok[dim].mean() == 1.0
    fig = figures(frames, ok, 0.1, 0.5)
    assert fig["ok_while_grossly_wrong"] <= 0.01 and fig["ok_of_right_frames"] == 1.0


def test_a_folder_without_frame_errors_is_a_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rbpose.services.cli", "bench", "confidence", "--run", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "frame_errors.csv" in r.stderr
