"""The ``rbpose`` command: one console script, subcommands imported lazily (so ``rbpose --help`` is fast and
torch is only loaded by the commands that need it).

Each subcommand lives in a module defining ``add_arguments(parser)`` and ``run(args) -> int``, by role:
``rbpose.services.<module>`` for the daemons and launchers (camera, gpu-worker, filter-worker, router, up,
demo), ``rbpose.services.tools.<module>`` for operator tools that talk to a running deployment (track, watch,
view, eval, load), ``rbpose.services.jobs.<module>`` for offline jobs (assets, object, synth, train, codebook,
model, protocol) and ``rbpose.services.bench.<name>`` for ``rbpose bench <name>``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# Rendering is headless everywhere: pick EGL before anything imports OpenGL.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# Several rbpose processes share few cores: OpenMP threads that spin while waiting make every process that
# shares a core with them crawl (measured: a 100-RoI encode took 105 ms instead of 11 ms next to one other
# busy process). Passive waiting must be chosen before torch loads its OpenMP runtime.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "run the whole pipeline on a synthetic camera and write a report (the main job)"),
    "up": ("up", "start a deployment (router, GPU worker, filter workers) from one config file"),
    "router": ("router", "run a Zenoh router (for multi-machine setups)"),
    "camera": ("camera", "publish frames from a camera, RealSense, video, image folder, BOP scene, MCAP recording "
                         "or synthetic scene"),
    "gpu-worker": ("gpu_worker", "serve RoI scoring requests (crop, encode, compare) on the GPU or CPU"),
    "filter-worker": ("filter_worker", "host particle-filter tracks and publish poses"),
    "track": ("tools.track", "start / stop / reset tracks"),
    "watch": ("tools.watch", "print poses as a live table or JSON lines; record a run (JSON lines or MCAP)"),
    "view": ("tools.view", "overlay poses on frames (MP4 or PNG stream), or serve a live Foxglove view"),
    "eval": ("tools.eval", "evaluate tracking on a BOP-format dataset through the real services"),
    "load": ("tools.load", "load test: C cameras x O objects against a running deployment"),
    "assets": ("jobs.assets", "fetch and cache the YCB meshes and background images"),
    "object": ("jobs.objects", "list the object registry or import a user mesh"),
    "synth": ("jobs.synth", "write a synthetic BOP-format dataset"),
    "train": ("jobs.train", "train an auto-encoder for an object and build its codebook"),
    "codebook": ("jobs.codebook", "rebuild the rotation codebook of a model folder"),
    "model": ("jobs.model", "model folder tools (report)"),
    "protocol": ("jobs.protocol", "write the protocol document and JSON Schemas (from the message declarations)"),
    "bench": ("bench", "benchmarks (JSON): bus, render, encoder, score, gpu, filter, accuracy, refiner, link, "
                        "confidence, search"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rbpose",
        description="rbpose: real-time 6D object pose tracking (PoseRBPF) over Zenoh.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def _load(module: str):
    return importlib.import_module(f"rbpose.services.{module}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    # Parse only the global part first; the subcommand parses the rest with its own parser.
    ns, rest = parser.parse_known_args(argv)
    if ns.command is None:
        parser.print_help()
        return 0
    logging.basicConfig(
        level=logging.WARNING - 10 * min(ns.verbose, 2) if ns.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    module_name, help_text = COMMANDS[ns.command]
    try:
        module = _load(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("rbpose.services"):
            print(f"rbpose {ns.command}: not available in this build ({exc.name} missing)", file=sys.stderr)
            return 2
        raise
    cmd_parser = argparse.ArgumentParser(prog=f"rbpose {ns.command}", description=help_text)
    module.add_arguments(cmd_parser)
    args = cmd_parser.parse_args(rest)
    args.command = ns.command
    args.verbose = ns.verbose
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError, KeyError) as exc:
        # Domain errors (bad config, unknown object, missing file) print a clear message, not a traceback.
        if ns.verbose:
            raise
        print(f"rbpose {ns.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
