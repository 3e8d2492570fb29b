"""``rbpose codebook``: rebuild the rotation codebook of a model folder (e.g. with another grid spacing), and
build its region-based viewpoint model (``rbpose.region.viewpoints``, cached in ``assets/viewpoints``) and its
codebook's depth views (``rbpose.aae.depth_views``, cached in ``assets/depth_views``, ~2 s) if missing.

Example::

    rbpose codebook --model models/006_mustard_bottle --spacing 10
    rbpose codebook --shipped    # every shipped model that ships no codebook: built once into the cache

``--shipped`` is what ``install.sh`` runs after fetching the meshes, so that no service pays the first-use
build (a minute or two per model on a CPU, plus ~25 s for the viewpoint model) while it starts; it also runs the
encoder's precision probe of every shipped model (``rbpose.aae.precision``, 3–5 s each) at the thread count a GPU
worker uses, on the idle machine of the install: probed by a worker while other services start, it measured
int8 below bf16 for some models (session 9).
"""

from __future__ import annotations

import argparse
import json
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--model", help="model folder (with model.json and encoder.pt): rebuild its codebook")
    which.add_argument("--shipped", action="store_true",
                       help="build the cached codebook of every shipped model that ships none (skips those cached)")
    parser.add_argument("--spacing", type=float, default=None,
                        help="grid spacing in degrees (default: the training config's, else 10)")
    parser.add_argument("--neighbours", type=int, default=26, help="neighbours per rotation (default 26)")
    parser.add_argument("--device", default=None, help="cpu / cuda (default: automatic)")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads for torch (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import torch

    from rbpose.aae.codebook_build import build_codebook
    from rbpose.aae.depth_views import ensure_depth_views
    from rbpose.region.viewpoints import ensure_viewpoint_model

    serving_threads = torch.get_num_threads()  # torch's default: what a GPU worker runs with
    torch.set_num_threads(max(1, args.threads))
    if args.shipped:
        return _ensure_shipped(args, serving_threads)
    t0 = time.perf_counter()
    cb = build_codebook(args.model, spacing_deg=args.spacing, k_neighbours=args.neighbours, device=args.device,
                        progress=not args.no_progress)
    vm = ensure_viewpoint_model(args.model, progress=not args.no_progress)
    dv = ensure_depth_views(args.model, cb.spacing_deg)
    print(json.dumps({"model": args.model, "object": cb.object_name, "size": cb.size, "spacing_deg": cb.spacing_deg,
                      "neighbours_k": int(cb.neighbours.shape[1]), "encoder_sha256": cb.encoder_sha256,
                      "viewpoints": vm.n_views, "viewpoint_mb": round(vm.nbytes() / 1e6, 1),
                      "depth_views_mb": round(dv.offsets.nbytes / 1e6, 2),
                      "seconds": round(time.perf_counter() - t0, 1)}))
    return 0


def _ensure_shipped(args: argparse.Namespace, serving_threads: int) -> int:
    """Every shipped model's codebook available (built into the cache where the folder ships none) and its encoder
    precision measured at ``serving_threads``; one JSON line per model. A model whose mesh is missing is an error
    naming it (fetch its assets first)."""
    import torch

    from rbpose.aae.codebook_build import ensure_codebook
    from rbpose.aae.depth_views import ensure_depth_views
    from rbpose.aae.model import load_encoder
    from rbpose.common.paths import shipped_model_folders
    from rbpose.region.viewpoints import ensure_viewpoint_model

    for name, folder in sorted(shipped_model_folders().items()):
        t0 = time.perf_counter()
        try:
            cb = ensure_codebook(folder, device=args.device, progress=not args.no_progress)
            ensure_viewpoint_model(folder, progress=not args.no_progress)
            ensure_depth_views(folder, cb.spacing_deg)
            torch.set_num_threads(serving_threads)
            precision = load_encoder(folder, device=args.device).precision  # probed once, cached
            torch.set_num_threads(max(1, args.threads))
        except FileNotFoundError as exc:
            raise SystemExit(f"rbpose codebook --shipped: {name}: {exc}") from None
        print(json.dumps({"model": name, "size": cb.size, "precision": precision,
                          "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
    return 0
