"""Scoring benchmark: in-process crop → encode → compare throughput and latency (``rbpose bench score``).

Prints one JSON object. For each encoder profile (``fast``, ``full``; trained model folders with ``--model``,
else the real network randomly initialised, which costs the same) it measures:

- ``batch_sizes``: one job of N RoIs (1 … 800): median latency, RoIs/s and the crop / encode / compare split;
- ``crop_methods``: cv2 vs grid_sample (antialiased and plain) for 100 RoIs from a 640×480 frame;
- ``cross_track``: 8 jobs × 100 particles as one :meth:`Scorer.score` call vs 8 separate calls (the ratio is
  measured in the same run), with and without batch-invariant chunking.

Timings are medians over ``--repeats`` runs after a warm-up; the machine's load average is reported because
other processes share the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from rbpose.common.geometry import uvz_to_translation
from rbpose.gpu_worker.crops import crop_rois
from rbpose.gpu_worker.scorer import ObjectScorer, ScoreJob, Scorer

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
DEFAULT_SIZES = (1, 10, 50, 100, 200, 400, 800)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profiles", default="fast,full", help="comma-separated encoder profiles")
    parser.add_argument("--model", action="append", default=[], metavar="FOLDER",
                        help="trained model folder(s) to use instead of random networks (repeatable)")
    parser.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)), help="RoIs per job")
    parser.add_argument("--codebook-size", type=int, default=14868,
                        help="codes M for random networks (14868 = the 10° grid)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (median)")
    parser.add_argument("--device", default=None, help="cpu / cuda (default: aae.model.select_device)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--quick", action="store_true", help="sizes 1,100,400, 2 repeats (a smoke run)")


def _frame(seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 2.0)
    cv2.circle(img, (320, 240), 80, (240, 190, 30), -1)
    return img


def _particles(n: int, seed: int) -> np.ndarray:
    """Particles around an object at 0.75 m (σ_uv 15 px, σ_z 5 cm), like a tracked object."""
    rng = np.random.default_rng(seed)
    uvz = np.stack([320 + 15 * rng.normal(size=n), 240 + 15 * rng.normal(size=n),
                    0.75 + 0.05 * rng.normal(size=n)], axis=1)
    return uvz_to_translation(uvz, K).astype(np.float32)


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (kernel selection, allocations)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _random_object(profile: str, M: int, device: str | None, **kwargs) -> ObjectScorer:
    from rbpose.aae.codebook import RotationCodebook
    from rbpose.aae.model import Encoder, EncoderNet, get_profile, select_device

    choice = select_device(device)
    torch.manual_seed(0)
    encoder = Encoder(EncoderNet(get_profile(profile)), choice.device, choice.dtype, reason=choice.reason)
    rng = np.random.default_rng(0)
    codes = rng.normal(size=(M, encoder.code_dim)).astype(np.float32)
    codes /= np.linalg.norm(codes, axis=1, keepdims=True)
    S = encoder.input_size
    cb = RotationCodebook(
        object_name=f"random_{profile}", quaternions=np.tile([1.0, 0, 0, 0], (M, 1)).astype(np.float32),
        codes=codes.astype(np.float16), neighbours=np.zeros((M, 1), np.int32), d_render_m=1.0, f_ref_px=500.0,
        crop_side_px=205.0, input_size=S, diameter_m=0.2,
        symmetry={"type": "none"}, spacing_deg=10.0, encoder_sha256="0" * 64,
    )
    return ObjectScorer(encoder, cb, **kwargs)


def _bench_object(obj: ObjectScorer, sizes: list[int], repeats: int) -> dict:
    image = _frame()
    scorer = Scorer([obj])
    support = np.arange(0, obj.num_codes, max(1, obj.num_codes // 500), dtype=np.int32)  # ~500 rotations
    out: dict = {
        "object": obj.name,
        "encoder": repr(obj.encoder),
        "device": str(obj.device),
        "encoder_dtype": str(getattr(obj.encoder, "precision", "?")),
        "code_dtype": str(obj.code_dtype),
        "codebook_size": obj.num_codes,
        "input_size": obj.geometry.input_size,
        "crop_method": obj.crop_method,
        "chunk_rois": obj.chunk_rois,
    }

    rows = []
    for n in sizes:
        job = ScoreJob(obj.name, image, K, _particles(n, n), support, top_k=50)
        last: dict = {}

        def call(job=job, last=last):
            last.update(scorer.score([job])[0].timings)

        ms = _median_ms(call, repeats if n <= 400 else max(2, repeats // 2))
        rows.append({"rois": n, "latency_ms": round(ms, 2), "rois_per_s": round(n / ms * 1e3, 1),
                     "crop_ms": round(last["crop"], 2), "encode_ms": round(last["encode"], 2),
                     "compare_ms": round(last["compare"], 2)})
    out["batch_sizes"] = rows

    t = _particles(100, 7)
    timg = torch.from_numpy(image)
    crops = {}
    for method in ("cv2", "grid_sample"):
        for aa in (True, False):
            src = image if method == "cv2" else timg
            crops[f"{method}{'' if aa else '_plain'}_ms"] = round(
                _median_ms(lambda src=src, m=method, aa=aa: crop_rois(src, K, t, obj.geometry, m, aa), repeats), 2
            )
    out["crop_methods_100_rois"] = crops

    jobs = [ScoreJob(obj.name, _frame(j % 2), K, _particles(100, 100 + j), support, top_k=50) for j in range(8)]
    cross = {}
    for invariant in (True, False):
        obj.batch_invariant = invariant
        together = _median_ms(lambda: scorer.score(jobs), max(2, repeats // 2))
        separate = _median_ms(lambda: [scorer.score([j]) for j in jobs], max(2, repeats // 2))
        cross["batch_invariant" if invariant else "one_call"] = {
            "one_batch_ms": round(together, 1), "separate_calls_ms": round(separate, 1),
            "gain": round(separate / together, 2), "rois_per_s_batched": round(800 / together * 1e3, 1),
        }
    obj.batch_invariant = True
    out["cross_track_8x100"] = cross
    return out


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    repeats = args.repeats
    if args.quick:
        sizes, repeats = [1, 100, 400], 2
    objects: list[ObjectScorer] = []
    if args.model:
        objects = list(Scorer.from_model_folders([Path(m) for m in args.model], device=args.device).objects.values())
    else:
        objects = [_random_object(p.strip(), args.codebook_size, args.device) for p in args.profiles.split(",")]
    result = {
        "bench": "score",
        "host": platform.node(),
        "cpu_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "amx": bool(getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)()),
        "repeats": repeats,
        "profiles": [_bench_object(obj, sizes, repeats) for obj in objects],
        "load_average_end": [round(x, 2) for x in os.getloadavg()],
    }
    print(json.dumps(result, indent=1))
    return 0
