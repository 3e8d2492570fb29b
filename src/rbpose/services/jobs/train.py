"""``rbpose train``: train an auto-encoder for one object and build its codebook into a model folder.

Examples::

    rbpose train --object 006_mustard_bottle --profile fast --out models/006_mustard_bottle --iters 6000
    rbpose train --mesh part.ply --units mm --out runs/part --resume      # continue an interrupted run

Ctrl-C (or ``--time-limit-min``) saves a checkpoint; ``--resume`` continues from it. The finished folder
holds encoder.pt, decoder.pt, model.json, codebook.npz/.json, preview.png (plus checkpoint.pt and
cache/views.npz, which are not needed to run the model).
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--object", help="object name from the registry (e.g. 006_mustard_bottle)")
    src.add_argument("--mesh", help="mesh file (OBJ/PLY/GLB/STL...) to train for")
    parser.add_argument("--units", default="m", help="units of --mesh (m, mm, cm, ...); default m")
    parser.add_argument("--name", default=None,
                        help="object name of --mesh (default: the file's stem); poses and tracks use it")
    parser.add_argument("--profile", default="fast", choices=["fast", "full"], help="network profile")
    parser.add_argument("--out", required=True, help="output model folder")
    parser.add_argument("--iters", type=int, default=6000, help="total training iterations (default 6000)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--views", type=int, default=4000, help="cached training views (default 4000)")
    parser.add_argument("--batch", type=int, default=64, help="batch size (default 64)")
    parser.add_argument("--relit", type=int, default=0, metavar="K",
                        help="randomly lit renders per training view, the input of 75 %% of the samples "
                             "(docs/algorithm.md §3; default 0: off)")
    parser.add_argument("--lr", type=float, default=2e-4, help="Adam learning rate (default 2e-4)")
    parser.add_argument("--spacing", type=float, default=10.0, help="codebook grid spacing, degrees (default 10)")
    parser.add_argument("--checkpoint-every", type=int, default=500, help="iterations between checkpoints")
    parser.add_argument("--threads", type=int, default=1,
                        help="CPU threads for torch (default 1: on a shared 2-core machine 2 threads stall)")
    parser.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    parser.add_argument("--time-limit-min", type=float, default=None,
                        help="stop cleanly after this many minutes (checkpoint saved; continue with --resume)")
    parser.add_argument("--no-decoder", action="store_true", help="do not write decoder.pt")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from rbpose.aae.train import TrainConfig, train

    if args.name is not None and args.mesh is None:
        raise ValueError("--name names a --mesh; an --object keeps its registry name")
    if args.iters < 1 or args.views < 1 or args.batch < 1:
        raise ValueError("--iters, --views and --batch must be positive")
    if args.relit < 0:
        raise ValueError("--relit must be >= 0")
    cfg = TrainConfig(
        object_name=args.object, mesh_path=args.mesh, mesh_name=args.name, units=args.units, profile=args.profile,
        iters=args.iters, batch_size=args.batch, lr=args.lr, seed=args.seed, n_views=args.views,
        relit_per_view=args.relit, spacing_deg=args.spacing,
        checkpoint_every=args.checkpoint_every, threads=args.threads, save_decoder=not args.no_decoder,
    )
    limit = None if args.time_limit_min is None else 60.0 * args.time_limit_min
    result = train(cfg, args.out, resume=args.resume, progress=not args.no_progress, time_limit_s=limit)
    summary = {"status": result.status, "iteration": result.iteration, "iters": cfg.iters,
               "out": str(result.out_dir), "train_seconds": round(result.train_seconds, 1),
               "loss_last50": round(sum(result.losses[-50:]) / max(1, len(result.losses[-50:])), 5)}
    print(json.dumps(summary))
    if result.status == "interrupted":
        print("interrupted: checkpoint saved; continue with the same command plus --resume", file=sys.stderr)
        return 130
    if result.status == "time_limit":
        print("time limit reached: checkpoint saved; continue with --resume", file=sys.stderr)
    return 0
