"""``rbpose model report DIR``: quality report of a model folder (JSON on stdout, PNG beside the model).

Measures retrieval error on held-out renders (clean and augmented), the crop-scale depth cue and the
encoding throughput; see :mod:`rbpose.aae.report`.
"""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    rep = sub.add_parser("report", help="retrieval / depth-cue / throughput report of a model folder")
    rep.add_argument("folder", help="model folder")
    rep.add_argument("--queries", type=int, default=300, help="held-out query renders (default 300)")
    rep.add_argument("--depth-rotations", type=int, default=40, help="rotations for the depth-cue curve")
    rep.add_argument("--seed", type=int, default=1234, help="seed of the held-out rotations")
    rep.add_argument("--png", default=None, help="PNG path (default <folder>/report.png)")
    rep.add_argument("--out", default=None, help="also write the JSON to this file")
    rep.add_argument("--device", default=None, help="cpu / cuda (default: automatic)")
    rep.add_argument("--threads", type=int, default=1, help="CPU threads for torch (default 1)")


def run(args: argparse.Namespace) -> int:
    import torch

    from rbpose.aae.report import model_report

    torch.set_num_threads(max(1, args.threads))
    if args.queries < 10 or args.depth_rotations < 1:
        raise ValueError("--queries must be >= 10 and --depth-rotations >= 1")
    res = model_report(args.folder, n_queries=args.queries, n_depth=args.depth_rotations, seed=args.seed,
                       png_path=args.png, device=args.device)
    text = json.dumps(res, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)
    return 0
