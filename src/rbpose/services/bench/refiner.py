"""``rbpose bench refiner``: the region-based refiner *alone* on the hard-scene benchmark (JSON to stdout).

The other side of ``rbpose bench accuracy`` (the filter, with the refinement fused, through the real services):
the same cached scenes (``rbpose.scene.hard_scenes``), each kind's target started at its ground truth on the
first frame and refined frame by frame from the previous refined pose, histograms carried — no particles, no
recovery (docs/algorithm.md §15). In process, lockstep. Per kind: ADD / ADD-S AUC (YCB, 10 cm), ADD(-S) < 0.1 d
and the refiner's median CPU ms per frame.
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


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rbpose.common.paths import model_folder
    from rbpose.evaluation.metrics import auc_ycb
    from rbpose.region.refiner import RegionRefiner
    from rbpose.region.viewpoints import ensure_viewpoint_model
    from rbpose.scene.bop import BopScene, read_ply_points
    from rbpose.scene.hard_scenes import FAMILIES, ensure_dataset, kinds_by_name
    from rbpose.scene.objects import get_object
    from rbpose.services.bench.accuracy import machine_info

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
