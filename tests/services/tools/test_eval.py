"""``rbpose eval`` end to end: a tiny synthetic BOP dataset played through the real services (GPU worker,
filter worker, camera and recorder processes over Zenoh on loopback), and metrics.json checked against metrics
recomputed here from the written BOP results CSV and the dataset's own files, with plain numpy (no
``rbpose.evaluation``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from busutil import run_rbpose
from scipy.spatial import cKDTree

OBJ_ID = 5  # 006_mustard_bottle in YCB-V numbering
N_FRAMES = 30


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """1 scene, 30 frames of the mustard bottle at 320x240, written by `rbpose synth`."""
    out = tmp_path_factory.mktemp("bop") / "synth"
    r = run_rbpose("synth", "--objects", "006_mustard_bottle", "--frames", str(N_FRAMES), "--width", "320",
                   "--height", "240", "--seed", "3", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    return out


def vocap_auc(errors: np.ndarray, max_threshold: float = 0.1) -> float:
    """YCB-Video AUC (0-100), PoseCNN's VOCap: accuracy-threshold curve up to 10 cm, right-end steps."""
    e = np.sort(errors)
    accuracy = np.arange(1, len(e) + 1) / len(e)
    keep = e <= max_threshold
    if not keep.any():
        return 0.0
    x = np.concatenate([[0.0], e[keep], [max_threshold]])
    y = np.concatenate([[0.0], accuracy[keep], [accuracy[keep][-1]]])
    for i in range(1, len(y)):
        y[i] = max(y[i], y[i - 1])
    idx = np.nonzero(x[1:] != x[:-1])[0] + 1
    return float(np.sum((x[idx] - x[idx - 1]) * y[idx]) / max_threshold * 100.0)


def read_results_csv(path: Path) -> dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, float, float]]:
    """(scene, im, obj) -> (R (3, 3), t (3,) metres, score, time)."""
    out = {}
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for row in rows:
        R = np.array(row["R"].split(), dtype=float).reshape(3, 3)
        t = np.array(row["t"].split(), dtype=float) / 1000.0
        out[(int(row["scene_id"]), int(row["im_id"]), int(row["obj_id"]))] = (R, t, float(row["score"]),
                                                                              float(row["time"]))
    return out


def test_eval_metrics_match_hand_computed(dataset: Path, mustard_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    r = run_rbpose("eval", "--dataset", str(dataset), "--model", f"{OBJ_ID}={mustard_model}", "--init", "first-pose",
                   "--fps", "10", "--particles", "50", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    printed = json.loads(r.stdout)
    metrics = json.loads((out / "metrics.json").read_text())
    assert printed["all"] == metrics["all"]

    # Ground truth and models straight from the dataset files.
    scene_gt = json.loads((dataset / "test" / "000000" / "scene_gt.json").read_text())
    info = json.loads((dataset / "models" / "models_info.json").read_text())[str(OBJ_ID)]
    diameter = info["diameter"] / 1000.0
    pts = np.asarray(trimesh.load(dataset / "models" / f"obj_{OBJ_ID:06d}.ply", process=False).vertices) / 1000.0
    est = read_results_csv(out / "results.csv")
    assert len(est) >= N_FRAMES // 2, f"only {len(est)} estimates for {N_FRAMES} frames"
    assert all(k[0] == 0 and k[2] == OBJ_ID for k in est)
    assert all(0.0 <= v[2] <= 1.0 and v[3] > 0 for v in est.values())

    add, adds, rot, trans = [], [], [], []
    for im, entries in sorted(scene_gt.items(), key=lambda kv: int(kv[0])):
        (g,) = [e for e in entries if e["obj_id"] == OBJ_ID]
        R_gt = np.array(g["cam_R_m2c"]).reshape(3, 3)
        t_gt = np.array(g["cam_t_m2c"]) / 1000.0
        e = est.get((0, int(im), OBJ_ID))
        if e is None:  # no estimate for this image: a failure
            add.append(np.inf), adds.append(np.inf)
            continue
        R, t = e[0], e[1]
        p_est, p_gt = pts @ R.T + t, pts @ R_gt.T + t_gt
        add.append(np.linalg.norm(p_est - p_gt, axis=1).mean())
        adds.append(cKDTree(p_est).query(p_gt)[0].mean())
        cos = np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)
        rot.append(np.degrees(np.arccos(cos)))
        trans.append(np.linalg.norm(t - t_gt))
    add, adds = np.array(add), np.array(adds)

    m = metrics["objects"]["006_mustard_bottle"]
    assert m == metrics["all"]
    # Real time: frames without their own pose were scored with the held pose (as the demo does); the strict
    # figure (such a frame is a miss) is reported beside it and cannot be better.
    rt = metrics["real_time"]
    assert 0 < rt["frames_with_own_pose_fraction"] <= 1 and rt["hold_last_s"] == 0.5
    assert rt["strict"]["all"]["adds_auc"] <= m["adds_auc"] + 1e-9
    assert rt["strict"]["all"]["frames_without_estimate"] >= m["frames_without_estimate"]
    assert m["frames"] == N_FRAMES == len(scene_gt)
    assert m["frames_without_estimate"] == int(np.sum(~np.isfinite(add)))
    assert m["add_auc"] == pytest.approx(vocap_auc(add), abs=1e-4)
    assert m["adds_auc"] == pytest.approx(vocap_auc(adds), abs=1e-4)
    assert m["add_or_adds_auc"] == pytest.approx(vocap_auc(add), abs=1e-4)  # not a symmetric object
    assert m["add_01d"] == pytest.approx(100.0 * np.mean(add < 0.1 * diameter), abs=1e-6)
    assert m["adds_01d"] == pytest.approx(100.0 * np.mean(adds < 0.1 * diameter), abs=1e-6)
    assert m["rotation_error_deg_median"] == pytest.approx(np.median(rot), abs=1e-3)
    assert m["translation_error_m_median"] == pytest.approx(np.median(trans), abs=1e-6)
    assert 0.0 <= m["mssd_recall"] <= 100.0 and 0.0 <= m["mspd_recall"] <= 100.0
    # The track starts from the ground-truth pose of image 0, so its first estimate is close to it.
    assert add[0] < 0.1 * diameter, f"first estimate ADD {add[0]:.3f} m"

    held = round(rt["frames_held_fraction"] * N_FRAMES)  # estimates that are a held earlier pose
    assert metrics["timing"]["poses"] + held >= len(est)
    with (out / "scene_000000" / "frame_errors.csv").open() as fh:
        assert sum(1 for _ in fh) == N_FRAMES + 1
    for name in ("accuracy.png", "scene_000000/obj_000005_errors.png", "scene_000000/obj_000005_trajectory.png"):
        assert (out / name).stat().st_size > 1000, name


def test_eval_missing_dataset_is_a_clear_error(tmp_path: Path) -> None:
    r = run_rbpose("eval", "--dataset", str(tmp_path / "nope"), "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    assert "nope" in r.stderr and "not found" in r.stderr
    assert "Traceback" not in r.stderr


def test_eval_unknown_object_id_is_a_clear_error(dataset: Path, mustard_model: Path, tmp_path: Path) -> None:
    r = run_rbpose("eval", "--dataset", str(dataset), "--objects", "99", "--model", f"{OBJ_ID}={mustard_model}",
                   "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    assert "99" in r.stderr and "not annotated" in r.stderr and "[5]" in r.stderr
    r = run_rbpose("eval", "--dataset", str(dataset), "--model", f"42={mustard_model}", "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    assert "42" in r.stderr and "not annotated" in r.stderr
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_eval_bad_filter_parameter_is_a_clear_error(dataset: Path, mustard_model: Path, tmp_path: Path) -> None:
    for bad, named in (("no_such_param=1", "no_such_param"), ("likelihood_sigma=-1", "likelihood_sigma"),
                       ("ok_threshold", "NAME=VALUE")):
        r = run_rbpose("eval", "--dataset", str(dataset), "--model", f"{OBJ_ID}={mustard_model}", "--param", bad,
                       "--out", str(tmp_path / "out"))
        assert r.returncode == 2, (bad, r.stderr[-1000:])
        assert "--param" in r.stderr and named in r.stderr and "Traceback" not in r.stderr, (bad, r.stderr[-1000:])
    assert not (tmp_path / "out" / "metrics.json").exists()


# ----------------------------------------------------------------------------- the pure part (bop_eval)


def _pose_dict(track: str, frame_id: int, t: list[float], latency_ms: float, status: str = "ok") -> dict:
    return {"track": track, "frame_id": frame_id, "q": [1.0, 0.0, 0.0, 0.0], "t": t, "confidence": 0.8,
            "status": status, "latency_ms": {"total": latency_ms}}


def test_estimates_map_camera_frames_to_image_ids() -> None:
    from rbpose.evaluation.bop_eval import estimates_from_poses, track_id

    a, b = track_id(3, 5), track_id(3, 7)
    poses = [
        _pose_dict(a, 0, [0, 0, 1.0], 40.0),
        _pose_dict(a, 1, [0, 0, 1.1], 30.0, "stale"),
        _pose_dict(a, 1, [0, 0, 1.2], 35.0),  # a later pose for the same frame wins
        _pose_dict(b, 1, [0, 0, 2.0], 50.0),
        _pose_dict(a, 9, [0, 0, 1.0], 10.0),  # beyond the scene's images: ignored
        _pose_dict("other", 0, [0, 0, 1.0], 10.0),  # not an evaluation track: ignored
    ]
    ests, statuses = estimates_from_poses(poses, {a: (3, 5), b: (3, 7)}, {3: [10, 20]})  # BOP ids need not be 0..n
    assert [(e.scene_id, e.im_id, e.obj_id) for e in ests] == [(3, 10, 5), (3, 20, 5), (3, 20, 7)]
    assert ests[1].t_m[2] == pytest.approx(1.2) and statuses[(3, 20, 5)] == "ok"
    assert [e.time_s for e in ests] == pytest.approx([0.040, 0.050, 0.050])  # one time per image: the slowest


def test_a_frame_without_its_own_pose_is_scored_with_the_held_one() -> None:
    from rbpose.evaluation.bop_eval import estimates_from_poses, track_id
    from rbpose.services.tools.eval import hold_frames

    a = track_id(1, 5)
    poses = [_pose_dict(a, 0, [0, 0, 1.0], 40.0), _pose_dict(a, 3, [0, 0, 1.3], 40.0)]
    ids = {1: [0, 1, 2, 3, 4, 5, 6, 7]}
    strict, _ = estimates_from_poses(poses, {a: (1, 5)}, ids)
    assert [e.im_id for e in strict] == [0, 3]
    held, statuses = estimates_from_poses(poses, {a: (1, 5)}, ids, hold_frames=2)
    # frames 1, 2 hold frame 0's pose; 4, 5 hold frame 3's; 6, 7 are too far from any pose (misses)
    assert [e.im_id for e in held] == [0, 1, 2, 3, 4, 5]
    assert [statuses[(1, i, 5)] for i in range(6)] == ["ok", "held", "held", "ok", "held", "held"]
    assert held[2].t_m[2] == pytest.approx(1.0) and held[5].t_m[2] == pytest.approx(1.3)
    assert hold_frames(30.0) == 15 and hold_frames(10.0) == 5 and hold_frames(0.0) == 0


def test_symmetries_and_first_box_from_bop_entries() -> None:
    from rbpose.evaluation.bop_eval import init_box, symmetries_from_models_info

    flip = [-1, 0, 0, 20, 0, -1, 0, 40, 0, 0, 1, 0, 0, 0, 0, 1]  # 180° about z through (10, 20) mm
    S = symmetries_from_models_info({"symmetries_discrete": [flip]})
    assert S.shape == (2, 4, 4) and np.allclose(S[0], np.eye(4))
    assert np.allclose(S[1][:3, 3], [0.02, 0.04, 0.0])
    assert symmetries_from_models_info({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
                                       continuous_steps=8).shape == (8, 4, 4)
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 1.0
    cube = np.array([[x, y, z] for x in (-0.1, 0.1) for y in (-0.1, 0.1) for z in (-0.1, 0.1)])
    assert init_box({"bbox_visib": [1, 2, 3, 4]}, cube, T, K, 100, 100) == (1, 2, 3, 4)
    x, y, w, h = init_box({"bbox_visib": [-1, -1, -1, -1]}, cube, T, K, 100, 100)  # projected model box
    assert (x, y) == pytest.approx((50 - 100 * 0.1 / 0.9,) * 2) and w == pytest.approx(2 * 100 * 0.1 / 0.9)
    T[0, 3] = 5.0
    with pytest.raises(ValueError, match="outside the image"):
        init_box(None, cube, T, K, 100, 100)


def test_missing_estimates_count_as_failures() -> None:
    from rbpose.evaluation.bop_eval import ObjectSpec, score_scene, summarise_eval
    from rbpose.evaluation.results import BopEstimate

    pts = np.random.default_rng(0).normal(scale=0.05, size=(200, 3))
    spec = ObjectSpec(5, "thing", pts, 0.2)
    T = np.eye(4)
    T[2, 3] = 0.8
    gt = {0: [(5, T)], 1: [(5, T), (9, T)]}  # object 9 is not evaluated
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    frames = score_scene(2, gt, {0: K, 1: K}, [BopEstimate(2, 0, 5, 0.9, T[:3, :3], T[:3, 3])], {5: spec})
    assert [(f.im_id, f.obj_id, f.status) for f in frames] == [(0, 5, ""), (1, 5, "missing")]
    assert frames[0].record.add_m == pytest.approx(0.0, abs=1e-12) and frames[1].record.add_m == np.inf
    s = summarise_eval(frames)["all"]
    assert s["frames"] == 2 and s["frames_without_estimate"] == 1
    assert s["add_01d"] == 50.0 and s["mssd_recall"] == 50.0 and s["mspd_recall"] == 50.0


def test_a_parameter_can_be_turned_off_with_none() -> None:
    from rbpose.services.filter_worker import checked_params, parse_params

    assert parse_params(["ok_margin=none", "ok_threshold=NULL", "likelihood_sigma=0.02"]) == {
        "ok_margin": None, "ok_threshold": None, "likelihood_sigma": 0.02}
    assert checked_params(["ok_margin=none"]) == {"ok_margin": None}
    with pytest.raises(ValueError, match="n_particles"):  # a parameter that does not take None is refused
        checked_params(["n_particles=none"])
