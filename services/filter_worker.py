"""``rbpose filter-worker``: host particle-filter tracks and publish their poses."""

from __future__ import annotations

import argparse
import os
import socket

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import add_bus_arguments, bus_config_from_args, file_section


def default_filter_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())[:40] or "host"
    return f"filter-{host}-{os.getpid()}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    parser.add_argument("--id", dest="filter_id", help="filter id (default filter-<host>-<pid>)")
    parser.add_argument("--particles", type=int, help="particles per track (default 100)")
    parser.add_argument("--reply-timeout-ms", type=float, help="abandon a scoring reply after this (default 250)")
    parser.add_argument("--seed", type=int, help="random seed (reproducible runs)")


def run(args: argparse.Namespace) -> int:
    from rbpose.filter_worker.params import FilterParams
    from rbpose.filter_worker.service import FilterOptions, FilterWorker

    section = file_section(args, "filter")
    params = FilterParams.from_dict(section.get("params"))
    if args.particles:
        params = params.override(n_particles=args.particles)
    options = FilterOptions(
        filter_id=args.filter_id or section.get("id") or default_filter_id(),
        params=params,
        object_params=section.get("objects", {}),
        reply_timeout_ms=args.reply_timeout_ms or section.get("reply_timeout_ms", 250.0),
        seed=args.seed if args.seed is not None else section.get("seed"),
    )
    stop = StopFlag()
    with session(bus_config_from_args(args)) as s:
        print(f"rbpose filter-worker {options.filter_id} up", flush=True)
        FilterWorker(s, options).run(stop)
    return 0
