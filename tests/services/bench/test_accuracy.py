"""Accuracy regression test of the shipped models: `rbpose bench accuracy` in a reduced form (two kinds of hard
scene, one seed, 30 frames, lockstep) through the real services, with bars on ADD-S AUC far below what the
shipped models measure, so that it fails when tracking accuracy collapses.

It does fail then: run with ``RBPOSE_MODELS`` pointing at copies of the 006_mustard_bottle and 035_power_drill
model folders whose encoders were re-initialised (the architecture's default init, ``encoder_sha256`` updated)
and whose codebooks were rebuilt with ``rbpose codebook``, it measured ADD-S AUC 23.4 (plain) and 23.6 (fast), and
36.8 / 19.8 in a second run on a later working tree, and failed on the first bar both times.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# Bars on ADD-S AUC (0-100). The shipped models measured plain 93.7 / 95.8 and fast 86.8 / 78.5 in these scenes in
# two runs (seed 0 of each kind, 30 frames, lockstep, 2-core AMD EPYC without AMX); the bars sit 28+ points below.
# A pose frozen at the first frame scores 91.0 in the slow plain scene but 17.6 in the fast one, so the plain bar
# catches a track that drifts off and the fast one a track that does not follow (checked below against the scenes'
# own ground truth).
BARS_ADDS_AUC = {"plain": 60.0, "fast": 50.0}
FRAMES = 30


def frozen_adds_auc(dataset: Path, scene_id: int = 0) -> float:
    """ADD-S AUC of an estimate that never moves from the first frame's true pose."""
    from rbpose.evaluation import metrics
    from rbpose.scene.bop import BopDataset

    ds = BopDataset(dataset)
    scene = ds.scene(scene_id)
    first = scene.ground_truth(scene.image_ids[0])[0]
    points, T0 = ds.model_points(first.obj_id), first.T_cam_obj
    errors = [metrics.adds_error(points, T0[:3, :3], T0[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3])
              for im in scene.image_ids for g in scene.ground_truth(im) if g.obj_id == first.obj_id]
    return metrics.auc_ycb(errors)


@pytest.mark.slow
def test_shipped_models_keep_their_accuracy_on_hard_scenes(tmp_path: Path) -> None:
    out, md = tmp_path / "report.json", tmp_path / "RESULTS.md"
    md.write_text("# Results\n")
    env = dict(os.environ, PYOPENGL_PLATFORM="egl", OMP_WAIT_POLICY="PASSIVE")
    r = subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "bench", "accuracy", "--kinds", ",".join(BARS_ADDS_AUC),
         "--seeds", "1", "--frames", str(FRAMES), "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "runs"),
         "--json-out", str(out), "--results-md", str(md), "--quiet"],
        capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads(r.stdout)
    assert report == json.loads(out.read_text())
    assert set(report["kinds"]) == set(BARS_ADDS_AUC) and report["fps"] == 0
    for kind in report["kinds"].values():
        (scene,) = kind["scenes"]
        assert scene["frames"] == FRAMES and sum(scene["statuses"].values()) == FRAMES
        assert 0.0 <= scene["confidently_wrong_rate"] <= scene["wrong_rate"] <= 1.0
    assert report["pooled"]["frames"] == FRAMES * len(BARS_ADDS_AUC)
    text = md.read_text()
    assert text.startswith("# Results\n") and "| **pooled** |" in text and "AMX" in text
    # the fast scene must be one where standing still fails (else its bar would prove nothing)
    assert frozen_adds_auc(Path(report["families"]["fast"]["dataset"])) < BARS_ADDS_AUC["fast"] - 20
    measured = {name: kind["summary"]["adds_auc"] for name, kind in report["kinds"].items()}
    for name, bar in BARS_ADDS_AUC.items():
        assert measured[name] >= bar, f"{name}: ADD-S AUC {measured[name]} below the bar {bar} (all: {measured})"


@pytest.mark.slow
def test_rgbd_tracking_keeps_its_accuracy_with_a_noisy_stereo_sensor(tmp_path: Path) -> None:
    """The same reduced benchmark with depth through the whole chain (camera `--depth --depth-noise stereo` →
    GPU worker depth scores → filter), with the RGB bars: the poses say how well they agree with the depth
    (PoseEstimate.depth_agreement), and a right track agrees well."""
    env = dict(os.environ, PYOPENGL_PLATFORM="egl", OMP_WAIT_POLICY="PASSIVE")
    r = subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "bench", "accuracy", "--kinds", ",".join(BARS_ADDS_AUC),
         "--seeds", "1", "--frames", str(FRAMES), "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "runs"),
         "--depth", "--depth-noise", "stereo", "--quiet"],
        capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads(r.stdout)
    assert report["depth"] == "stereo"
    measured = {name: kind["summary"]["adds_auc"] for name, kind in report["kinds"].items()}
    for name, bar in BARS_ADDS_AUC.items():
        assert measured[name] >= bar, f"{name}: ADD-S AUC {measured[name]} below the bar {bar} (all: {measured})"
    agreement = [json.loads(line).get("depth_agreement", -1.0)
                 for f in (tmp_path / "runs").glob("*/recording/poses.jsonl") for line in f.open()]
    assert len(agreement) >= FRAMES * len(BARS_ADDS_AUC) - 2
    assert sum(a > 0.5 for a in agreement) >= 0.8 * len(agreement), sorted(agreement)[:10]


def _row(kind: str, errors: list[float], status: list[str], visib: list[float], seed: int = 1,
         nees: list[float] | None = None) -> dict:
    """A scene row as score_family makes it (diameter 0.2 m: wrong above 2 cm); ``nees`` of its `ok` frames."""
    from rbpose.evaluation import metrics
    from rbpose.evaluation.failures import failure_summary

    fail = failure_summary(status, errors, visib, 0.2, fps=30.0)
    return {"kind": kind, "scene": 0, "seed": seed, "object": "o", "symmetric": False, "diameter_m": 0.2,
            "frames": len(errors), "add_auc": metrics.auc_ycb(errors), "adds_auc": metrics.auc_ycb(errors),
            "add_or_adds_01d": metrics.accuracy_below(errors, 0.02), "min_visib_fract": min(visib),
            "statuses": {s: status.count(s) for s in set(status)}, "passes": [], "jump": None, **fail,
            "_err": errors, "_add": errors, "_adds": errors, "_nees_ok": nees or []}


def test_pooled_figures_and_markdown_section() -> None:
    from rbpose.common.machine import machine_info
    from rbpose.evaluation import metrics
    from rbpose.services.bench.accuracy import markdown_section, summarise_rows

    a = _row("plain", [0.01] * 20, ["ok"] * 20, [1.0] * 20, nees=[0.5] * 9 + [3.0] * 9 + [9.0, float("nan")])
    # hidden for 5 frames, back ok and right 3 frames after it is visible again; ok but wrong for 10 frames later
    err_b = [0.01] * 5 + [0.05] * 8 + [0.01] * 7 + [0.05] * 10
    st_b = ["ok"] * 5 + ["lost"] * 8 + ["ok"] * 17
    b = _row("hidden_jump", err_b, st_b, [1.0] * 5 + [0.0] * 5 + [1.0] * 20, seed=2)
    p = summarise_rows([a, b], lost_within=30)
    assert p["frames"] == 50 and p["runs"] == 2
    assert p["adds_auc"] == round(metrics.auc_ycb([0.01] * 20 + err_b), 2)
    assert p["confidently_wrong_rate"] == round(10 / 50, 4)  # only b's last 10 frames: ok while wrong
    assert p["confidently_grossly_wrong_rate"] == 0.0  # 5 cm is not half the diameter
    assert p["occlusions"] == 1 and p["reacquisition_s"] == [0.1] and p["reacquired_within_1s"] == 1.0
    assert p["slide_offs"] == 1 and p["frames_to_lost"] == [None] and p["lost_within_rate"] == 0.0
    # 19 finite values (the NaN: no covariance): median 3.0 (the 10th), 18 of 19 inside the 95 % ellipsoid
    assert p["ok_nees_median"] == 3.0 and p["ok_within_95"] == round(18 / 19, 3)
    assert p["ok_rotation_nees_median"] is None  # no rotation values in these rows
    report = {"command": "rbpose bench accuracy", "date": "today", "fps": 0.0, "frames": 20, "seeds": 1,
              "particles": 100, "lost_within": 30, "models": None, "machine": machine_info(),
              "git": {"revision": "abc", "dirty": False}, "wall_s": 60.0, "generation_s": 10.0, "evaluation_s": 50.0,
              "kinds": {k: {"object": "o", "description": f"{k} scenes", "summary": summarise_rows([r], 30),
                            "scenes": [r]} for k, r in (("plain", a), ("hidden_jump", b))},
              "pooled": p, "families": {"f": {"description": "d", "objects": ["o"]}}}
    md = markdown_section(report)
    assert "lockstep" in md and "git abc;" in md and "| **pooled** |" in md
    assert "| hidden_jump | o | hidden_jump scenes |" in md and "100 % (0.10 s)" in md and "0 % of 1 (1 never)" in md
    assert "| 3.00, 95 % · – |" in md  # the pooled covariance cell: translation, rotation
    assert isinstance(report["machine"]["amx"], bool) and report["machine"]["cores"] >= 1


def test_a_bad_filter_parameter_is_refused_before_any_scene_is_generated(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    r = subprocess.run([sys.executable, "-m", "rbpose.services.cli", "bench", "accuracy", "--kinds", "plain",
                        "--seeds", "1", "--frames", "2", "--cache", str(cache), "--out", str(tmp_path / "out"),
                        "--param", "no_such_param=1", "--quiet"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "no_such_param" in r.stderr and "--param" in r.stderr, r.stderr[-1500:]
    assert not cache.exists() or not any(cache.iterdir())
