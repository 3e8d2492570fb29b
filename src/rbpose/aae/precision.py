"""The encoder's CPU precision, chosen by measurement (docs/algorithm.md §17).

Whether bf16 beats fp32 on a CPU is a property of the machine, not of a flag: with AMX tiles bf16 is 4–5×
faster; with AVX-512 BF16 (AMD Zen 4) about 2× at a batch of 100; with AVX2 only, slower. So the first time a
model is loaded on a machine, :func:`cpu_precision` times ``Encoder.encode`` in each candidate precision on
the model's own weights (a batch of 25 and one of 100, the sizes a track's request has, :data:`PROBE_BATCHES`)
and checks that the candidate's codes agree with fp32's (median cosine ≥ :data:`AGREEMENT_MIN` over
:data:`PROBE_CROPS` smooth random crops); a candidate other than fp32 is taken when it is at least
:data:`SPEEDUP_MIN` × faster. The result is cached per machine (CPU model, vector flags, torch version, torch
threads) and model (encoder sha256) in ``<assets>/precision/`` (:func:`rbpose.common.paths.precision_cache_dir`),
so later loads cost nothing. ``$RBPOSE_DTYPE`` forces a precision and skips the probe.

Codebooks are built by the same rule, so a machine's codebook and queries share a precision; a bf16 query
against an fp32 codebook (a cache copied between machines) agrees to the same tolerance.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

__all__ = ["encoder_throughput", "PrecisionProbe", "probe_cpu_precision", "choose_precision", "cpu_precision",
           "AGREEMENT_MIN", "SPEEDUP_MIN", "PROBE_BATCHES"]

PROBE_BATCHES = (25, 100)
"""Batch sizes timed by the probe (RoIs): the budget's floor and the default particle count."""
PROBE_CROPS = 64
"""Crops on which a candidate's codes are compared with fp32's."""
AGREEMENT_MIN = 0.995
"""Median cosine between a candidate's codes and fp32's below which the candidate is refused (bf16 measures
0.9999 on the shipped models; a broken kernel would measure far less)."""
SPEEDUP_MIN = 1.2
"""A candidate replaces fp32 only when at least this much faster (fp32 is exact; within the probe's noise of
±10 %, it stays)."""
CANDIDATES = (torch.float32, torch.bfloat16)
PROBE_VERSION = 1

log = logging.getLogger("rbpose.precision")


def encoder_throughput(encoder, batch_sizes: tuple[int, ...] = (1, 100), seconds: float = 1.0) -> dict:
    """RoIs/s of ``encoder.encode`` on random uint8 crops for each batch size (median of repeated calls):
    ``{"batch<B>_ms": ms, "batch<B>_rois_per_s": RoIs/s}``."""
    out = {}
    s = encoder.input_size
    rng = np.random.default_rng(0)
    for b in batch_sizes:
        crops = torch.from_numpy(rng.integers(0, 256, (b, s, s, 3), dtype=np.uint8))
        for _ in range(3):
            encoder.encode(crops)
        times = []
        t_end = time.perf_counter() + seconds
        while time.perf_counter() < t_end or len(times) < 5:
            t0 = time.perf_counter()
            z = encoder.encode(crops)
            if z.is_cuda:
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
        med = float(np.median(times))
        out[f"batch{b}_ms"] = round(med * 1000, 3)
        out[f"batch{b}_rois_per_s"] = round(b / med, 1)
    return out


@dataclass(frozen=True)
class PrecisionProbe:
    """What the probe measured and chose.

    ``rois_per_s``: {dtype name: RoIs/s over one batch of each of :data:`PROBE_BATCHES`}; ``agreement``:
    {dtype name: median cosine of its codes with fp32's}; ``chosen``: a dtype name; ``reason``: one line.
    """

    chosen: str
    rois_per_s: dict[str, float]
    agreement: dict[str, float]
    reason: str
    machine: dict
    measured_at: str

    @property
    def dtype(self) -> torch.dtype:
        """The chosen precision as a torch dtype."""
        return getattr(torch, self.chosen)


def _name(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


def _probe_crops(size: int, n: int = PROBE_CROPS) -> torch.Tensor:
    """(n, size, size, 3) uint8 smooth random images (upsampled noise: blobs and edges, like a crop)."""
    g = torch.Generator().manual_seed(0)
    low = torch.rand((n, 3, 8, 8), generator=g)
    img = torch.nn.functional.interpolate(low, size=(size, size), mode="bicubic", align_corners=False)
    return (img.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()


def probe_cpu_precision(net, seconds: float = 0.3) -> PrecisionProbe:
    """Time and check each of :data:`CANDIDATES` for ``net`` (an ``EncoderNet``) on the CPU; the current torch
    thread count applies. About ``2 × len(CANDIDATES) × seconds`` plus warm-up."""
    from rbpose.aae.model import Encoder
    from rbpose.common.machine import machine_info

    crops = _probe_crops(net.profile.input_size)
    rates: dict[str, float] = {}
    agreement: dict[str, float] = {}
    reference = None
    for dtype in CANDIDATES:
        enc = Encoder(copy.deepcopy(net).float(), torch.device("cpu"), dtype)  # a copy: .to() is in place
        r = encoder_throughput(enc, PROBE_BATCHES, seconds=seconds)
        total_s = sum(r[f"batch{b}_ms"] for b in PROBE_BATCHES) / 1000.0
        rates[_name(dtype)] = round(sum(PROBE_BATCHES) / total_s, 1)
        codes = enc.encode(crops)
        if reference is None:
            reference = codes
        agreement[_name(dtype)] = round(float((codes * reference).sum(1).median()), 5)
    chosen, reason = choose_precision(rates, agreement)
    return PrecisionProbe(chosen, rates, agreement, reason, machine_info(), time.strftime("%Y-%m-%dT%H:%M:%S%z"))


def choose_precision(rates: dict[str, float], agreement: dict[str, float]) -> tuple[str, str]:
    """The precision to run (a dtype name) and why, from measured ``rates`` {name: RoIs/s} (``float32`` among
    them) and ``agreement`` {name: median cosine with fp32's codes}: the fastest candidate that agrees to
    :data:`AGREEMENT_MIN` and beats the current choice (fp32 first) by :data:`SPEEDUP_MIN`."""
    chosen, why = "float32", "fp32"
    for name, rate in rates.items():
        if name == "float32":
            continue
        if agreement[name] < AGREEMENT_MIN:
            why = f"fp32 ({name} refused: its codes agree with fp32's to {agreement[name]:.4f} < {AGREEMENT_MIN})"
        elif rate >= SPEEDUP_MIN * rates[chosen]:
            chosen, why = name, name
    measured = ", ".join(f"{n} {v:,.0f}" for n, v in rates.items())
    return chosen, f"{why}, measured {measured} RoIs/s (batches {'+'.join(map(str, PROBE_BATCHES))})"


def _cache_key(model_key: str) -> tuple[str, dict]:
    from rbpose.common.machine import VECTOR_FLAGS, cpu_model_and_flags

    model, flags = cpu_model_and_flags()
    what = {"version": PROBE_VERSION, "cpu": model, "flags": sorted(f for f in VECTOR_FLAGS if f in flags),
            "torch": torch.__version__, "threads": torch.get_num_threads(), "model": model_key,
            "candidates": [_name(d) for d in CANDIDATES]}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:20], what


def cpu_precision(net, model_key: str, cache_dir: str | os.PathLike | None = None) -> PrecisionProbe:
    """The measured CPU precision for ``net`` (an ``EncoderNet``) whose weights are named by ``model_key`` (the
    encoder file's sha256): read from the cache when this machine measured it before, else probed and cached.
    A cache that cannot be read or written costs a probe, never an error."""
    from rbpose.common.paths import precision_cache_dir

    key, what = _cache_key(model_key)
    folder = Path(cache_dir) if cache_dir is not None else precision_cache_dir()
    path = folder / f"{key}.json"
    try:
        entry = json.loads(path.read_text())
        if entry.get("key") == what and entry.get("chosen") in {_name(d) for d in CANDIDATES}:
            fields = {k: entry[k] for k in PrecisionProbe.__dataclass_fields__}
            return PrecisionProbe(**{**fields, "reason": fields["reason"] + f" (cached {path.name})"})
    except FileNotFoundError:
        pass
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("ignoring the damaged precision cache entry %s: %s", path, exc)
    probe = probe_cpu_precision(net)
    log.info("encoder precision on this CPU: %s", probe.reason)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
        tmp.write_text(json.dumps({"key": what, **asdict(probe)}, indent=1))
        os.replace(tmp, path)
    except OSError as exc:
        log.warning("could not cache the precision probe in %s: %s", folder, exc)
    return probe
