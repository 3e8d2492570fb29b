"""``rbpose codebook``: rebuild the rotation codebook of a model folder (e.g. with another grid spacing).

Example::

    rbpose codebook --model models/006_mustard_bottle --spacing 10
"""

from __future__ import annotations

import argparse
import json
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="model folder (with model.json and encoder.pt)")
    parser.add_argument("--spacing", type=float, default=None,
                        help="grid spacing in degrees (default: the training config's, else 10)")
    parser.add_argument("--neighbours", type=int, default=26, help="neighbours per rotation (default 26)")
    parser.add_argument("--device", default=None, help="cpu / cuda (default: automatic)")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads for torch (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import torch

    from rbpose.aae.codebook_build import build_codebook

    torch.set_num_threads(max(1, args.threads))
    t0 = time.perf_counter()
    cb = build_codebook(args.model, spacing_deg=args.spacing, k_neighbours=args.neighbours, device=args.device,
                        progress=not args.no_progress)
    print(json.dumps({"model": args.model, "object": cb.object_name, "size": cb.size, "spacing_deg": cb.spacing_deg,
                      "neighbours_k": int(cb.neighbours.shape[1]), "encoder_sha256": cb.encoder_sha256,
                      "seconds": round(time.perf_counter() - t0, 1)}))
    return 0
