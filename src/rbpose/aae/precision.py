"""The encoder's CPU precision, chosen by measurement (docs/algorithm.md §17).

Whether bf16 or int8 beats fp32 on a CPU is a property of the machine, not of one flag: with AMX tiles bf16 is
4–5× faster; on an AMD EPYC with AVX-512 BF16 and VNNI (Zen 4) bf16 is 2× and int8 on ONNX Runtime 2.9×
faster at a batch of 100; with AVX2 only bf16 is slower. So the first time a model is loaded on a machine,
:func:`cpu_encoder` builds the model's encoder in each of :data:`CANDIDATES`, times ``Encoder.encode`` (a
batch of 25 and one of 100, the sizes a track's request has, :data:`PROBE_BATCHES`) and checks that each
candidate's codes agree with fp32's (median cosine ≥ :data:`AGREEMENT_MIN` over crops of the object rendered
over smooth random backgrounds, which also calibrate int8); the fastest candidate that agrees and is at least
:data:`SPEEDUP_MIN` × faster than fp32 is taken, else fp32. The result (and the int8 model, when chosen) is
cached per machine (CPU model, vector flags, torch version, torch threads) and model (encoder
sha256) in ``<assets>/precision/`` (:func:`rbpose.common.paths.precision_cache_dir`), so later loads cost
nothing. ``$RBPOSE_DTYPE`` forces a precision and skips the probe.

Codebooks are built through the same loader, so a machine's codebook and queries share a precision; a query in
one precision against a codebook built in another (a cache copied between machines) agrees to the tolerance.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

__all__ = ["encoder_throughput", "measured_rates", "smooth_crops", "PrecisionProbe", "probe_cpu_precision",
           "choose_precision", "cpu_encoder", "AGREEMENT_MIN", "SPEEDUP_MIN", "PROBE_BATCHES", "CANDIDATES"]

PROBE_BATCHES = (25, 100)
"""Batch sizes timed by the probe (RoIs): the budget's floor and the default particle count."""
PROBE_ROUNDS = 3
"""Interleaved timing rounds per candidate (the best counts). Two were too few on the AVX2 kind, where one
process's rates swing by ±25 % (session 17, five probes of one model: fp32 1,651–2,414, int8 3,282–4,175 RoIs/s)
and an install-time probe once measured int8 only 1.15 × fp32 against 1.8 × in a longer run, so kept fp32."""
OUT_OF_THE_RUNNING = 0.5
"""A candidate slower than this × fp32 — in one scout call of the smaller batch (after one warm-up) before its
first round, or in any round — is not timed further: it cannot reach :data:`SPEEDUP_MIN` within the probe's noise
(bf16 without AVX-512 BF16 or AMX: 0.1 × fp32, 3–4 s for one full round of the fast profile on the AVX2 kind)."""
PROBE_CROPS = 64
"""Crops on which a candidate's codes are compared with fp32's."""
AGREEMENT_MIN = 0.995
"""Median cosine between a candidate's codes and fp32's below which the candidate is refused (bf16 measures
0.9999 on the shipped models; a broken kernel would measure far less)."""
SPEEDUP_MIN = 1.2
"""A candidate is taken over fp32 only when at least this much faster (fp32 is exact; within the probe's noise of
±10 %, it stays)."""
CANDIDATES = ("float32", "bfloat16", "int8")
"""torch fp32 (the reference), torch bf16, int8 convolutions on ONNX Runtime (``rbpose.aae.onnx_int8``)."""
PROBE_VERSION = 3  # 3: three rounds (session 17); a cache entry of another version is measured again

log = logging.getLogger("rbpose.precision")


def encoder_throughput(encoder, batch_sizes: tuple[int, ...] = (1, 100), seconds: float = 1.0,
                       warmup: int = 3, min_calls: int = 5) -> dict:
    """RoIs/s of ``encoder.encode`` on random uint8 crops for each batch size (median of repeated calls: at
    least ``min_calls`` and ``seconds`` s, after ``warmup`` calls): ``{"batch<B>_ms": ms, "batch<B>_rois_per_s":
    RoIs/s}``."""
    out = {}
    s = encoder.input_size
    rng = np.random.default_rng(0)
    for b in batch_sizes:
        crops = torch.from_numpy(rng.integers(0, 256, (b, s, s, 3), dtype=np.uint8))
        for _ in range(warmup):
            encoder.encode(crops)
        times = []
        t_end = time.perf_counter() + seconds
        while time.perf_counter() < t_end or len(times) < min_calls:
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

    ``rois_per_s``: {candidate: RoIs/s over one batch of each of :data:`PROBE_BATCHES`}; ``agreement``:
    {candidate: median cosine of its codes with fp32's}; ``skipped``: {candidate: why it was not measured};
    ``chosen``: a candidate name; ``reason``: one line.
    """

    chosen: str
    rois_per_s: dict[str, float]
    agreement: dict[str, float]
    skipped: dict[str, str]
    reason: str
    machine: dict
    measured_at: str


def smooth_crops(size: int, n: int = PROBE_CROPS, seed: int = 0) -> torch.Tensor:
    """(n, size, size, 3) uint8 smooth random images (upsampled noise: blobs and edges, like a background)."""
    g = torch.Generator().manual_seed(seed)
    low = torch.rand((n, 3, 8, 8), generator=g)
    img = torch.nn.functional.interpolate(low, size=(size, size), mode="bicubic", align_corners=False)
    return (img.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()


def candidate_encoder(name: str, net, crops: np.ndarray | None = None, int8_model: bytes | None = None):
    """An encoder of ``net``'s weights (copied: ``Module.to`` converts in place) in the candidate precision
    ``name``; ``int8`` is quantised on ``crops`` unless its model bytes are given."""
    from rbpose.aae.model import TORCH_PRECISIONS, Encoder

    if name == "int8":
        from rbpose.aae.onnx_int8 import Int8Encoder, quantise

        if int8_model is None:
            int8_model = quantise(copy.deepcopy(net).float(), np.asarray(crops))
        return Int8Encoder(copy.deepcopy(net).float(), int8_model)
    return Encoder(copy.deepcopy(net).float(), torch.device("cpu"), TORCH_PRECISIONS[name])


def measured_rates(encoders: dict, seconds: float, timer: Callable[..., dict] = encoder_throughput
                   ) -> dict[str, float]:
    """RoIs/s of each of ``encoders`` ({candidate: encoder}, fp32 first) over one batch of each of
    :data:`PROBE_BATCHES`: the best of :data:`PROBE_ROUNDS` interleaved rounds of ``timer`` (the signature of
    :func:`encoder_throughput`, ``seconds`` per batch size), so that a moment of load or a cold start (ONNX
    Runtime's first calls) does not decide. A candidate whose scout call (one batch of the smaller size, after one
    warm-up, before its first round) or any round falls below :data:`OUT_OF_THE_RUNNING` × fp32 is not timed
    further; its rate is that figure."""
    rates: dict[str, float] = {}
    small = PROBE_BATCHES[0]
    for round_ in range(PROBE_ROUNDS):
        for name, enc in encoders.items():
            behind = OUT_OF_THE_RUNNING * rates["float32"] if name != "float32" else 0.0
            if round_ == 0 and behind:
                scout = timer(enc, (small,), seconds=0.0, warmup=1, min_calls=1)[f"batch{small}_rois_per_s"]
                if scout < behind:
                    rates[name] = scout
                    continue
            elif rates.get(name, np.inf) < behind:
                continue
            r = timer(enc, PROBE_BATCHES, seconds=seconds)
            rate = sum(PROBE_BATCHES) / (sum(r[f"batch{b}_ms"] for b in PROBE_BATCHES) / 1000.0)
            rates[name] = round(max(rate, rates.get(name, 0.0)), 1)
    return rates


def probe_cpu_precision(net, crops: np.ndarray | None = None, seconds: float = 0.3,
                        candidates: tuple[str, ...] = CANDIDATES) -> tuple[PrecisionProbe, dict]:
    """Time and check each candidate for ``net`` (an ``EncoderNet``) on the CPU at the current torch thread
    count; ``crops`` (N, S, S, 3) uint8 (default :func:`smooth_crops`) calibrate int8 and measure agreement.
    Returns the probe and {candidate: its encoder}. About ``2 × PROBE_ROUNDS × len(candidates) × seconds`` plus
    warm-up and the int8 calibration (3–5 s in all)."""
    from rbpose.aae.onnx_int8 import available
    from rbpose.common.machine import machine_info

    crops = smooth_crops(net.profile.input_size).numpy() if crops is None else np.asarray(crops)
    agreement: dict[str, float] = {}
    skipped: dict[str, str] = {}
    encoders: dict = {}
    reference = candidate_encoder("float32", net).encode(crops)
    for name in candidates:
        why_not = available() if name == "int8" else None
        if why_not is None:
            try:
                encoders[name] = candidate_encoder(name, net, crops)
            except Exception as exc:  # noqa: BLE001 - a backend that fails here is not a candidate
                why_not = f"{type(exc).__name__}: {exc}"
        if why_not is not None:
            skipped[name] = why_not[:200]
            continue
        agreement[name] = round(float((encoders[name].encode(crops) * reference).sum(1).median()), 5)
    rates = measured_rates(encoders, seconds)
    chosen, reason = choose_precision(rates, agreement)
    if skipped:
        reason += "; not measured: " + ", ".join(f"{n} ({w})" for n, w in skipped.items())
    probe = PrecisionProbe(chosen, rates, agreement, skipped, reason, machine_info(),
                           time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    return probe, encoders


def choose_precision(rates: dict[str, float], agreement: dict[str, float]) -> tuple[str, str]:
    """The precision to run (a candidate name) and why, from measured ``rates`` {name: RoIs/s} (``float32``
    among them) and ``agreement`` {name: median cosine with fp32's codes}: the fastest candidate that agrees to
    :data:`AGREEMENT_MIN` and is at least :data:`SPEEDUP_MIN` × as fast as fp32, else fp32."""
    chosen, refused = "float32", []
    for name, rate in sorted(rates.items(), key=lambda kv: -kv[1]):  # the fastest first
        if name == "float32":
            break  # nothing faster qualified
        if agreement[name] < AGREEMENT_MIN:
            refused.append(f"{name} refused: its codes agree with fp32's to {agreement[name]:.4f} < {AGREEMENT_MIN}")
        elif rate >= SPEEDUP_MIN * rates["float32"]:
            chosen = name
            break
    measured = ", ".join(f"{n} {v:,.0f}" for n, v in rates.items())
    why = chosen + (f" ({'; '.join(refused)})" if refused else "")
    return chosen, f"{why}, measured {measured} RoIs/s (batches {'+'.join(map(str, PROBE_BATCHES))})"


def _cache_key(model_key: str) -> tuple[str, dict]:
    from rbpose.common.machine import VECTOR_FLAGS, cpu_model_and_flags

    model, flags = cpu_model_and_flags()
    what = {"version": PROBE_VERSION, "cpu": model, "flags": sorted(f for f in VECTOR_FLAGS if f in flags),
            "torch": torch.__version__, "threads": torch.get_num_threads(), "model": model_key,
            "candidates": list(CANDIDATES)}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:20], what


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def cpu_encoder(net, sha256: str, calibration: Callable[[], np.ndarray] | None = None,
                cache_dir: str | os.PathLike | None = None, only: str | None = None, probe_seconds: float = 0.3):
    """The CPU encoder of ``net`` (an ``EncoderNet``) whose weights have checksum ``sha256``, in the precision
    measured fastest for it on this machine: read from the cache (``<key>.json``, the int8 model
    ``<key>.int8.onnx``) when this machine measured it before, else probed (``calibration()``: crops for int8
    and the agreement check; default smooth random crops) and cached. ``only``: that precision without a probe
    (``$RBPOSE_DTYPE=int8``; its quantised model cached all the same). A cache that cannot be read or written
    costs a probe, never an error. ``probe_seconds``: timing per candidate, batch and round (the default is what
    a decision needs; tests of the caching pass less)."""
    from rbpose.common.paths import precision_cache_dir

    key, what = _cache_key(sha256)
    folder = Path(cache_dir) if cache_dir is not None else precision_cache_dir()
    entry_path, int8_path = folder / f"{key}.json", folder / f"{key}.int8.onnx"
    encoder, reason = None, ""
    try:
        if only is not None:
            if only == "int8" and not int8_path.is_file():
                crops = calibration() if calibration is not None else smooth_crops(net.profile.input_size).numpy()
                encoder = candidate_encoder(only, net, crops)
                _try(lambda: (folder.mkdir(parents=True, exist_ok=True),
                              _write_atomic(int8_path, encoder.model_bytes)), folder)
            else:
                encoder = candidate_encoder(only, net, int8_model=int8_path.read_bytes() if only == "int8" else None)
            reason = f"{only} ($RBPOSE_DTYPE)"
        else:
            entry = json.loads(entry_path.read_text())
            if entry.get("key") == what and entry.get("chosen") in CANDIDATES:
                model = int8_path.read_bytes() if entry["chosen"] == "int8" else None
                encoder = candidate_encoder(entry["chosen"], net, int8_model=model)
                reason = f"{entry['reason']} (cached {entry_path.name})"
    except FileNotFoundError:
        pass
    except Exception as exc:  # noqa: BLE001 - a damaged entry (JSON, ONNX) is measured again
        log.warning("ignoring the damaged precision cache entry %s: %s", entry_path, exc)
    if encoder is None:
        crops = calibration() if calibration is not None else None
        probe, encoders = probe_cpu_precision(net, crops, seconds=probe_seconds)
        log.info("encoder precision on this CPU: %s", probe.reason)
        encoder, reason = encoders[probe.chosen], probe.reason

        def save() -> None:
            folder.mkdir(parents=True, exist_ok=True)
            if probe.chosen == "int8":
                _write_atomic(int8_path, encoder.model_bytes)
            _write_atomic(entry_path, json.dumps({"key": what, **asdict(probe)}, indent=1).encode())

        _try(save, folder)
    encoder.sha256, encoder.reason = sha256, f"cpu: {reason}"
    return encoder


def _try(fn: Callable[[], object], folder: Path) -> None:
    try:
        fn()
    except OSError as exc:
        log.warning("could not cache the precision probe in %s: %s", folder, exc)
