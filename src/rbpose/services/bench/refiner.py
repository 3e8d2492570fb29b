"""``rbpose bench refiner``: the region-based refiner *alone* on the hard-scene benchmark (JSON to stdout).

The other side of ``rbpose bench accuracy`` (the filter, with the refinement fused, through the real services):
the same cached scenes (``rbpose.scene.hard_scenes``), each kind's target started at its ground truth on the
first frame and refined frame by frame from the previous refined pose, histograms carried — no particles, no
recovery (docs/algorithm.md §15). In process, lockstep. Per kind: ADD / ADD-S AUC (YCB, 10 cm), ADD(-S) < 0.1 d
and the refiner's median CPU ms per frame.

``--dataset BOP_DIR --objects 1,5,6,9``: the still camera of ``rbpose eval --per-frame --init perturbed`` for the
refiner alone — every annotated instance of ``--max-images`` images started at its ground truth moved
``--perturb-cm`` / ``--perturb-deg`` (the same seeded perturbation) and refined ``--steps`` times on its image;
per object the median error / diameter by step and the final ADD(-S) < 0.1 d (the models' ``lmo_*`` folders
for LM-O ids, else ``--model OBJ_ID=DIR``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

__all__ = ["add_arguments", "run", "refine_scene"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rbpose.scene.hard_scenes import KINDS

    parser.add_argument("--kinds", help="comma-separated kinds (default all: " + ",".join(k.name for k in KINDS) + ")")
    parser.add_argument("--seeds", type=int, default=3, help="scenes per kind (default 3)")
    parser.add_argument("--frames", type=int, default=240, help="frames per scene (default 240)")
    parser.add_argument("--cache", help="scene cache (default <assets>/bench_accuracy)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--dataset", help="a BOP dataset: the still-camera mode on its images instead")
    parser.add_argument("--objects", default="1,5,6,9", help="still camera: BOP object ids (default 1,5,6,9)")
    parser.add_argument("--model", action="append", default=[], metavar="OBJ_ID=DIR",
                        help="still camera: model folder (or name) of an object (default: the shipped lmo_* model)")
    parser.add_argument("--max-images", type=int, default=25, help="still camera: evenly spaced images")
    parser.add_argument("--steps", type=int, default=30, help="still camera: refinements per instance")
    parser.add_argument("--perturb-cm", type=float, default=2.0)
    parser.add_argument("--perturb-deg", type=float, default=15.0)
    parser.add_argument("--seed", type=int, default=0)


def refine_scene(scene, obj_id: int, refiner, points: np.ndarray, symmetric: bool) -> dict:
    """Errors (m, per frame) and CPU ms of the refiner alone over one BOP scene from the first frame's truth."""
    from rbpose.evaluation.metrics import add_error, adds_error

    T, hist = None, None
    add, adds, cpu = [], [], []
    for im in scene.image_ids:
        frame = scene.frame(im, load_depth=False)
        gt = next((g.T_cam_obj for g in frame.gt if g.obj_id == obj_id), None)
        if gt is None:
            continue
        T = gt if T is None else T
        c0 = time.process_time()
        res = refiner.refine(frame.rgb, frame.K, T, hist)
        cpu.append(time.process_time() - c0)
        T, hist = res.pose, res.histograms
        add.append(add_error(points, T[:3, :3], T[:3, 3], gt[:3, :3], gt[:3, 3]))
        adds.append(adds_error(points, T[:3, :3], T[:3, 3], gt[:3, :3], gt[:3, 3]))
    return {"add_m": add, "adds_m": adds, "cpu_ms": [1e3 * c for c in cpu], "symmetric": symmetric}


LMO_MODELS = {1: "lmo_ape", 5: "lmo_can", 6: "lmo_cat", 8: "lmo_driller", 9: "lmo_duck", 10: "lmo_eggbox",
              11: "lmo_glue", 12: "lmo_holepuncher"}


def still_camera(args: argparse.Namespace) -> dict:
    """The refiner alone on a still image per instance (module docstring)."""
    from rbpose.common.paths import model_folder
    from rbpose.evaluation.metrics import add_error, adds_error
    from rbpose.region.refiner import RegionRefiner
    from rbpose.region.viewpoints import ensure_viewpoint_model
    from rbpose.scene.bop import BopDataset
    from rbpose.services.tools.eval_still import chosen_images, perturbed_pose

    ds = BopDataset(args.dataset)
    given = dict(item.split("=", 1) for item in args.model)
    rng = np.random.default_rng(args.seed)
    out: dict = {}
    for oid in [int(x) for x in args.objects.split(",") if x.strip()]:
        folder = model_folder(given.get(str(oid), LMO_MODELS.get(oid, "")))
        refiner = RegionRefiner(ensure_viewpoint_model(folder, progress=False))
        pts = ds.model_points(oid)
        pts = pts[np.random.default_rng(0).choice(len(pts), min(2000, len(pts)), replace=False)]
        d = ds.diameter_m(oid)
        by_step, final = [], []
        for scene in ds.scenes():
            for im in chosen_images(scene.image_ids, args.max_images):
                frame = scene.frame(im, load_depth=False)
                gt = next((g.T_cam_obj for g in frame.gt if g.obj_id == oid), None)
                if gt is None:
                    continue
                T, hist, errs = perturbed_pose(gt, rng, args.perturb_cm / 100.0, args.perturb_deg), None, []
                for _ in range(args.steps):
                    res = refiner.refine(frame.rgb, frame.K, T, hist)
                    T, hist = res.pose, res.histograms
                    e = add_error(pts, T[:3, :3], T[:3, 3], gt[:3, :3], gt[:3, 3])
                    if refiner.model.object_name in ("lmo_eggbox", "lmo_glue"):
                        e = adds_error(pts, T[:3, :3], T[:3, 3], gt[:3, :3], gt[:3, 3])
                    errs.append(e / d)
                by_step.append(errs)
                final.append(errs[-1])
        med = np.median(np.asarray(by_step), axis=0) if by_step else np.zeros(0)
        out[folder.name] = {"instances": len(final),
                            "median_error_over_diameter_by_step": [round(float(x), 4) for x in med],
                            "final_below_0.1d_fraction": round(float(np.mean(np.asarray(final) < 0.1)), 4)
                            if final else None}
    return out


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rbpose.common.machine import machine_info
    from rbpose.common.paths import model_folder
    from rbpose.evaluation.metrics import auc_ycb
    from rbpose.region.refiner import RegionRefiner
    from rbpose.region.viewpoints import ensure_viewpoint_model
    from rbpose.scene.bop import BopScene, read_ply_points
    from rbpose.scene.hard_scenes import FAMILIES, ensure_dataset, kinds_by_name
    from rbpose.scene.objects import get_object

    if args.dataset:
        print(json.dumps({"bench": "refiner", "what": "the refiner alone, still camera from a perturbed pose",
                          "dataset": args.dataset, "steps": args.steps, "max_images": args.max_images,
                          "perturbation": {"cm": args.perturb_cm, "deg": args.perturb_deg},
                          "machine": machine_info(), "objects": still_camera(args)}, indent=1))
        return 0
    kinds = kinds_by_name([k.strip() for k in args.kinds.split(",") if k.strip()] if args.kinds else None)
    out = {"bench": "refiner", "what": "the region-based refiner alone from the first frame's ground truth",
           "seeds": args.seeds, "frames": args.frames, "machine": machine_info(), "kinds": {}}
    for kind in tqdm(kinds, desc="kinds", disable=args.quiet):
        root = ensure_dataset(FAMILIES[kind.family], args.frames, args.seeds, cache=args.cache,
                              progress=not args.quiet)
        info = get_object(kind.object)
        refiner = RegionRefiner(ensure_viewpoint_model(model_folder(kind.object), progress=False))
        pts = read_ply_points(root / "models" / f"obj_{info.bop_id:06d}.ply") / 1000.0
        pts = pts[np.random.default_rng(0).choice(len(pts), min(2000, len(pts)), replace=False)]
        symmetric = info.symmetry != "none"
        scenes = [refine_scene(BopScene(root / "test" / f"{s:06d}"), info.bop_id, refiner, pts, symmetric)
                  for s in range(args.seeds)]
        add = np.concatenate([s["adds_m"] if symmetric else s["add_m"] for s in scenes])
        out["kinds"][kind.name] = {
            "object": kind.object,
            "frames": int(add.size),
            "add_auc": round(auc_ycb(np.concatenate([s["add_m"] for s in scenes])), 2),
            "adds_auc": round(auc_ycb(np.concatenate([s["adds_m"] for s in scenes])), 2),
            "add_or_adds_01d": round(100.0 * float(np.mean(add < 0.1 * info.diameter_m)), 2),
            "per_scene_add_auc": [round(auc_ycb(s["add_m"]), 2) for s in scenes],
            "median_cpu_ms": round(float(np.median(np.concatenate([s["cpu_ms"] for s in scenes]))), 2),
        }
    every = [v for v in out["kinds"].values()]
    out["mean_add_auc"] = round(float(np.mean([v["add_auc"] for v in every])), 2)
    out["mean_adds_auc"] = round(float(np.mean([v["adds_auc"] for v in every])), 2)
    print(json.dumps(out, indent=1))
    return 0
