"""Encoder throughput (RoIs/s) per profile, device and precision; prints one JSON object.

Examples::

    rbpose bench encoder                          # fast + full profiles, automatic device, batch 1 and 100
    rbpose bench encoder --model models/006_mustard_bottle --batch 1 100 400
"""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, help="a model folder (default: random weights of each profile)")
    parser.add_argument("--profiles", nargs="+", default=["fast", "full"], help="profiles (without --model)")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 100], help="batch sizes")
    parser.add_argument("--dtypes", nargs="+", default=["auto"],
                        help="auto (select_device's choice) and/or float32 / bfloat16 / float16")
    parser.add_argument("--device", default=None, help="cpu / cuda (default: automatic)")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads for torch (default 2)")
    parser.add_argument("--seconds", type=float, default=1.0, help="measuring time per case (s)")


def run(args: argparse.Namespace) -> int:
    import torch

    from rbpose.aae.model import PROFILES, Encoder, EncoderNet, load_encoder, select_device
    from rbpose.aae.precision import encoder_throughput
    from rbpose.common.machine import machine_info

    torch.set_num_threads(max(1, args.threads))
    choice = select_device(args.device)
    names = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
    cases = []
    sources = [("model", args.model)] if args.model else [("profile", p) for p in args.profiles]
    for kind, what in sources:
        for dt in args.dtypes:
            if kind == "model":
                enc = load_encoder(what, device=choice.device)  # auto: the precision measured for it here
                dtype = enc.dtype if dt == "auto" else names[dt]
                if dtype != enc.dtype:
                    enc = Encoder(enc.net.float(), choice.device, dtype, enc.sha256)
            else:
                dtype = choice.dtype if dt == "auto" else names[dt]
                if what not in PROFILES:
                    raise ValueError(f"unknown profile {what!r}; choose from {sorted(PROFILES)}")
                torch.manual_seed(0)
                enc = Encoder(EncoderNet(PROFILES[what]), choice.device, dtype)
            r = encoder_throughput(enc, tuple(args.batch), seconds=args.seconds)
            cases.append({"source": what, "profile": enc.profile.name, "input_size": enc.input_size,
                          "filters": list(enc.profile.filters), "dtype": str(dtype).replace("torch.", ""),
                          "chosen_by": enc.reason if dt == "auto" else "--dtypes", **r})
    print(json.dumps({"bench": "encoder", "device": str(choice.device), "reason": choice.reason,
                      "threads": torch.get_num_threads(), "machine": machine_info(),
                      "cases": cases}, indent=1))
    return 0
