"""``rbpose bench filter``: CPU time of one filter step (plan + update + estimate), JSON to stdout.

The scores come from the synthetic measurement model (:mod:`rbpose.filter_worker.synthetic`) for a moving
object and are computed outside the timed region: the figure is everything the filter process does per frame
except waiting for the scorer (see :func:`bench_step` for the replay that separates the two). Scenarios:
the default parameters (the support settles where the posterior has mass) and supports forced to a fixed
size (``support_min_mass`` 0, ``support_max_size`` S) to bound the cost of a wide posterior; particle
counts 50 / 100 / 200 / 400 on a ~15,000-rotation codebook (10° grid).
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
    out = {
        "bench": "filter",
        "what": "process CPU ms per frame of RBPFTracker.plan + update + estimate (scores precomputed)",
        "codebook_size": int(codebook.quaternions.shape[0]),
        "neighbours_k": int(codebook.neighbours.shape[1]),
        "frames": args.frames,
        "machine": {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine()},
        "numpy": np.__version__,
        "results": results,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
