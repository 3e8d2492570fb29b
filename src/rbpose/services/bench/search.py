"""``rbpose bench search``: how often a detector-free global search starts a track on the object.

On the hard-scene benchmark's own scenes (``rbpose.scene.hard_scenes``, the same cache as ``rbpose bench
accuracy``), every ``--every``-th frame on which the kind's target is at least ``--min-visible`` visible gets a
fresh track (no level, so no probation) that runs exactly what a lost track runs (docs/algorithm.md §11.3): the
filter's :meth:`~rbpose.filter_worker.rbpf.RBPFTracker.global_search_plan` scored on that frame by the GPU
worker's own :class:`~rbpose.gpu_worker.scorer.Scorer` (in process, CPU or CUDA as the worker would choose), then
:meth:`~rbpose.filter_worker.rbpf.RBPFTracker.accept_global_search`, and the refinement plan it leaves scored on
the next frame. The estimate after that frame is compared with the ground truth: a find is **right** when it puts
the track where tracking converges — its projected origin within ``--right`` (0.25) of the object's projected
diameter from the true one and its depth within ``--depth-within`` (15 %) — **wrong** otherwise; a frame whose
search finds nothing is a **miss**.

This isolates the search from the rest of a track's life (probation, the rejection memory, motion): one number per
setting, computed in about a minute, that says whether a change to the search finds the object more often. The
search is what re-acquires a track after a loss, so a wrong find there costs the hard scenes' recovery. Pass
``--param NAME=VALUE`` (as ``rbpose bench accuracy``) to measure another setting. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from rbpose.common.machine import machine_info

__all__ = ["add_arguments", "find_errors", "run", "search_frame"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rbpose.scene.hard_scenes import KINDS

    parser.add_argument("--kinds", help="comma-separated kinds (default all: " + ",".join(k.name for k in KINDS) + ")")
    parser.add_argument("--seeds", type=int, default=3, help="seeds (scenes) per kind (default 3)")
    parser.add_argument("--first-seed", type=int, default=0, dest="first_seed",
                        help="the first scene of each kind: 0 (default) the development scenes, 3 the held-out ones")
    parser.add_argument("--frames", type=int, default=240, help="frames per scene (default 240, the benchmark's)")
    parser.add_argument("--every", type=int, default=20, help="search every this many frames (default 20)")
    parser.add_argument("--min-visible", type=float, default=0.5, dest="min_visible",
                        help="only frames where the target is at least this visible (default 0.5)")
    parser.add_argument("--right", type=float, default=0.25,
                        help="a find is right within this fraction of the object's projected diameter in the image "
                             "(default 0.25) ...")
    parser.add_argument("--depth-within", type=float, default=0.15, dest="depth_within",
                        help="... and this relative depth error (default 0.15)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="filter parameter (repeatable; as rbpose eval --param)")
    parser.add_argument("--models", help="folder of model folders to use instead of the shipped ones")
    parser.add_argument("--cache", help="scene cache (default <assets>/bench_accuracy)")
    parser.add_argument("--device", help="scorer device (default: as the GPU worker chooses)")
    parser.add_argument("--json-out", help="also write the JSON report here")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def search_frame(tracker, scorer, name: str, frame, after, dt: float) -> dict[str, Any]:
    """One global search by ``tracker`` (fresh) on ``frame`` (a :class:`rbpose.scene.bop.BopFrame`), its refinement
    scored on the next frame ``after``; ``scorer`` a :class:`rbpose.gpu_worker.scorer.Scorer` holding ``name``.
    Returns ``found`` (bool), ``similarity`` (the grid's best), ``rois`` (RoIs scored) and, when found, the estimate
    after the refinement frame: ``translation`` (3,) m (the object's origin, as the track reports it)."""
    from rbpose.gpu_worker.scorer import ScoreJob

    def scored(plan, image, K):
        job = ScoreJob(name, image, K, plan.translations, plan.support, plan.top_k)
        return scorer.score([job])[0]

    h, w = frame.rgb.shape[:2]
    plan = tracker.global_search_plan(w, h, frame.im_id)
    reply = scored(plan, frame.rgb, frame.K)
    out: dict[str, Any] = {"found": tracker.accept_global_search(reply, frame.im_id),
                           "similarity": float(np.max(reply.best)), "rois": int(plan.translations.shape[0])}
    if out["found"]:
        refine = tracker.plan(dt, after.im_id)
        if refine is not None:
            tracker.update(scored(refine, after.rgb, after.K), after.im_id)
            out["rois"] += int(refine.translations.shape[0])
        out["translation"] = tracker.estimate().translation
    return out


def find_errors(t: np.ndarray, t_true: np.ndarray, K: np.ndarray, diameter_m: float) -> dict[str, float]:
    """How far a find's translation ``t`` (3,) m is from ``t_true`` (3,) m: ``image_error``, the distance of their
    projections (camera ``K`` (3, 3)) as a fraction of the object's projected diameter at the true depth, and
    ``depth_error``, |z − z_true| / z_true."""
    uv = (K @ t)[:2] / t[2]
    uv_true = (K @ t_true)[:2] / t_true[2]
    return {"image_error": round(float(np.linalg.norm(uv - uv_true) / (K[0, 0] * diameter_m / t_true[2])), 3),
            "depth_error": round(float(abs(t[2] - t_true[2]) / t_true[2]), 3)}


def _rates(rows: list[dict]) -> dict[str, Any]:
    n = len(rows)
    right = [r for r in rows if r["right"]]
    found = [r for r in rows if r["found"]]
    img, dep = [r["image_error"] for r in right], [r["depth_error"] for r in right]
    return {"searches": n, "right": len(right), "wrong": len(found) - len(right), "missed": n - len(found),
            "right_rate": round(len(right) / n, 3) if n else None,
            "wrong_rate": round((len(found) - len(right)) / n, 3) if n else None,
            "right_image_error_median": round(float(np.median(img)), 3) if img else None,
            "right_depth_error_median": round(float(np.median(dep)), 3) if dep else None,
            "rois_per_search": round(float(np.mean([r["rois"] for r in rows])), 1) if n else None}


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rbpose.aae.codebook import RotationCodebook
    from rbpose.common.paths import model_folder
    from rbpose.filter_worker.params import FilterParams
    from rbpose.filter_worker.rbpf import RBPFTracker
    from rbpose.filter_worker.scheduler import ModelCatalog
    from rbpose.gpu_worker.scorer import Scorer
    from rbpose.scene.assets import ensure_assets
    from rbpose.scene.bop import BopDataset
    from rbpose.scene.hard_scenes import FAMILIES, ensure_dataset, kinds_by_name
    from rbpose.scene.objects import get_object
    from rbpose.services.filter_worker import checked_params

    if args.seeds < 1 or args.first_seed < 0 or args.frames < 2 or args.every < 1 or not 0 <= args.min_visible <= 1:
        raise ValueError("--seeds >= 1, --first-seed >= 0, --frames >= 2, --every >= 1, 0 <= --min-visible <= 1")
    try:
        params = FilterParams().override(**checked_params(args.param))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--param: {exc}") from None
    kinds = kinds_by_name([k.strip() for k in args.kinds.split(",") if k.strip()] if args.kinds else None)
    t0 = time.monotonic()
    ensure_assets(progress=not args.quiet)
    cache = Path(args.cache) if args.cache else None
    folder = (lambda n: Path(args.models) / n) if args.models else model_folder
    catalog, models = ModelCatalog(), {}  # codebooks and rotation graphs as the filter worker loads them
    rows: list[dict] = []
    for kind in kinds:
        fam = FAMILIES[kind.family]
        dataset = ensure_dataset(fam, args.frames, args.first_seed + args.seeds, cache=cache, progress=not args.quiet)
        if kind.object not in models:
            if args.models:
                catalog.add(kind.object, RotationCodebook.load(folder(kind.object)), params)
            models[kind.object] = (Scorer.from_model_folders([folder(kind.object)], device=args.device),
                                   float(get_object(kind.object).diameter_m))
        (cb, graph), (scorer, diameter) = catalog.get(kind.object, params), models[kind.object]
        dt = 1.0 / fam.config(args.frames).fps
        bop = BopDataset(dataset)
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            scene = bop.scene(seed)
            ids = range(0, min(len(scene), args.frames) - 1, args.every)
            for im_id in tqdm(ids, desc=f"{kind.name} seed {seed}", disable=args.quiet, leave=False):
                frame = scene.frame(im_id, load_depth=False)
                gt = [g for g in frame.gt if g.name == kind.object]
                if not gt or (gt[0].visib_fract or 0.0) < args.min_visible:
                    continue
                tracker = RBPFTracker(cb, frame.K, params, np.random.default_rng([seed, im_id]), graph)
                after = scene.frame(im_id + 1, load_depth=False)
                res = search_frame(tracker, scorer, kind.object, frame, after, dt)
                truth = next(g for g in after.gt if g.name == kind.object).T_cam_obj
                row = {"kind": kind.name, "seed": seed, "frame": im_id, "found": res["found"],
                       "similarity": round(res["similarity"], 4), "rois": res["rois"], "image_error": None,
                       "depth_error": None}
                if res["found"]:
                    row.update(find_errors(res["translation"], truth[:3, 3], after.K, diameter))
                row["right"] = bool(res["found"] and row["image_error"] <= args.right
                                    and row["depth_error"] <= args.depth_within)
                rows.append(row)
    report = {"bench": "search", "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
              "filter_params": list(args.param), "seeds": args.seeds, "first_seed": args.first_seed,
              "every": args.every, "min_visible": args.min_visible, "right_image": args.right,
              "right_depth": args.depth_within,
              "machine": machine_info(), "wall_s": round(time.monotonic() - t0, 1),
              "pooled": _rates(rows),
              "kinds": {k.name: _rates([r for r in rows if r["kind"] == k.name]) for k in kinds},
              "searches": rows}
    text = json.dumps(report, indent=1)
    if args.json_out:
        Path(args.json_out).write_text(text)
    print(text)
    return 0
