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


def test_the_twin_keeps_the_real_pixels_where_an_untracked_object_hides_a_tracked_one(tmp_path: Path) -> None:
    """Two annotated boxes, the untracked one in front of the left half of the tracked one: the twin renders the
    tracked box where it is visible and keeps the real image where the untracked box hides it (and over the
    untracked box itself); without the occluder's depth the whole tracked box would be drawn."""
    import trimesh

    from rbpose.scene.bop import BopFrame, BopGt
    from rbpose.scene.renderer import Renderer, RenderMesh
    from rbpose.services.tools.eval_still import occluder_mesh, twin_image

    tracked = trimesh.creation.box((0.1, 0.1, 0.1))
    tracked.visual.vertex_colors = np.tile([200, 40, 40, 255], (len(tracked.vertices), 1))
    front = trimesh.creation.box((0.06, 0.2, 0.02))
    models = tmp_path / "models"
    models.mkdir()
    (front.copy().apply_scale(1000.0)).export(models / "obj_000002.ply")  # BOP models are in mm

    class Dataset:  # the one method occluder_mesh uses, on a real PLY file
        def model_path(self, obj_id: int) -> Path:
            p = models / f"obj_{obj_id:06d}.ply"
            if not p.is_file():
                from rbpose.scene.bop import BopFormatError
                raise BopFormatError(str(p))
            return p

    K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    T_tracked, T_front = np.eye(4), np.eye(4)
    T_tracked[:3, 3] = [0.0, 0.0, 0.8]
    T_front[:3, 3] = [-0.03, 0.0, 0.5]  # nearer, covering the left part of the tracked box
    real = np.full((240, 320, 3), 7, np.uint8)
    frame = BopFrame(0, 0, real, None, K, [BopGt(1, "a", T_tracked), BopGt(2, None, T_front)])
    occluders = {2: occluder_mesh(Dataset(), 2), 3: occluder_mesh(Dataset(), 3)}
    assert occluders[3] is None  # no model: left real, occludes nothing
    r = Renderer(320, 240)
    try:
        mesh = {1: RenderMesh.from_trimesh(tracked, "tracked")}
        objects = [(1, T_tracked), (2, T_front), (3, T_front)]
        twin = twin_image(r, mesh, frame, objects, occluders)
        naive = twin_image(r, mesh, frame, objects)
        alone = r.render([(mesh[1], T_tracked)], K, width=320, height=240).mask > 0
        hidden = r.render([(occluders[2], T_front)], K, width=320, height=240).mask > 0
    finally:
        r.close()
    changed, naive_changed = (twin != real).any(2), (naive != real).any(2)
    assert naive_changed.sum() >= 0.95 * alone.sum()  # without the occluder: the whole box drawn
    assert not changed[hidden].any()  # behind the untracked box: the real pixels
    visible = alone & ~hidden
    assert visible.sum() > 1000 and changed[visible].mean() > 0.95
