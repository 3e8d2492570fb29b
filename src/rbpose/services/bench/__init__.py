"""``rbpose bench <name>``: dispatch to ``rbpose.services.bench.<name>`` (each prints one JSON object)."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import rbpose.services.bench as _bench


def available() -> list[str]:
    """Names of the benchmarks present in this build."""
    return sorted(m.name for m in pkgutil.iter_modules(_bench.__path__))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=available(), help="which benchmark")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="options of that benchmark")


def run(args: argparse.Namespace) -> int:
    module = importlib.import_module(f"rbpose.services.bench.{args.name}")
    p = argparse.ArgumentParser(prog=f"rbpose bench {args.name}", description=(module.__doc__ or "").split("\n")[0])
    module.add_arguments(p)
    sub_args = p.parse_args(args.rest)
    sys.stdout.flush()
    return int(module.run(sub_args) or 0)
