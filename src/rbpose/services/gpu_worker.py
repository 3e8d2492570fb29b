"""``rbpose gpu-worker``: serve RoI scoring for the shipped (or given) object models."""

from __future__ import annotations

import argparse
import logging

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import add_bus_arguments, bus_config_from_args, default_service_id, file_section
from rbpose.common.paths import model_folder, shipped_model_folders

log = logging.getLogger("rbpose.gpu_worker")

LOCKSTEP_FRAME_WAIT_MS = 10_000.0
"""How long a request may wait for its frame in a lockstep evaluation (the default 150 ms fails it on a loaded
machine, and the figures would depend on the load)."""


def lockstep_arguments(fps: float) -> list[str]:
    """The GPU worker's arguments for an evaluation at ``fps`` (0: lockstep, every frame waits for its poses, so a
    request waits for its frame as long as it takes), else nothing."""
    return ["--frame-wait-ms", f"{LOCKSTEP_FRAME_WAIT_MS:g}"] if fps == 0 else []


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    parser.add_argument("--id", dest="worker_id", help="worker id (default gpu-<host>-<pid>)")
    parser.add_argument(
        "--model",
        action="append",
        metavar="NAME|DIR",
        help="model folder or shipped object name (default: all shipped)",
    )
    parser.add_argument("--device", help="torch device (default: CUDA if present, else CPU bf16 with AMX / fp32)")
    parser.add_argument("--max-batch-rois", type=int, default=None, help="particles per encoder batch (default 800)")
    parser.add_argument("--max-wait-ms", type=float, default=None, help="longest wait for batch company (default 4)")
    parser.add_argument("--frame-wait-ms", type=float, default=None, help="wait for a not-yet-received frame (150)")
    parser.add_argument("--keep-frames", type=int, default=None, help="frames kept per camera (default 8)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")


def run(args: argparse.Namespace) -> int:
    from rbpose.gpu_worker.batcher import BatchPolicy
    from rbpose.gpu_worker.scorer import Scorer
    from rbpose.gpu_worker.service import GpuWorker, WorkerOptions

    section = file_section(args, "gpu_worker")
    if args.threads or section.get("threads"):
        import torch

        torch.set_num_threads(int(args.threads or section["threads"]))
    names = args.model or section.get("models")
    folders = [model_folder(n) for n in names] if names else list(shipped_model_folders().values())
    if not folders:
        raise FileNotFoundError("no model folders found: train one with `rbpose train` or pass --model DIR")
    scorer = Scorer.from_model_folders(folders, device=args.device or section.get("device"))
    policy = BatchPolicy(
        max_batch_rois=args.max_batch_rois or section.get("max_batch_rois", 800),
        max_wait_ms=args.max_wait_ms if args.max_wait_ms is not None else section.get("max_wait_ms", 4.0),
        frame_wait_ms=args.frame_wait_ms if args.frame_wait_ms is not None else section.get("frame_wait_ms", 150.0),
    )
    options = WorkerOptions(
        worker_id=args.worker_id or section.get("id") or default_service_id("gpu"),
        keep_frames=args.keep_frames or section.get("keep_frames", 8),
        policy=policy,
    )
    stop = StopFlag()
    with session(bus_config_from_args(args, role="gpu")) as s:
        worker = GpuWorker(s, scorer, options)
        served = ", ".join(scorer.object_names)
        print(f"rbpose gpu-worker {options.worker_id}: {served} on {worker.device} ({worker.dtype})", flush=True)
        worker.run(stop)
    return 0
