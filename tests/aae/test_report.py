"""Report figures and the aae commands (rbpose codebook / model report / bench encoder) on the tiny model."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from rbpose.aae.codebook import RotationCodebook
from rbpose.aae.report import confidence_calibration, rotation_errors_deg
from rbpose.common.geometry import axis_angle_to_matrix, random_rotations
from rbpose.services.cli import main as rbpose_main


def test_rotation_errors_ignore_the_symmetry_axis_only():
    R = random_rotations(20, np.random.default_rng(0))
    spin = axis_angle_to_matrix(np.array([0.0, 0.0, 1.3]))  # about the object's z axis
    tilt = axis_angle_to_matrix(np.array([0.3, 0.0, 0.0]))
    sym = {"type": "continuous", "axis": [0.0, 0.0, 1.0]}
    assert np.allclose(rotation_errors_deg(R @ spin, R, sym), 0.0, atol=1e-5)
    assert np.allclose(rotation_errors_deg(R @ spin, R), np.degrees(1.3))
    assert np.allclose(rotation_errors_deg(R @ tilt, R, sym), np.degrees(0.3), atol=1e-5)


def test_codebook_command_rebuilds_with_another_spacing(tmp_path, tiny_run, capsys):
    _, result = tiny_run
    folder = tmp_path / "m"
    shutil.copytree(result.out_dir, folder, ignore=shutil.ignore_patterns("cache", "checkpoint.pt"))
    assert rbpose_main(["codebook", "--model", str(folder), "--spacing", "40", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    cb = RotationCodebook.load(folder)
    assert out["size"] == cb.size and cb.spacing_deg == 40.0 and cb.size < 400


def test_model_report_command(tmp_path, tiny_run, capsys):
    _, result = tiny_run
    png = tmp_path / "r.png"
    rc = rbpose_main(["model", "report", str(result.out_dir), "--queries", "20", "--depth-rotations", "3",
                      "--png", str(png)])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert png.is_file() and png.stat().st_size > 10_000
    for key in ("clean", "augmented", "grid_floor"):
        assert 0.0 <= rep["retrieval"][key]["median_deg"] <= 180.0
    d = rep["depth_cue"]
    assert len(d["crop_scales"]) == len(d["mean_best_similarity"]) == 15 and 0.7 <= d["peak_scale"] <= 1.4
    assert rep["throughput"]["batch100_rois_per_s"] > 0 and set(rep["bars"]) >= {"depth_peak_within_5pct"}
    c = rep["confidence"]
    assert -1.01 <= c["threshold"] <= 1.01 and 0.0 <= c["recall"] <= 1.0  # bf16 cosines may pass 1 slightly
    assert set(c["negatives"]) == {"off_target", "background"}


def test_confidence_calibration_bounds_the_false_rate():
    rng = np.random.default_rng(0)
    negative, positive = rng.uniform(0.2, 0.8, 10_000), rng.uniform(0.7, 1.0, 1000)
    c = confidence_calibration(positive, negative, false_rate=0.05)
    assert np.mean(negative >= c["threshold"]) == pytest.approx(0.05, abs=2e-3)
    assert c["threshold"] == pytest.approx(0.77, abs=0.01)
    assert c["recall"] == pytest.approx(np.mean(positive >= c["threshold"]))


def test_bench_encoder_prints_json(capsys):
    assert rbpose_main(["bench", "encoder", "--profiles", "fast", "--batch", "1", "8", "--seconds", "0.05",
                        "--threads", "1"]) == 0
    rep = json.loads(capsys.readouterr().out)
    case = rep["cases"][0]
    assert rep["bench"] == "encoder" and case["profile"] == "fast" and case["batch8_rois_per_s"] > 0


def test_train_command_errors_are_clear(tiny_run, box_mesh_file, capsys):
    _, result = tiny_run
    # an existing checkpoint is never overwritten silently
    assert rbpose_main(["train", "--mesh", str(box_mesh_file), "--out", str(result.out_dir)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert rbpose_main(["train", "--object", "no_such_object", "--out", str(result.out_dir / "x")]) == 2
    assert "unknown object" in capsys.readouterr().err
    assert not (result.out_dir / "x").exists()
