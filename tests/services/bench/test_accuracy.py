"""Accuracy regression test of the shipped models: `rbpose bench accuracy` in a reduced form (two kinds of hard
scene, one seed, 30 frames, lockstep) through the real services, with bars on ADD-S AUC far below what the
shipped models measure, so that it fails when tracking accuracy collapses.

It does fail then: run with ``RBPOSE_MODELS`` pointing at copies of the 006_mustard_bottle and 035_power_drill
model folders whose encoders were re-initialised (the architecture's default init, ``encoder_sha256`` updated)
and whose codebooks were rebuilt with ``rbpose codebook``, it measured ADD-S AUC 23.4 (plain) and 23.6 (fast)
and failed on the first bar.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# Bars on ADD-S AUC (0-100). The shipped models measured plain 93.7 and fast 86.8 in these scenes (seed 0 of each
# kind, 30 frames, lockstep, 2-core AMD EPYC without AMX); the bars sit 30+ points below. A pose frozen at the first
# frame scores 91.0 in the slow plain scene but 17.6 in the fast one, so the plain bar catches a track that drifts
# off and the fast one a track that does not follow (checked below against the scenes' own ground truth).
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
