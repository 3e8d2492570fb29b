"""``rbpose eval --per-frame``: a fresh track per annotated instance, the image held still for a few frames,
through the real services (GPU worker and filter worker processes over Zenoh on loopback), with the synthetic
twin; and the pure parts (the perturbation, the image subset)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from busutil import run_rbpose

from rbpose.common.geometry import rotation_angle_deg
from rbpose.services.tools.eval_still import chosen_images, perturbed_pose

OBJ_ID = 5  # 006_mustard_bottle in YCB-V numbering
STEPS = 4
TIMEOUT_S = 180.0  # per rbpose command


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bop") / "synth"
    r = run_rbpose("synth", "--objects", "006_mustard_bottle", "--frames", "12", "--width", "320", "--height", "240",
                   "--seed", "3", "--out", str(out), "--quiet", timeout=TIMEOUT_S)
    assert r.returncode == 0, r.stderr
    return out


def test_perturbed_pose_moves_and_turns_by_exactly_the_asked_amounts() -> None:
    rng = np.random.default_rng(1)
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.05, 0.9]
    for _ in range(20):
        P = perturbed_pose(T, rng, 0.02, 15.0)
        assert np.linalg.norm(P[:3, 3] - T[:3, 3]) == pytest.approx(0.02)
        assert float(rotation_angle_deg(P[:3, :3], T[:3, :3])) == pytest.approx(15.0, abs=1e-6)


def test_chosen_images_are_evenly_spaced_and_keep_both_ends() -> None:
    ids = list(range(3, 203))
    assert chosen_images(ids, None) == ids and chosen_images(ids, 500) == ids
    sub = chosen_images(ids, 5)
    assert sub[0] == 3 and sub[-1] == 202 and len(sub) == 5 and sub == sorted(sub)


def test_per_frame_mode_tracks_every_instance_on_its_own(dataset: Path, mustard_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "pf"
    r = run_rbpose("eval", "--dataset", str(dataset), "--model", f"{OBJ_ID}={mustard_model}", "--per-frame",
                   "--init", "perturbed", "--steps", str(STEPS), "--max-images", "3", "--twin", "--particles", "50",
                   "--out", str(out), "--json", timeout=TIMEOUT_S)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert json.loads(r.stdout)["gap"] == m["gap"]
    assert m["mode"] == "per-frame" and m["steps"] == STEPS and m["perturbation"] == {"cm": 2.0, "deg": 15.0}
    for kind in ("real", "synthetic"):
        final = m[kind]["final"]["objects"]["006_mustard_bottle"]
        assert final["frames"] == 3 and final["frames_without_estimate"] == 0  # one estimate per instance
        still = m[kind]["still"]["006_mustard_bottle"]
        assert still["instances"] == 3 and len(still["median_error_over_diameter_by_step"]) == STEPS
        assert 0.0 <= still["confidently_wrong_rate"] <= 1.0
        # Started 2 cm / 15° off on the image it is scored on: the estimates stay near the truth (an image,
        # camera or pose mix-up puts them a diameter or more away).
        assert still["median_error_over_diameter_by_step"][-1] < 0.5, still
    # every published pose is written with its error and its rotation posterior's ambiguity (0..1); the last
    # step's errors are the still-camera figure's
    rows = [json.loads(line) for line in (out / "real_poses.jsonl").read_text().splitlines()]
    assert len(rows) == 3 * STEPS and all(0.0 <= r["ambiguity"] <= 1.0 and r["error_d"] >= 0.0 for r in rows)
    last = [r["error_d"] for r in rows if r["step"] == STEPS - 1]
    assert np.median(last) == pytest.approx(m["real"]["still"]["006_mustard_bottle"][
        "median_error_over_diameter_by_step"][-1], abs=1e-3)
    g = m["gap"]["006_mustard_bottle"]
    assert g["gap"] == pytest.approx(g["real"] - g["synthetic"], abs=0.011)  # each figure rounded to 0.01
    assert (out / "convergence.png").stat().st_size > 1000
    # Each step waits for the last one's poses, so the services run in lockstep: every frame scores the asked
    # particles (no compute budget sized from the machine's speed) and the same command gives the same poses.
    assert {r["particles"] for r in rows} == {50}
    again = tmp_path / "again"
    r = run_rbpose("eval", "--dataset", str(dataset), "--model", f"{OBJ_ID}={mustard_model}", "--per-frame",
                   "--init", "perturbed", "--steps", str(STEPS), "--max-images", "3", "--particles", "50",
                   "--out", str(again), timeout=TIMEOUT_S)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (again / "real_poses.jsonl").read_text() == (out / "real_poses.jsonl").read_text()


def test_per_frame_flags_are_checked(dataset: Path, mustard_model: Path, tmp_path: Path) -> None:
    model = f"{OBJ_ID}={mustard_model}"
    r = run_rbpose("eval", "--dataset", str(dataset), "--model", model, "--init", "perturbed", "--out", str(tmp_path),
                       timeout=TIMEOUT_S)
    assert r.returncode == 2 and "--per-frame" in r.stderr and "Traceback" not in r.stderr
    r = run_rbpose("eval", "--dataset", str(dataset), "--model", model, "--per-frame", "--init", "first-pose",
                   "--out", str(tmp_path), timeout=TIMEOUT_S)
    assert r.returncode == 2 and "first-box" in r.stderr
    r = run_rbpose("eval", "--dataset", str(dataset), "--model", model, "--per-frame", "--init", "first-box",
                   "--steps", "0", "--out", str(tmp_path), timeout=TIMEOUT_S)
    assert r.returncode == 2 and "--steps" in r.stderr
