"""``rbpose eval``: evaluate tracking on a BOP-format dataset through the real services.

Each scene is played by ``rbpose camera --source bop`` over Zenoh (at ``--fps`` or, with ``--fps 0``, as fast
as the camera can publish) to a GPU worker and a filter worker, each its own process, with a recorder
(``rbpose watch --record``). Every annotated object of the scene that has a model is tracked from the scene's
first image only: ``--init first-pose`` starts the track from the ground-truth pose of that image,
``first-box`` from its ground-truth visible box. No ground truth reaches the tracker after that. Frames the
pipeline skips (when it is slower than the camera) have no estimate and count as failures.

BOP object ids map to models by the dataset's ``rbpose_objects.json`` or the object registry (YCB-V ids ->
the shipped YCB models); ``--model OBJ_ID=DIR`` overrides. Errors use the dataset's own models
(``models/obj_*.ply``, mm) and ``models_info.json`` (diameter, symmetries: an object with symmetries is
scored with ADD-S for ADD(-S)); without them, the registry's mesh.

``--per-frame`` is the still-camera mode instead (every instance of every image on its own, the image held for
``--steps`` frames; :mod:`rbpose.services.tools.eval_still`).

``--out DIR`` receives ``metrics.json`` (per object, all frames pooled, mean over objects), ``results.csv``
(BOP challenge format), ``scene_<id>/frame_errors.csv`` with error and trajectory plots per tracked object,
``accuracy.png`` (ADD / ADD-S accuracy curves), ``recording/`` and ``logs/``. ``--json`` prints the metrics.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import BusConfig
from rbpose.common.paths import model_folder, runs_dir
from rbpose.evaluation.bop_eval import ObjectSpec, camera_id, track_id
from rbpose.scene.depth_sensor import DEPTH_NOISE_MODELS
from rbpose.services import filter_worker, gpu_worker
from rbpose.services.camera import depth_arguments
from rbpose.services.launcher import ProcessGroup, bus_env, free_port

log = logging.getLogger("rbpose.eval")

INIT_MODES = ("first-pose", "first-box", "perturbed")
"""How tracks start: a sequence starts from its first image's ground-truth pose or box; ``perturbed`` (the
ground-truth pose moved by --perturb-cm / --perturb-deg) is for ``--per-frame``."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="BOP dataset folder (or one of its split / scene folders)")
    parser.add_argument("--split", default="test", help="split folder (default test)")
    parser.add_argument("--scenes", help="comma-separated scene ids (default: all)")
    parser.add_argument("--objects", help="comma-separated BOP object ids to track (default: all with a model)")
    parser.add_argument(
        "--model", action="append", default=[], metavar="OBJ_ID=DIR", help="model folder (or name) for an object"
    )
    parser.add_argument("--init", choices=INIT_MODES, default="first-pose", help="how tracks start")
    parser.add_argument("--out", help="output folder (default runs/eval-<timestamp>)")
    parser.add_argument("--fps", type=float, default=30.0,
                        help="frames published per second (0: as fast as possible, each frame once its poses are out; "
                             "--per-frame is always lockstep)")
    parser.add_argument("--particles", type=int, default=100, help="particles per track (default 100)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="filter parameter for every track (repeatable; as rbpose filter-worker --param)")
    parser.add_argument("--in-flight", type=int, choices=(1, 2), default=1, dest="in_flight",
                        help="tracking requests in flight per track (as rbpose filter-worker --in-flight; matters "
                             "in real time only: lockstep publishes a frame once the last one's poses are out)")
    parser.add_argument("--budget", metavar="FRACTION|off",
                        help="the filter's adaptive compute budget (as rbpose filter-worker --budget; default: off "
                             "in lockstep, where machine speed must not matter, the filter's default in real time)")
    parser.add_argument("--depth", action="store_true",
                        help="send the dataset's depth images with the frames (the RGB-D likelihood, "
                             "docs/algorithm.md §18)")
    parser.add_argument("--depth-noise", choices=DEPTH_NOISE_MODELS, default="none",
                        help="with --depth: the camera adds a stereo sensor's errors (rbpose camera --depth-noise)")
    parser.add_argument("--no-bop-metrics", dest="bop_metrics", action="store_false", help="skip MSSD / MSPD")
    parser.add_argument("--no-plots", dest="plots", action="store_false", help="skip the plots")
    parser.add_argument("--json", action="store_true", help="print metrics.json to stdout")
    parser.add_argument("--start-timeout", type=float, default=180.0, help="wait this long for the services (s)")
    still = parser.add_argument_group("still camera (--per-frame; rbpose.services.tools.eval_still)")
    still.add_argument("--per-frame", action="store_true",
                       help="every annotated instance on its own: a fresh track per image, the image held still "
                            "for --steps frames (--init first-box or perturbed)")
    still.add_argument("--steps", type=int, default=10, help="frames of the same image per instance (default 10)")
    still.add_argument("--max-images", type=int, default=None, help="an evenly spaced subset of the images")
    still.add_argument("--perturb-cm", type=float, default=2.0, help="--init perturbed: shift (cm, default 2)")
    still.add_argument("--perturb-deg", type=float, default=15.0, help="--init perturbed: rotation (°, default 15)")
    still.add_argument("--twin", action="store_true",
                       help="also play each image's synthetic twin (objects rendered at their ground truth over "
                            "the real image) and report the sim-to-real gap per object")


# ------------------------------------------------------------------------------------------------- planning


class EvalInputError(ValueError):
    """The evaluation request does not fit the dataset (unknown scene or object id, no model, bad flag)."""


@dataclass
class TrackPlan:
    """One track of a scene: its bus id, BOP object id, tracked object name and how it starts."""

    track: str
    obj_id: int
    object: str
    pose: np.ndarray | None = None  # T_cam_obj (4, 4) m of the first image (first-pose)
    bbox: tuple[float, float, float, float] | None = None  # (x, y, w, h) px (first-box)


@dataclass
class ScenePlan:
    """One scene: ids, image ids in playing order, image size, ground truth, cameras and tracks."""

    scene_id: int
    camera: str
    image_ids: list[int]
    width: int
    height: int
    ground_truth: dict[int, list[tuple[int, np.ndarray]]]
    cameras: dict[int, np.ndarray]
    tracks: list[TrackPlan] = field(default_factory=list)
    skipped: dict[int, str] = field(default_factory=dict)  # obj_id -> why it is not tracked


@dataclass
class EvalPlan:
    dataset_path: Path
    camera_path: Path  # what `rbpose camera --source bop --path` reads (the split folder)
    split: str
    objects: dict[int, ObjectSpec]
    models: dict[int, Path]
    scenes: list[ScenePlan]
    skipped_objects: dict[int, str]
    gt_reorthonormalised: int = 0  # ground-truth rotations repaired on reading (rbpose.scene.bop.orthonormalised)
    filter_params: dict = field(default_factory=dict)  # the checked --param overrides of every track


def _int_list(value: str | None, flag: str) -> list[int] | None:
    if not value:
        return None
    try:
        return [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise EvalInputError(f"{flag} must be comma-separated integer ids, got {value!r}") from None


def _model_overrides(values: list[str]) -> dict[int, Path]:
    out = {}
    for v in values:
        oid, sep, folder = v.partition("=")
        if not sep or not oid.strip().isdigit() or not folder:
            raise EvalInputError(f"--model must be OBJ_ID=DIR (e.g. 5=models/006_mustard_bottle), got {v!r}")
        out[int(oid)] = model_folder(folder)  # FileNotFoundError naming the folder
    return out


def _model_object_name(folder: Path) -> str:
    """The object a model folder was trained for (``model.json``'s ``object.name``)."""
    path = folder / "model.json"
    if not path.is_file():
        raise FileNotFoundError(f"model folder {folder} has no model.json")
    return str(json.loads(path.read_text())["object"]["name"])


def _object_spec(dataset, obj_id: int, name: str) -> ObjectSpec:
    """Model points, diameter and symmetries of ``obj_id``: from the dataset's models, else the registry."""
    from rbpose.evaluation.bop_eval import has_symmetries, symmetries_from_models_info

    entry = dataset.models_info.get(obj_id)
    try:
        points = dataset.model_points(obj_id)
    except FileNotFoundError:
        points = None
    if points is not None and entry is not None:
        return ObjectSpec(
            obj_id, name, points, float(entry["diameter"]) / 1000.0, has_symmetries(entry),
            symmetries_from_models_info(entry),
        )
    from rbpose.evaluation.metrics import symmetry_transformations
    from rbpose.scene.objects import get_object, load_mesh

    info = get_object(dataset.names.get(obj_id, obj_id))
    mesh = load_mesh(info, max_texture_px=16)
    points = np.asarray(mesh.vertices, dtype=np.float64)
    cont, disc = [], []
    if info.symmetry == "continuous" and info.symmetry_axis is not None:
        cont = [(np.asarray(info.symmetry_axis), np.asarray(info.symmetry_offset_m or (0.0, 0.0, 0.0)))]
    elif info.symmetry == "discrete":
        from rbpose.scene.symmetries import discrete_symmetries

        disc, _ = discrete_symmetries(mesh, info.diameter_m)
    log.warning("object %d: no model in the dataset's models/ folder; scoring with the mesh of %s", obj_id, info.name)
    symmetries = symmetry_transformations(disc, cont)
    return ObjectSpec(obj_id, name, points, info.diameter_m, info.symmetry != "none", symmetries)


def _default_model(dataset, obj_id: int) -> tuple[Path | None, str]:
    """The shipped model of a BOP id (None and the reason when there is none)."""
    from rbpose.scene.objects import UnknownObjectError, get_object

    name = dataset.names.get(obj_id)
    if name is None:
        try:
            name = get_object(obj_id).name
        except UnknownObjectError:
            return None, f"BOP id {obj_id} is not a known object (pass --model {obj_id}=DIR)"
    try:
        return model_folder(name), ""
    except FileNotFoundError:
        return None, f"no shipped model for {name} (train one, or pass --model {obj_id}=DIR)"


def _chosen_scenes(dataset, scenes_arg: str | None) -> list:
    wanted = _int_list(scenes_arg, "--scenes")
    if wanted:
        unknown = [s for s in wanted if s not in dataset.scene_ids]
        if unknown:
            raise EvalInputError(f"scene(s) {unknown} not in {dataset.split_dir} (scenes: {dataset.scene_ids})")
    return [dataset.scene(s) for s in (wanted or dataset.scene_ids)]


def _chosen_models(dataset, annotated: set[int], args: argparse.Namespace) -> tuple[dict[int, Path], dict[int, str]]:
    """The model folder of each object to track (``--model`` overrides, else the default), and why others are
    not tracked."""
    overrides = _model_overrides(args.model)
    for oid in overrides:
        if oid not in annotated:
            raise EvalInputError(f"--model {oid}=...: object id {oid} is not annotated in the scenes "
                                 f"(annotated ids: {sorted(annotated)})")
    wanted = _int_list(args.objects, "--objects")
    unknown = [o for o in wanted or [] if o not in annotated]
    if unknown:
        raise EvalInputError(f"object id(s) {unknown} not annotated in the scenes (annotated ids: {sorted(annotated)})")
    models: dict[int, Path] = {}
    skipped: dict[int, str] = {}
    for oid in sorted(wanted or annotated):
        folder, why = (overrides[oid], "") if oid in overrides else _default_model(dataset, oid)
        if folder is None:
            if wanted:
                raise EvalInputError(f"object {oid}: {why}")
            skipped[oid] = why
            continue
        models[oid] = folder
    if not models:
        raise EvalInputError("no annotated object has a model: " + "; ".join(skipped.values()))
    return models, skipped


def _object_names(models: dict[int, Path]) -> dict[int, str]:
    names = {oid: _model_object_name(f) for oid, f in models.items()}
    by_name: dict[str, int] = {}
    for oid, name in names.items():
        if name in by_name:
            raise EvalInputError(f"objects {by_name[name]} and {oid} both use a model of {name}: track one at a time")
        by_name[name] = oid
    return names


def _scene_plan(sc, gt: dict, names: dict[int, str], objects: dict[int, ObjectSpec], init: str) -> ScenePlan:
    """One scene's plan: its cameras and ground truth, and a track per modelled object of its first image."""
    from rbpose.evaluation.bop_eval import init_box

    first = sc.image_ids[0]
    h, w = sc.frame(first, load_depth=False).rgb.shape[:2]
    cams = {im: sc.camera(im)[0] for im in sc.image_ids}
    plan = ScenePlan(sc.scene_id, camera_id(sc.scene_id), list(sc.image_ids), w, h, gt, cams)
    first_gt = sc.ground_truth(first)
    in_scene = {o for items in gt.values() for o, _ in items}
    for oid in sorted(o for o in names if o in in_scene):
        k = next((k for k, g in enumerate(first_gt) if g.obj_id == oid), None)
        if k is None:
            plan.skipped[oid] = f"not annotated in the first image ({first}) of the scene"
            continue
        if sum(g.obj_id == oid for g in first_gt) > 1:
            log.warning("scene %d: object %d has several instances; tracking the first", sc.scene_id, oid)
        g = first_gt[k]
        tp = TrackPlan(track_id(sc.scene_id, oid), oid, names[oid])
        if init == "first-pose":
            tp.pose = g.T_cam_obj
        else:
            try:
                tp.bbox = init_box(g.info, objects[oid].points, g.T_cam_obj, cams[first], w, h)
            except ValueError as exc:
                plan.skipped[oid] = f"no first box: {exc}"
                continue
        plan.tracks.append(tp)
    for oid, why in plan.skipped.items():
        log.warning("scene %d: object %d not tracked: %s", sc.scene_id, oid, why)
    return plan


def plan_evaluation(args: argparse.Namespace) -> EvalPlan:
    """Read the dataset, check the requested scenes / objects / models; everything the run needs."""
    from rbpose.scene.bop import BopDataset

    if args.fps < 0 or not math.isfinite(args.fps):
        raise EvalInputError(f"--fps must be >= 0 (0: as fast as possible), got {args.fps}")
    if args.particles < 1:
        raise EvalInputError(f"--particles must be >= 1, got {args.particles}")
    filter_params = _filter_params(args)
    per_frame = getattr(args, "per_frame", False)
    if args.init == "perturbed" and not per_frame:
        raise EvalInputError("--init perturbed starts every instance of every image: use it with --per-frame")
    if per_frame and args.init == "first-pose":
        raise EvalInputError("--per-frame starts from a box (--init first-box) or a perturbed pose (--init perturbed)")
    if per_frame and (args.steps < 1 or (args.max_images is not None and args.max_images < 1)):
        raise EvalInputError(f"--steps and --max-images must be >= 1, got {args.steps} and {args.max_images}")
    path = Path(args.dataset)
    if not path.exists():
        raise FileNotFoundError(f"dataset folder {path} not found")
    dataset = BopDataset(path, args.split)
    scenes = _chosen_scenes(dataset, args.scenes)
    gts = {sc.scene_id: {im: [(g.obj_id, g.T_cam_obj) for g in sc.ground_truth(im)] for im in sc.image_ids}
           for sc in scenes}
    annotated = {o for gt in gts.values() for items in gt.values() for o, _ in items}
    if not annotated:
        raise EvalInputError(f"no ground truth in scenes {[sc.scene_id for sc in scenes]} of {dataset.split_dir} "
                             "(scene_gt.json)")
    models, skipped = _chosen_models(dataset, annotated, args)
    names = _object_names(models)
    objects = {oid: _object_spec(dataset, oid, names[oid]) for oid in models}
    plans = [_scene_plan(sc, gts[sc.scene_id], names, objects, "first-pose" if per_frame else args.init)
             for sc in scenes]
    if not any(p.tracks for p in plans):
        raise EvalInputError("nothing to track: " + "; ".join(f"{o}: {w}" for p in plans for o, w in p.skipped.items()))
    for oid, spec in objects.items():
        _check_model_frame(dataset, oid, spec)
    repaired = sum(len(sc.reorthonormalised) for sc in scenes)
    if repaired:
        log.warning("%d ground-truth rotations were re-orthonormalised on reading (stored with limited precision)",
                    repaired)
    return EvalPlan(path.resolve(), dataset.split_dir, dataset.split, objects, models, plans, skipped, repaired,
                    filter_params)


def _check_model_frame(dataset, obj_id: int, spec: ObjectSpec) -> None:
    """Warn when the dataset's model frame visibly differs from the registry mesh a model was trained on
    (real YCB-V models are centred, the shipped YCB meshes are not): the estimates would then be offset."""
    from rbpose.scene.objects import UnknownObjectError, get_object

    try:
        info = get_object(spec.name)
    except (UnknownObjectError, ValueError):
        return
    centre_ds = 0.5 * (spec.points.min(axis=0) + spec.points.max(axis=0))
    centre_reg = np.asarray(info.bbox_min_m) + 0.5 * np.asarray(info.extents_m)
    offset = float(np.linalg.norm(centre_ds - centre_reg))
    if offset > 0.1 * spec.diameter_m:
        log.warning(
            "object %d: the dataset's model is %.1f mm away from the frame of the %s mesh the tracker uses; "
            "estimates will be offset (align the models first)", obj_id, offset * 1000, spec.name,
        )


# ------------------------------------------------------------------------------------------------- running


def _models_dir(plan: EvalPlan, root: Path) -> Path:
    """A models folder where every tracked object's model is found by name (the filter looks models up by
    object name in ``RBPOSE_MODELS``): links ``root/<object name> -> model folder``."""
    root.mkdir(parents=True, exist_ok=True)
    for oid, folder in plan.models.items():
        link = root / plan.objects[oid].name
        if not link.exists():
            link.symlink_to(folder.resolve(), target_is_directory=True)
    return root


def _filter_params(args: argparse.Namespace) -> dict:
    """The ``--param`` overrides, checked against the filter's parameters (EvalInputError naming the bad one)."""
    from rbpose.services.filter_worker import checked_params

    try:
        return checked_params(getattr(args, "param", []))
    except (ValueError, TypeError) as exc:
        raise EvalInputError(f"--param: {exc}") from None


@contextmanager
def running_services(plan: EvalPlan, args: argparse.Namespace, out: Path, recorder: bool = True):
    """A GPU worker and a filter worker (and, with ``recorder``, ``rbpose watch --record out/recording``), each
    its own process on a fresh loopback endpoint, serving the plan's models; yields ``(hub session, process
    group, TrackerClient)`` once the workers are up. Logs land in ``out/logs``."""
    from rbpose.client import TrackerClient

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="rbpose-eval-models-") as tmp:
        env = bus_env(endpoint)
        env["RBPOSE_MODELS"] = str(_models_dir(plan, Path(tmp)))
        hub_cfg = BusConfig(mode="peer", listen=(endpoint,), connect=(), multicast=False)
        echo = bool(getattr(args, "verbose", 0))
        with session(hub_cfg) as hub, ProcessGroup(env, out / "logs", echo=echo) as group:
            gpu_args = ["gpu-worker", "--id", "gpu0", *gpu_worker.lockstep_arguments(args.fps)]
            for name in sorted({s.name for s in plan.objects.values()}):
                gpu_args += ["--model", str(Path(tmp) / name)]
            group.start("gpu", gpu_args)
            group.start("filter", ["filter-worker", "--id", "filter0", "--particles", str(args.particles),
                                   "--seed", str(args.seed), "--in-flight", str(getattr(args, "in_flight", 1)),
                                   *filter_worker.budget_arguments(getattr(args, "budget", None), args.fps),
                                   *filter_worker.lockstep_arguments(args.fps),
                                   *(f"--param={p}" for p in getattr(args, "param", []))])
            if recorder:
                group.start("consumer", ["watch", "--record", str(out / "recording"), "--quiet"])
            with TrackerClient(session=hub) as client:
                end = time.monotonic() + args.start_timeout
                while not (client.workers() and client.filters()):
                    if group.failed():
                        raise ServicesFailed(group.failed())
                    if time.monotonic() > end:
                        raise TimeoutError(f"the services did not start in {args.start_timeout:.0f} s "
                                           f"(see {out / 'logs'})")
                    time.sleep(0.1)
                yield hub, group, client


class ServicesFailed(RuntimeError):
    """Service processes of an evaluation exited early (``names``; their logs are in ``<out>/logs``)."""

    def __init__(self, names: list[str]) -> None:
        super().__init__(f"processes failed: {names}")
        self.names = names


def play(plan: EvalPlan, args: argparse.Namespace, out: Path) -> list[str]:
    """Run the services and play every scene; the recording lands in ``out/recording``. Returns the names of
    the processes that failed (empty when all went well)."""
    from tqdm import tqdm

    stop = StopFlag()
    try:
        with running_services(plan, args, out) as (_, group, client):
            last_frame: dict[str, int] = {}
            last_pose_s = [time.monotonic()]

            def on_pose(est) -> None:
                last_frame[est.track] = max(last_frame.get(est.track, -1), est.frame_id)
                last_pose_s[0] = time.monotonic()

            sub = client.on_pose(on_pose)
            for sp in plan.scenes:
                if stop.is_set() or group.failed():
                    break
                if not sp.tracks:
                    continue
                for tp in sp.tracks:
                    client.start(tp.track, tp.object, sp.camera, pose=tp.pose, bbox=tp.bbox,
                                 image_size=(sp.width, sp.height))
                name = f"camera-{sp.scene_id}"
                group.start(name, ["camera", "--source", "bop", "--path", str(plan.camera_path), "--scene",
                                   str(sp.scene_id), "--camera", sp.camera, "--fps", str(args.fps),
                                   "--wait-roles", "gpu,filter,consumer",
                                   *depth_arguments(args),
                                   # as fast as possible = each frame once its poses are out (lockstep)
                                   *(["--lockstep", "10"] if args.fps == 0 else [])])
                n = len(sp.image_ids)
                with tqdm(total=n, desc=f"scene {sp.scene_id}", unit="frame", file=sys.stderr) as bar:
                    while group.alive(name) and not stop.is_set() and not group.failed():
                        time.sleep(0.2)
                        done = max((last_frame.get(tp.track, -1) for tp in sp.tracks), default=-1) + 1
                        bar.update(done - bar.n)
                    # Let the last poses arrive: until every track answered the last frame, or 1 s of quiet.
                    settle = time.monotonic() + 10.0
                    while time.monotonic() < settle and not stop.is_set():
                        if all(last_frame.get(tp.track, -1) >= n - 1 for tp in sp.tracks):
                            break
                        if time.monotonic() - last_pose_s[0] > 1.0:
                            break
                        time.sleep(0.05)
                    done = max((last_frame.get(tp.track, -1) for tp in sp.tracks), default=-1) + 1
                    bar.update(done - bar.n)
                for tp in sp.tracks:
                    client.stop(tp.track)
            sub.close()
            time.sleep(0.5)  # let the recorder write the last poses
            if stop.is_set():
                raise KeyboardInterrupt
            return group.failed()
    except ServicesFailed as exc:
        return exc.names


# ------------------------------------------------------------------------------------------------- scoring


HOLD_LAST_S = 0.5
"""Real time: a frame without its own pose is scored with the pose a consumer held then, if at most this old
(the demo's rule; ``rbpose eval`` also reports the strict figure, where such a frame is a miss)."""


def hold_frames(fps: float) -> int:
    """Frames a held pose may be old at ``fps`` (0 = lockstep: every frame has its own pose, nothing held)."""
    return int(math.floor(HOLD_LAST_S * fps + 1e-9)) if fps > 0 else 0


def score_run(plan: EvalPlan, out: Path, bop_metrics: bool = True, hold: int = 0) -> tuple[list, list, dict]:
    """Estimates (BOP rows), scored frames and the estimates' statuses of the recording in ``out/recording``;
    ``hold`` frames: see :func:`rbpose.evaluation.bop_eval.estimates_from_poses`."""
    from rbpose.evaluation.bop_eval import estimates_from_poses
    from rbpose.evaluation.tracking import Recording

    rec = Recording.load(out / "recording")
    tracks = {tp.track: (sp.scene_id, tp.obj_id) for sp in plan.scenes for tp in sp.tracks}
    image_ids = {sp.scene_id: sp.image_ids for sp in plan.scenes}
    estimates, statuses = estimates_from_poses(rec.poses, tracks, image_ids, hold_frames=hold)
    return estimates, score_estimates(plan, estimates, statuses, bop_metrics), statuses


def score_estimates(plan: EvalPlan, estimates: list, statuses: dict, bop_metrics: bool = True) -> list:
    """The scored frames of every scene of ``plan`` given ``estimates`` (a frame without one is a miss)."""
    from tqdm import tqdm

    from rbpose.evaluation.bop_eval import score_scene

    frames = []
    for sp in tqdm(plan.scenes, desc="scoring", unit="scene", file=sys.stderr, disable=len(plan.scenes) < 2):
        tracked = {tp.obj_id: plan.objects[tp.obj_id] for tp in sp.tracks}
        frames += score_scene(sp.scene_id, sp.ground_truth, sp.cameras, estimates, tracked, statuses,
                              image_width=sp.width, bop_metrics=bop_metrics)
    return frames


def real_time_figures(strict_frames: list, frames: list) -> dict:
    """What a real-time run adds to the metrics: the strict figures (a frame without its own pose is a miss)
    and the fraction of frames that had their own pose."""
    from rbpose.evaluation.bop_eval import summarise_eval

    n = len(frames)
    own = sum(1 for f in frames if f.record.status not in ("held", "missing"))
    strict = summarise_eval(strict_frames)
    return {
        "hold_last_s": HOLD_LAST_S,
        "frames_with_own_pose_fraction": round(own / n, 4) if n else None,
        "frames_held_fraction": round(sum(1 for f in frames if f.record.status == "held") / n, 4) if n else None,
        "strict": {"all": strict["all"], "mean_over_objects": strict["mean_over_objects"]},
    }


def write_outputs(plan: EvalPlan, args: argparse.Namespace, out: Path, estimates: list, frames: list) -> dict:
    """Write results.csv, metrics.json, per-scene frame errors and the plots; return the metrics."""
    from rbpose.evaluation.bop_eval import summarise_eval
    from rbpose.evaluation.results import write_bop_csv, write_frame_errors_csv
    from rbpose.evaluation.tracking import Recording, timing

    write_bop_csv(out / "results.csv", estimates)
    metrics = summarise_eval(frames)
    tm = timing(Recording.load(out / "recording"))
    report = {
        "dataset": str(plan.dataset_path),
        "split": plan.split,
        "init": args.init,
        "fps": args.fps,
        "particles": args.particles,
        "filter_params": plan.filter_params,
        "scenes": [sp.scene_id for sp in plan.scenes],
        "object_ids": {spec.name: oid for oid, spec in sorted(plan.objects.items())},
        "models": {str(oid): str(f) for oid, f in sorted(plan.models.items())},
        "symmetric_objects": [spec.name for spec in plan.objects.values() if spec.symmetric],
        "skipped": {
            **{f"obj_{oid}": why for oid, why in plan.skipped_objects.items()},
            **{f"scene_{sp.scene_id}/obj_{oid}": why for sp in plan.scenes for oid, why in sp.skipped.items()},
        },
        "estimates": len(estimates),
        "ground_truth_reorthonormalised": plan.gt_reorthonormalised,
        **metrics,
        "timing": {k: tm[k] for k in ("frames", "frame_rate_hz", "poses", "pose_rate_hz", "latency_ms",
                                      "poses_by_status")},
    }
    (out / "metrics.json").write_text(json.dumps(report, indent=2))
    for sp in plan.scenes:
        sframes = [f for f in frames if f.scene_id == sp.scene_id]
        if not sframes:
            continue
        folder = out / f"scene_{sp.scene_id:06d}"
        write_frame_errors_csv(folder / "frame_errors.csv", [f.record for f in sframes])
        if args.plots:
            _scene_plots(folder, sp, sframes, plan)
    if args.plots and frames:
        from rbpose.evaluation.plots import plot_accuracy_curves

        curves = {}
        for name in sorted({f.record.object_name for f in frames}):
            recs = [f.record for f in frames if f.record.object_name == name]
            curves[f"{name} ADD"] = np.array([r.add_m for r in recs])
            curves[f"{name} ADD-S"] = np.array([r.adds_m for r in recs])
        plot_accuracy_curves(out / "accuracy.png", curves, title="accuracy vs threshold")
    return report


def _scene_plots(folder: Path, sp: ScenePlan, frames: list, plan: EvalPlan) -> None:
    from rbpose.evaluation.plots import plot_errors, plot_trajectory

    for tp in sp.tracks:
        fs = sorted((f for f in frames if f.obj_id == tp.obj_id), key=lambda f: f.im_id)
        if not fs:
            continue
        nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)
        label = f"scene {sp.scene_id}, {tp.object} (obj {tp.obj_id})"
        plot_trajectory(
            folder / f"obj_{tp.obj_id:06d}_trajectory.png",
            [f.im_id for f in fs],
            np.array([f.estimate.t_m if f.estimate is not None else nan3 for f in fs]),
            np.array([f.gt_t for f in fs]),
            np.array([f.estimate.R if f.estimate is not None else nan33 for f in fs]),
            np.array([f.gt_R for f in fs]),
            title=f"{label}: estimate vs ground truth",
            time_label="image id",
        )
        plot_errors(
            folder / f"obj_{tp.obj_id:06d}_errors.png",
            [f.im_id for f in fs],
            [f.record.translation_error_m for f in fs],
            [f.record.rotation_error_deg for f in fs],
            status=[f.status for f in fs],
            title=f"{label}: errors",
            frame_label="image id",
        )


def _table(report: dict) -> str:
    rows = [f"{'object':<24}{'frames':>7}{'ADD AUC':>9}{'ADD-S AUC':>11}{'ADD(-S)<.1d':>13}{'rot° med':>10}"
            f"{'trans mm med':>14}"]

    def fmt(x, scale=1.0, spec=".1f"):
        return "-" if x is None else format(x * scale, spec)

    for name, s in [*report["objects"].items(), ("all", report["all"])]:
        rows.append(f"{name:<24}{s['frames']:>7}{fmt(s['add_auc']):>9}{fmt(s['adds_auc']):>11}"
                    f"{fmt(s['add_or_adds_01d']):>13}{fmt(s['rotation_error_deg_median']):>10}"
                    f"{fmt(s['translation_error_m_median'], 1000):>14}")
    return "\n".join(rows)


def run(args: argparse.Namespace) -> int:
    from rbpose.aae.codebook_build import ensure_codebook

    plan = plan_evaluation(args)
    out = Path(args.out) if args.out else runs_dir() / datetime.now().strftime("eval-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    for folder in plan.models.values():  # a model that ships no codebook gets it now, not in the worker's start
        ensure_codebook(folder)
    if args.per_frame:
        from rbpose.services.tools import eval_still

        print(f"rbpose eval --per-frame: {plan.dataset_path}, init {args.init}, {args.steps} steps per instance "
              f"-> {out}", file=sys.stderr, flush=True)
        report = eval_still.run(plan, args, out)
        print(json.dumps(report, indent=2) if args.json else eval_still.table(report))
        print(f"rbpose eval: wrote {out}", file=sys.stderr, flush=True)
        return 0
    n_tracks = sum(len(sp.tracks) for sp in plan.scenes)
    print(f"rbpose eval: {plan.dataset_path} ({plan.split}), {len(plan.scenes)} scene(s), {n_tracks} track(s), "
          f"init {args.init}, {args.fps:g} fps -> {out}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    failed = play(plan, args, out)
    if failed:
        print(f"rbpose eval: processes failed: {failed} (see {out / 'logs'})", file=sys.stderr)
        return 1
    hold = hold_frames(args.fps)
    estimates, frames, statuses = score_run(plan, out, args.bop_metrics, hold=hold)
    report = write_outputs(plan, args, out, estimates, frames)
    if hold:  # real time: the held-pose figure above, the strict one beside it (held estimates left out)
        own = [e for e in estimates if statuses[(e.scene_id, e.im_id, e.obj_id)] != "held"]
        strict_frames = score_estimates(plan, own, statuses, bop_metrics=False)
        report["real_time"] = real_time_figures(strict_frames, frames)
    report["wall_s"] = round(time.monotonic() - t0, 1)
    (out / "metrics.json").write_text(json.dumps(report, indent=2))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(_table(report))
    print(f"rbpose eval: wrote {out}", file=sys.stderr, flush=True)
    return 0

