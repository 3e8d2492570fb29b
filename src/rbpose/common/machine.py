"""The machine a process runs on: CPU model, vector extensions, cores (for benchmark records and for keying
measurements that hold for one kind of machine only, such as the encoder's precision probe)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

__all__ = ["cpu_model_and_flags", "vector_isa", "machine_info"]

# Flags that decide how fast the encoder's convolutions run (oneDNN picks its kernels by them).
VECTOR_FLAGS = ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "avx_vnni", "amx_tile", "amx_bf16", "amx_int8")


def cpu_model_and_flags() -> tuple[str, frozenset[str]]:
    """The CPU's model name and its ``/proc/cpuinfo`` flags (empty off Linux)."""
    model, flags = "", frozenset()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not model:
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = frozenset(value.split())
    except OSError:
        pass
    return model or platform.processor() or platform.machine(), flags


def vector_isa(flags: frozenset[str]) -> str:
    """The strongest matrix / vector extension of a flag set: ``amx``, ``avx512_bf16``, ``avx512``, ``avx2`` or
    ``baseline`` (the classes in which the encoder's fp32 and bf16 speeds differ: README, Measured performance)."""
    if "amx_bf16" in flags or "amx_tile" in flags:
        return "amx"
    if "avx512_bf16" in flags:
        return "avx512_bf16"
    if "avx512f" in flags:
        return "avx512"
    return "avx2" if "avx2" in flags else "baseline"


def machine_info() -> dict:
    """CPU model, cores, vector extensions (``isa``; ``amx`` kept as a flag), load average, OS, Python."""
    model, flags = cpu_model_and_flags()
    amx = sorted(f for f in flags if f.startswith("amx"))
    return {"cpu": model, "cores": os.cpu_count(), "isa": vector_isa(flags), "amx": bool(amx), "amx_flags": amx,
            "vector_flags": sorted(f for f in VECTOR_FLAGS if f in flags),
            "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
            "platform": platform.platform(), "python": platform.python_version()}
