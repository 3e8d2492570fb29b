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
                        help="auto (a model: the precision measured for it here; a profile: select_device's) and/or "
                             "float32 / bfloat16 / float16 / int8 (ONNX Runtime)")
    parser.add_argument("--device", default=None, help="cpu / cuda (default: automatic)")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads for torch (default 2)")
    parser.add_argument("--seconds", type=float, default=1.0, help="measuring time per case (s)")


def run(args: argparse.Namespace) -> int:
    import torch

    from rbpose.aae.model import PROFILES, TORCH_PRECISIONS, EncoderNet, load_encoder, load_encoder_net, select_device
    from rbpose.aae.onnx_int8 import calibration_crops
    from rbpose.aae.precision import candidate_encoder, encoder_throughput, smooth_crops
    from rbpose.common.machine import machine_info

    torch.set_num_threads(max(1, args.threads))
    choice = select_device(args.device)
    cases = []
    sources = [("model", args.model)] if args.model else [("profile", p) for p in args.profiles]
    for kind, what in sources:
        if kind == "model":
            net, _ = load_encoder_net(what)
        elif what in PROFILES:
            torch.manual_seed(0)
            net = EncoderNet(PROFILES[what])
        else:
            raise ValueError(f"unknown profile {what!r}; choose from {sorted(PROFILES)}")
        crops = None
        for dt in args.dtypes:
            if dt == "auto":
                enc = load_encoder(what, device=choice.device) if kind == "model" else \
                    candidate_encoder(str(choice.dtype).replace("torch.", ""), net)
                chosen_by = enc.reason or choice.reason
            elif dt in TORCH_PRECISIONS or dt == "int8":
                if dt == "int8" and crops is None:
                    crops = calibration_crops(what, net.profile.input_size) if kind == "model" else \
                        smooth_crops(net.profile.input_size).numpy()
                enc = candidate_encoder(dt, net, crops)
                chosen_by = "--dtypes"
            else:
                raise ValueError(f"unknown precision {dt!r}; choose auto, int8 or one of {sorted(TORCH_PRECISIONS)}")
            r = encoder_throughput(enc, tuple(args.batch), seconds=args.seconds)
            cases.append({"source": what, "profile": enc.profile.name, "input_size": enc.input_size,
                          "filters": list(enc.profile.filters), "dtype": enc.precision, "chosen_by": chosen_by, **r})
    print(json.dumps({"bench": "encoder", "device": str(choice.device), "reason": choice.reason,
                      "threads": torch.get_num_threads(), "machine": machine_info(), "cases": cases}, indent=1))
    return 0
