"""``rbpose protocol``: write the protocol document and the JSON Schemas, generated from the message
declarations (``docs/protocol.md``, ``docs/schemas/<kind>.json``)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="docs", help="folder for protocol.md and schemas/ (default docs)")


def run(args: argparse.Namespace) -> int:
    from rbpose.proto.document import write

    for path in write(args.out):
        print(path)
    return 0
