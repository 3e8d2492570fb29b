"""``rbpose bench filter``: CPU time of one filter step (plan + update + estimate), JSON to stdout.

The scores come from the synthetic measurement model (:mod:`rbpose.filter_worker.synthetic`) for a moving
object and are computed outside the timed region: the figure is everything the filter process does per frame
except waiting for the scorer (see :func:`bench_step` for the replay that separates the two). Scenarios:
the default parameters (the support settles where the posterior has mass) and supports forced to a fixed
size (``support_min_mass`` 0, ``support_max_size`` S) to bound the cost of a wide posterior; particle
counts 50 / 100 / 200 / 400 on a ~15,000-rotation codebook (10° grid).

``refiner``: the region-based refiner's time per track per frame (docs/algorithm.md §15; it runs in the GPU
worker, on its CPU without a GPU): a shipped model's object rendered moving over a textured background and
refined frame by frame from the previous refined pose, as a track's chain does (:func:`bench_refiner`);
process CPU ms per call on one thread, and the chain's final error.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

__all__ = ["add_arguments", "run", "bench_step"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--spacing-deg", type=float, default=10.0, help="grid spacing (10° ≈ 14,868)")
    parser.add_argument("--neighbours", type=int, default=12, help="k of the codebook neighbour lists")
    parser.add_argument("--frames", type=int, default=40, help="timed frames per scenario")
    parser.add_argument("--warmup", type=int, default=10, help="untimed frames before timing")
    parser.add_argument("--particles", type=int, nargs="+", default=[50, 100, 200, 400])
    parser.add_argument("--supports", type=int, nargs="+", default=[300, 1000, 2000],
                        help="forced support sizes (support_max_size with support_min_mass 0)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--refiner-object", default="006_mustard_bottle",
                        help="shipped model whose refiner is timed (its viewpoint model is built if missing)")
    parser.add_argument("--refiner-frames", type=int, default=60, help="rendered frames for the refiner (0: skip)")


def _true_pose(k: int, R0: np.ndarray) -> np.ndarray:
    from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix

    R = axis_angle_to_matrix(np.array([0.0, 0.03 * k, 0.015 * k])) @ R0
    t = np.array([0.05 + 0.002 * k, -0.03 + 0.001 * k, 0.8 + 0.002 * k])
    return pose_matrix(R, t)


def bench_step(codebook, graph, K, params, frames: int, warmup: int, seed: int) -> dict:
    """Median / p90 ms of plan + update + estimate over ``frames`` frames, with support sizes.

    The closed loop runs once with the synthetic scorer between filter steps (``closed_loop_*``, wall
    time: the scorer's large arrays evict the caches, as other work in a busy process would); its replies
    are recorded and replayed to an identically seeded tracker, whose plans are then identical, to time the
    filter alone: ``median_ms`` / ``p90_ms`` are process CPU time (robust on a shared machine),
    ``wall_median_ms`` wall time.
    """
    from rbpose.common.geometry import random_rotations
    from rbpose.filter_worker.rbpf import RBPFTracker
    from rbpose.filter_worker.synthetic import SyntheticSimilarity

    rng = np.random.default_rng(seed)
    model = SyntheticSimilarity(codebook, K)
    R0 = random_rotations(1, rng)[0]
    replies, sizes, cold = [], [], []
    tracker = RBPFTracker(codebook, K, params, np.random.default_rng(seed + 1), graph=graph)
    tracker.init_from_pose(_true_pose(0, R0))
    for k in range(warmup + frames):
        t0 = time.perf_counter()
        plan = tracker.plan(1.0 / 30.0, k)
        if plan is None:
            raise RuntimeError(f"the benchmark track was lost on frame {k}")
        t1 = time.perf_counter()
        result = model.score(plan.translations, plan.support, _true_pose(k, R0), rng, plan.top_k)
        t2 = time.perf_counter()
        tracker.update(result, k)
        tracker.estimate()
        t3 = time.perf_counter()
        replies.append(result)
        sizes.append(plan.support.size)
        cold.append(t1 - t0 + t3 - t2)
    status = tracker.status
    tracker = RBPFTracker(codebook, K, params, np.random.default_rng(seed + 1), graph=graph)
    tracker.init_from_pose(_true_pose(0, R0))
    parts, walls = [], []
    cpu = time.process_time
    for k in range(warmup + frames):
        w0, c0 = time.perf_counter(), cpu()
        plan = tracker.plan(1.0 / 30.0, k)
        c1 = cpu()
        tracker.update(replies[k], k)
        c2 = cpu()
        tracker.estimate()
        c3, w3 = cpu(), time.perf_counter()
        if plan.support.size != sizes[k]:
            raise RuntimeError("replayed tracker diverged from the recorded run")
        parts.append([c1 - c0, c2 - c1, c3 - c2])
        walls.append(w3 - w0)
    ms = np.asarray(parts[warmup:]) * 1e3
    total = ms.sum(axis=1)
    wall = np.asarray(walls[warmup:]) * 1e3
    cold_ms = np.asarray(cold[warmup:]) * 1e3
    return {
        "median_ms": round(float(np.median(total)), 3),
        "p90_ms": round(float(np.percentile(total, 90)), 3),
        "median_plan_update_estimate_ms": [round(float(x), 3) for x in np.median(ms, axis=0)],
        "wall_median_ms": round(float(np.median(wall)), 3),
        "closed_loop_wall_median_ms": round(float(np.median(cold_ms)), 3),
        "closed_loop_wall_p90_ms": round(float(np.percentile(cold_ms, 90)), 3),
        "plan_support_mean": round(float(np.mean(sizes[warmup:])), 1),
        "plan_support_max": int(np.max(sizes[warmup:])),
        "status": status,
    }


def bench_refiner(model_folder, frames: int = 60, seed: int = 0) -> dict:
    """Median / p90 process CPU ms of :meth:`RegionRefiner.refine` per frame on ``frames`` rendered 640×480
    frames of the folder's object moving 5 mm and turning ~2° per frame at 0.7 m, each refined from the previous
    frame's refined pose with the track's histograms carried; with the error (mm, translation of the
    reference point; deg) at the last frame."""
    import torch

    from rbpose.aae.model import read_model_json
    from rbpose.aae.target_object import object_from_meta
    from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix, rotation_angle_deg
    from rbpose.region.refiner import RegionRefiner
    from rbpose.region.viewpoints import ensure_viewpoint_model
    from rbpose.scene.renderer import Renderer

    torch.set_num_threads(1)
    refiner = RegionRefiner(ensure_viewpoint_model(model_folder, progress=False))
    target = object_from_meta(read_model_json(model_folder)["object"])
    c = refiner.model.center_m.astype(np.float64)
    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(seed)
    bg = rng.uniform(30, 220, (480 // 12 + 1, 640 // 12 + 1, 3)).astype(np.uint8).repeat(12, 0).repeat(12, 1)
    bg = bg[:480, :640]

    def truth(k: int) -> np.ndarray:
        R = axis_angle_to_matrix(np.radians([0.6 * k, 2.0 * k, 0.5 * k])) @ axis_angle_to_matrix(
            np.array([0.4, -0.6, 0.2]))
        t_c = np.array([-0.15 + 0.005 * min(k, 60), 0.02, 0.7])
        return pose_matrix(R, t_c - R @ c)

    with Renderer(640, 480) as r:
        images = []
        for k in range(frames):
            out = r.render([(target.render_mesh, truth(k))], K)
            images.append(np.where(out.depth[..., None] > 0, out.rgb, bg))
    T, hist, cpu = truth(0), None, []
    for k in range(frames):
        c0 = time.process_time()
        res = refiner.refine(images[k], K, T, hist)
        cpu.append(time.process_time() - c0)
        T, hist = res.pose, res.histograms
    G = truth(frames - 1)
    ms = np.asarray(cpu[1:]) * 1e3
    return {
        "object": target.name,
        "frames": frames,
        "lines": refiner.model.n_points,
        "iterations": len(refiner.params.scales),
        "median_ms": round(float(np.median(ms)), 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
        "final_error_mm": round(1e3 * float(np.linalg.norm((T[:3, :3] - G[:3, :3]) @ c + T[:3, 3] - G[:3, 3])), 2),
        "final_error_deg": round(float(rotation_angle_deg(T[:3, :3], G[:3, :3])), 2),
    }


def run(args: argparse.Namespace) -> int:
    from rbpose.filter_worker.params import FilterParams
    from rbpose.filter_worker.rotation import RotationGraph
    from rbpose.filter_worker.synthetic import synthetic_codebook

    codebook = synthetic_codebook(args.spacing_deg, args.neighbours)
    graph = RotationGraph.from_codebook(codebook)
    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    results = []
    for n in args.particles:
        scenarios = [("default", {})] + [
            (f"support_{s}", {"support_min_mass": 0.0, "support_max_size": s}) for s in args.supports
        ]
        for name, extra in scenarios:
            params = FilterParams().override(n_particles=n, **extra)
            r = bench_step(codebook, graph, K, params, args.frames, args.warmup, args.seed)
            results.append({"particles": n, "scenario": name, **r})
    refiner = None
    if args.refiner_frames > 0:
        from rbpose.common.paths import model_folder

        refiner = bench_refiner(model_folder(args.refiner_object), args.refiner_frames, args.seed)
    out = {
        "bench": "filter",
        "what": "process CPU ms per frame of RBPFTracker.plan + update + estimate (scores precomputed)",
        "codebook_size": int(codebook.quaternions.shape[0]),
        "neighbours_k": int(codebook.neighbours.shape[1]),
        "frames": args.frames,
        "machine": {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine()},
        "numpy": np.__version__,
        "results": results,
        "refiner": refiner,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
