"""``rbpose eval --per-frame``: every annotated instance on its own, as a still camera sees it.

For each image of the scenes (``--max-images``: an evenly spaced subset), every annotated instance of a tracked
object gets a fresh track, started from

- ``--init first-box``: its ground-truth box (``bbox_visib`` of ``scene_gt_info.json`` when present, else the
  projected model's box; :func:`rbpose.evaluation.bop_eval.init_box`), or
- ``--init perturbed``: its ground-truth pose moved by ``--perturb-cm`` (2) along a random direction and
  rotated by ``--perturb-deg`` (15) about a random axis (seeded),

and the same image is then published ``--steps`` times (a still camera at 30 Hz: stamps 1/30 s apart), each
once the previous one's poses are out (lockstep), through the real services: a GPU worker and a filter worker,
each its own process, fed by this process's :class:`rbpose.client.CameraClient`. No ground truth reaches the
tracker after the start. The estimate of an instance is its pose after the last step; every step is scored too.

``--twin`` plays each image a second time as a *synthetic twin*: the tracked objects rendered by the project's
renderer at their ground-truth poses over the real image, where no other annotated object (drawn for its depth
from the dataset's model) is in front of them (so background, clutter and occlusion by annotated objects are the
real ones and only the tracked objects' appearance is synthetic; since session 16 — before, a tracked object
hidden by an untracked one appeared whole in the twin). The gap between the two is the sim-to-real gap of each
object's model, one number per object. Occlusion by unannotated clutter cannot be reproduced (no model, no pose).

``metrics.json`` holds, for the real images (and the twin): the figures of :func:`rbpose.evaluation.bop_eval.
summarise_eval` on the final estimates (ADD(-S) < 0.1 d recall, BOP MSSD / MSPD recalls, AUCs, medians) and
``still``: per object the median ADD(-S) / diameter after each step, the fraction of instances whose final error
is below 0.1 d, and the confidently wrong rate over every published pose (status ``ok`` while ADD(-S) > 0.1 d);
``gap`` real − synthetic per object. ``convergence.png`` plots the median error against the step;
``<pass>_poses.jsonl`` holds every published pose.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from rbpose.evaluation.bop_eval import ObjectSpec

STEP_STRIDE = 1000
"""Scored pseudo-image id of step k of image i: ``i * STEP_STRIDE + k`` (so every step is scored like an image)."""
FRAME_PERIOD_NS = 33_333_333  # a still camera at 30 Hz
POSE_TIMEOUT_S = 60.0  # longer than the filter's lockstep reply limit (LOCKSTEP_REPLY_S)
STEP_POINTS = 2000


@dataclass
class Instance:
    """One annotated instance of one image: its track, object and start (a box or a pose)."""

    track: str
    obj_id: int
    object: str
    T_gt: np.ndarray
    bbox: tuple[float, float, float, float] | None = None
    pose: np.ndarray | None = None


def perturbed_pose(T: np.ndarray, rng: np.random.Generator, shift_m: float, angle_deg: float) -> np.ndarray:
    """``T`` (4, 4) moved by exactly ``shift_m`` along a random direction and rotated by exactly ``angle_deg``
    about a random axis through the object's origin (camera frame)."""
    from rbpose.common.geometry import axis_angle_to_matrix

    d = rng.normal(size=3)
    axis = rng.normal(size=3)
    out = np.array(T, dtype=np.float64)
    out[:3, 3] += shift_m * d / np.linalg.norm(d)
    out[:3, :3] = axis_angle_to_matrix(np.radians(angle_deg) * axis / np.linalg.norm(axis)) @ out[:3, :3]
    return out


def chosen_images(image_ids: list[int], max_images: int | None) -> list[int]:
    """All ``image_ids``, or ``max_images`` of them evenly spaced (first and last included)."""
    if not max_images or max_images >= len(image_ids):
        return list(image_ids)
    idx = np.unique(np.round(np.linspace(0, len(image_ids) - 1, max_images)).astype(int))
    return [image_ids[i] for i in idx]


def instances(scene, im_id: int, objects: dict[int, ObjectSpec], args: argparse.Namespace, rng, prefix: str,
              width: int, height: int) -> tuple[list[Instance], dict[int, str]]:
    """The instances of one image to track (first instance of each tracked object) and why others are not."""
    from rbpose.evaluation.bop_eval import init_box

    out, skipped, seen = [], {}, set()
    K = scene.camera(im_id)[0]
    for g in scene.ground_truth(im_id):
        if g.obj_id not in objects or g.obj_id in seen:
            continue
        seen.add(g.obj_id)
        inst = Instance(f"{prefix}-i{im_id:06d}-o{g.obj_id:02d}", g.obj_id, objects[g.obj_id].name, g.T_cam_obj)
        if args.init == "perturbed":
            inst.pose = perturbed_pose(g.T_cam_obj, rng, args.perturb_cm / 100.0, args.perturb_deg)
        else:
            try:
                inst.bbox = init_box(g.info, objects[g.obj_id].points, g.T_cam_obj, K, width, height)
            except ValueError as exc:
                skipped[g.obj_id] = str(exc)
                continue
        out.append(inst)
    return out, skipped


def twin_image(renderer, meshes: dict, frame, objects_in_image: list[tuple[int, np.ndarray]],
               occluders: dict | None = None) -> np.ndarray:
    """The real image with the tracked objects rendered over it at their ground-truth poses (see the module
    docstring); ``meshes``: obj_id -> RenderMesh of the tracked objects. ``occluders``: obj_id -> RenderMesh (or
    None) of the other annotated objects, drawn for their depth only: where one of them is in front of a tracked
    object the real pixels stay (its real appearance), so the twin hides a tracked object as the real frame does.
    Objects without a mesh are left real (and occlude nothing: unannotated clutter cannot)."""
    occluders = occluders or {}
    items, tracked = [], []
    for o, T in objects_in_image:
        mesh = meshes.get(o) or occluders.get(o)
        if mesh is not None:
            tracked.append(o in meshes)
            items.append((mesh, T))
    if not any(tracked):
        return frame.rgb
    r = renderer.render(items, frame.K, width=frame.rgb.shape[1], height=frame.rgb.shape[0])
    out = frame.rgb.copy()
    drawn = np.isin(r.mask, [i + 1 for i, t in enumerate(tracked) if t])
    out[drawn] = r.rgb[drawn]
    return out


def occluder_mesh(dataset, obj_id: int):
    """The dataset's model of an untracked annotated object as a depth-only RenderMesh (metres; BOP PLYs are in
    mm), or None when the dataset has none."""
    import trimesh

    from rbpose.scene.bop import BopFormatError
    from rbpose.scene.renderer import RenderMesh

    try:
        mesh = trimesh.load(str(dataset.model_path(obj_id)), force="mesh", process=False)
    except (BopFormatError, ValueError, OSError):
        return None
    mesh.apply_scale(1e-3)
    return RenderMesh.from_trimesh(mesh, f"occluder-{obj_id}")


class PoseBook:
    """Poses arriving from the bus, by (track, frame id); ``wait`` blocks until every track answered a frame."""

    def __init__(self) -> None:
        self._poses: dict[tuple[str, int], object] = {}
        self._cond = threading.Condition()

    def on_pose(self, est) -> None:
        with self._cond:
            self._poses[(est.track, int(est.frame_id))] = est
            self._cond.notify_all()

    def wait(self, tracks: list[str], frame_id: int, timeout: float) -> list:
        end = time.monotonic() + timeout
        with self._cond:
            while not all((t, frame_id) in self._poses for t in tracks):
                left = end - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.5))
            return [self._poses.get((t, frame_id)) for t in tracks]


def play_still(plan, args: argparse.Namespace, out: Path, passes: list[str]) -> dict[str, dict]:
    """Run the services and play every chosen image ``--steps`` times per pass (``real``, ``synthetic``).
    Returns per pass ``{"poses": {(scene, image, obj, step): PoseEstimate or None}, "gt": ..., "skipped": ...}``."""
    from tqdm import tqdm

    from rbpose.client import CameraClient
    from rbpose.scene.bop import BopDataset
    from rbpose.services.tools.eval import running_services

    # Every step is published once the previous one's poses are out, so the services run in lockstep whatever
    # --fps says: at a camera rate the filter's adaptive budget sized each track's particles from the measured
    # round trip, and two runs of the same command differed (session 16: 157 of 750 poses of one object).
    args = argparse.Namespace(**{**vars(args), "fps": 0.0})
    dataset = BopDataset(plan.dataset_path, plan.split)
    rng = np.random.default_rng(args.seed)
    results: dict[str, dict] = {p: {"poses": {}, "gt": {}, "cameras": {}, "skipped": {}} for p in passes}
    renderer, meshes = _twin_renderer(plan) if "synthetic" in passes else (None, {})
    occluders: dict = {}  # obj_id -> depth-only mesh (or None) of the untracked annotated objects, loaded once
    book = PoseBook()
    try:
        with running_services(plan, args, out, recorder=False) as (hub, group, client):
            sub = client.on_pose(book.on_pose)
            for sp in plan.scenes:
                scene = dataset.scene(sp.scene_id)
                images = chosen_images(sp.image_ids, args.max_images)
                for kind in passes:
                    res = results[kind]
                    camera = f"{'twin' if kind == 'synthetic' else 'real'}-{sp.scene_id:06d}"
                    with CameraClient(camera, session=hub) as cam:
                        if not cam.wait_for_subscribers(args.start_timeout):
                            raise TimeoutError(f"no GPU worker subscribed to camera {camera}")
                        bar = tqdm(images, desc=f"{kind} scene {sp.scene_id}", unit="image", file=sys.stderr)
                        for im in bar:
                            if group.failed():
                                raise RuntimeError(f"service processes failed: {group.failed()} (see {out / 'logs'})")
                            frame = scene.frame(im, load_depth=False)
                            todo, skipped = instances(scene, im, plan.objects, args, rng, kind[:4] + f"{sp.scene_id}",
                                                      sp.width, sp.height)
                            for oid, why in skipped.items():
                                res["skipped"][f"scene_{sp.scene_id}/image_{im}/obj_{oid}"] = why
                            if not todo:
                                continue
                            if kind == "synthetic":
                                for g in frame.gt:
                                    if g.obj_id not in meshes and g.obj_id not in occluders:
                                        occluders[g.obj_id] = occluder_mesh(dataset, g.obj_id)
                            rgb = frame.rgb if kind == "real" else twin_image(
                                renderer, meshes, frame, [(g.obj_id, g.T_cam_obj) for g in frame.gt], occluders)
                            _play_image(client, cam, book, todo, rgb, frame.K, sp, im, args, res)
            sub.close()
    finally:
        if renderer is not None:
            renderer.close()
    return results


def _twin_renderer(plan):
    from rbpose.scene.objects import UnknownObjectError, get_object
    from rbpose.scene.renderer import Renderer, RenderMesh
    from rbpose.services.tools.eval import EvalInputError

    try:
        meshes = {oid: RenderMesh.from_object(get_object(spec.name)) for oid, spec in plan.objects.items()}
    except UnknownObjectError as exc:
        raise EvalInputError(f"--twin renders the tracked objects' meshes: {exc} (rbpose object import)") from None
    return Renderer(640, 480), meshes


def _play_image(client, cam, book: PoseBook, todo: list[Instance], rgb: np.ndarray, K: np.ndarray, sp, im: int,
                args: argparse.Namespace, res: dict) -> None:
    """Start a track per instance, publish the image ``args.steps`` times, record every pose, stop the tracks."""
    h, w = rgb.shape[:2]
    for inst in todo:
        client.start(inst.track, inst.object, cam.camera, bbox=inst.bbox, pose=inst.pose, image_size=(w, h))
    for inst in todo:
        client.wait_track(inst.track, timeout=30.0)
    tracks = [inst.track for inst in todo]
    for k in range(args.steps):
        fid = cam.publish(rgb, K, stamp_ns=(cam.next_frame_id + 1) * FRAME_PERIOD_NS)
        got = book.wait(tracks, fid, POSE_TIMEOUT_S)
        for inst, est in zip(todo, got, strict=True):
            res["poses"][(sp.scene_id, im, inst.obj_id, k)] = est
    for inst in todo:
        client.stop(inst.track)
        res["gt"][(sp.scene_id, im, inst.obj_id)] = inst.T_gt
    res["cameras"][(sp.scene_id, im)] = K


# ------------------------------------------------------------------------------------------------- scoring


def score_pass(plan, res: dict, steps: int, bop_metrics: bool) -> dict:
    """Figures of one pass: BOP-style figures of the final estimates and the still-camera figures."""
    from rbpose.common.geometry import quaternion_to_matrix
    from rbpose.evaluation.bop_eval import score_scene, summarise_eval
    from rbpose.evaluation.failures import confidently_wrong_rate
    from rbpose.evaluation.results import BopEstimate

    final_frames, step_frames = [], []
    for sp in plan.scenes:
        gt_final, gt_steps, cams_final, cams_steps = {}, {}, {}, {}
        est_final, est_steps, st_final, st_steps = [], [], {}, {}
        for (s, im, oid), T in res["gt"].items():
            if s != sp.scene_id:
                continue
            K = res["cameras"][(s, im)]
            gt_final.setdefault(im, []).append((oid, T))
            cams_final[im] = K
            for k in range(steps):
                vid = im * STEP_STRIDE + k
                gt_steps.setdefault(vid, []).append((oid, T))
                cams_steps[vid] = K
                est = res["poses"].get((s, im, oid, k))
                if est is None:
                    continue
                R = quaternion_to_matrix(np.asarray(est.quaternion_wxyz, np.float64))
                e = BopEstimate(s, vid, oid, float(est.confidence), R, np.asarray(est.translation_m), -1.0)
                est_steps.append(e)
                st_steps[(s, vid, oid)] = est.status
                if k == steps - 1:
                    est_final.append(BopEstimate(s, im, oid, e.score, R, e.t_m, -1.0))
                    st_final[(s, im, oid)] = est.status
        tracked = dict(plan.objects)
        final_frames += score_scene(sp.scene_id, gt_final, cams_final, est_final, tracked, st_final,
                                    image_width=sp.width, bop_metrics=bop_metrics)
        # Every step is scored on a subsample of the model (STEP_POINTS points: ADD-S over a scan's tens of
        # thousands of vertices, for each of --steps poses of every instance, took minutes).
        coarse = {o: replace(spec, points=spec.points[:: max(1, len(spec.points) // STEP_POINTS)])
                  for o, spec in tracked.items()}
        step_frames += score_scene(sp.scene_id, gt_steps, cams_steps, est_steps, coarse, st_steps,
                                   image_width=sp.width, bop_metrics=False)
    summary = summarise_eval(final_frames)
    still: dict[str, dict] = {}
    for name in sorted({f.record.object_name for f in step_frames}):
        recs = [f for f in step_frames if f.record.object_name == name]
        d = recs[0].record.diameter_m
        err = {k: [] for k in range(steps)}
        status, errors = [], []
        for f in recs:
            e = f.record.adds_m if f.record.symmetric else f.record.add_m
            err[f.im_id % STEP_STRIDE].append(e / d)
            res.setdefault("errors", {})[(f.scene_id, f.im_id // STEP_STRIDE, f.obj_id, f.im_id % STEP_STRIDE)] = e / d
            status.append(f.status)
            errors.append(e)
        last = np.asarray(err[steps - 1])
        still[name] = {
            "instances": len(last),
            "median_error_over_diameter_by_step": [round(float(np.median(err[k])), 4) for k in range(steps)],
            "final_below_0.1d_fraction": round(float(np.mean(last < 0.1)), 4) if len(last) else None,
            "confidently_wrong_rate": _rounded(confidently_wrong_rate(status, errors, d)),
            "ok_fraction": round(float(np.mean([s == "ok" for s in status])), 4) if status else None,
        }
    return {"final": summary, "still": still}


def _rounded(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(float(x), 4)


def gap(real: dict, synthetic: dict) -> dict:
    """Real − synthetic, per object, of the ADD(-S) < 0.1 d recall (percentage points) of the final estimates."""
    out = {}
    for name, r in real["final"]["objects"].items():
        s = synthetic["final"]["objects"].get(name)
        if s is None or r.get("add_or_adds_01d") is None or s.get("add_or_adds_01d") is None:
            continue
        out[name] = {"real": round(r["add_or_adds_01d"], 2), "synthetic": round(s["add_or_adds_01d"], 2),
                     "gap": round(r["add_or_adds_01d"] - s["add_or_adds_01d"], 2)}
    return out


def plot_convergence(path: Path, figures: dict[str, dict]) -> None:
    """Median ADD(-S) / diameter against the step, per object and pass."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for kind, fig_pass in figures.items():
        for name, s in fig_pass["still"].items():
            y = s["median_error_over_diameter_by_step"]
            ax.plot(range(1, len(y) + 1), y, "-" if kind == "real" else "--", label=f"{name} ({kind})")
    ax.axhline(0.1, color="k", lw=0.8, ls=":")
    ax.set_xlabel("step on the same image")
    ax.set_ylabel("median ADD(-S) / diameter")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_poses(out: Path, results: dict[str, dict]) -> None:
    """``<pass>_poses.jsonl``: every published pose (scene, image, object, step; null when none came), the
    particles it scored and its ADD(-S) error in diameters (``error_d``, on the scored subsample of the model)
    once the pass is scored."""
    for kind, res in results.items():
        errors = res.get("errors", {})
        with (out / f"{kind}_poses.jsonl").open("w") as fh:
            for (s, im, oid, k), est in sorted(res["poses"].items()):
                row = {"scene": s, "image": im, "obj_id": oid, "step": k}
                if est is not None:
                    row.update(q=[float(v) for v in est.quaternion_wxyz], t=[float(v) for v in est.translation_m],
                               confidence=float(est.confidence), status=est.status,
                               ambiguity=round(float(est.ambiguity), 4), particles=int(est.n_particles))
                    if (s, im, oid, k) in errors and math.isfinite(errors[(s, im, oid, k)]):
                        row["error_d"] = round(float(errors[(s, im, oid, k)]), 4)
                fh.write(json.dumps(row) + "\n")


def run(plan, args: argparse.Namespace, out: Path) -> dict:
    """Play, score and write ``metrics.json`` / ``convergence.png``; returns the report."""
    passes = ["real", "synthetic"] if args.twin else ["real"]
    t0 = time.monotonic()
    results = play_still(plan, args, out, passes)
    figures = {kind: score_pass(plan, results[kind], args.steps, args.bop_metrics) for kind in passes}
    _write_poses(out, results)
    report = {
        "dataset": str(plan.dataset_path),
        "mode": "per-frame",
        "init": args.init,
        "steps": args.steps,
        "perturbation": {"cm": args.perturb_cm, "deg": args.perturb_deg} if args.init == "perturbed" else None,
        "particles": args.particles,
        "max_images": args.max_images,
        "object_ids": {spec.name: oid for oid, spec in sorted(plan.objects.items())},
        "models": {str(oid): str(f) for oid, f in sorted(plan.models.items())},
        "ground_truth_reorthonormalised": plan.gt_reorthonormalised,
        **{kind: figures[kind] for kind in passes},
        "skipped": {kind: results[kind]["skipped"] for kind in passes},
        "wall_s": round(time.monotonic() - t0, 1),
    }
    if args.twin:
        report["gap"] = gap(figures["real"], figures["synthetic"])
    (out / "metrics.json").write_text(json.dumps(report, indent=2))
    if args.plots:
        plot_convergence(out / "convergence.png", figures)
    return report


def table(report: dict) -> str:
    """One line per object and pass: instances, ADD(-S) < 0.1 d, MSSD / MSPD recall, still-camera figures."""
    rows = [f"{'object':<24}{'pass':<10}{'inst':>5}{'ADD(-S)<.1d':>12}{'MSSD AR':>9}{'MSPD AR':>9}"
            f"{'med err/d':>10}{'ok&wrong':>9}"]

    def fmt(x, spec=".1f"):
        return "-" if x is None else format(x, spec)

    for kind in ("real", "synthetic"):
        if kind not in report:
            continue
        for name, s in report[kind]["final"]["objects"].items():
            st = report[kind]["still"].get(name, {})
            med = (st.get("median_error_over_diameter_by_step") or [None])[-1]
            cw = st.get("confidently_wrong_rate")
            rows.append(f"{name:<24}{kind:<10}{s['frames']:>5}{fmt(s['add_or_adds_01d']):>12}"
                        f"{fmt(s.get('mssd_recall')):>9}{fmt(s.get('mspd_recall')):>9}{fmt(med, '.3f'):>10}"
                        f"{fmt(None if cw is None else 100 * cw):>9}")
    return "\n".join(rows)
