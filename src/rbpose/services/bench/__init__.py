"""``rbpose bench <name>``: dispatch to ``rbpose.services.bench.<name>`` (each prints one JSON object)."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import pkgutil
import sys

import rbpose.services.bench as _bench


def available() -> list[str]:
    """Names of the benchmarks present in this build."""
    names = {m.name for m in pkgutil.iter_modules(_bench.__path__)}
    if importlib.util.find_spec("rbpose.services.bench_gpu") is not None:  # not yet moved into bench/
        names.add("gpu")
    return sorted(names)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=available(), help="which benchmark")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="options of that benchmark")


def run(args: argparse.Namespace) -> int:
    name = f"rbpose.services.bench.{args.name}"
    if importlib.util.find_spec(name) is None and args.name == "gpu":
        name = "rbpose.services.bench_gpu"
    module = importlib.import_module(name)
    p = argparse.ArgumentParser(prog=f"rbpose bench {args.name}", description=(module.__doc__ or "").split("\n")[0])
    module.add_arguments(p)
    sub_args = p.parse_args(args.rest)
    sys.stdout.flush()
    return int(module.run(sub_args) or 0)
