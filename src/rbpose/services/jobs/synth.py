"""``rbpose synth``: write a synthetic BOP-format dataset (models, rgb, depth, scene_camera/gt/gt_info).

Example::

    rbpose synth --objects 006_mustard_bottle,005_tomato_soup_can --frames 100 --scenes 2 --out runs/synth \\
        --seed 1 --occlusion-start 40 --occlusion-frames 15
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rbpose.scene.synth import SynthConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--objects", required=True, help="comma-separated object names or BOP ids")
    parser.add_argument("--frames", type=int, default=100, help="frames per scene")
    parser.add_argument("--scenes", type=int, default=1, help="number of scenes")
    parser.add_argument("--out", required=True, help="output dataset folder")
    parser.add_argument("--split", default="test", help="split folder name (default test)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--occlusion-start", type=int, default=None, help="first fully occluded frame")
    parser.add_argument("--occlusion-frames", type=int, default=0, help="length of the full occlusion")
    parser.add_argument("--distractors", type=int, default=0, help="unannotated occluding objects per scene")
    parser.add_argument("--passing-planes", type=int, default=1, help="textured planes crossing the view")
    parser.add_argument("--translation-speed", type=float, default=0.10, help="m/s")
    parser.add_argument("--rotation-speed", type=float, default=30.0, help="deg/s")
    parser.add_argument("--z-range", type=float, nargs=2, default=(0.5, 1.2), metavar=("NEAR", "FAR"))
    parser.add_argument("--lighting-change", type=float, default=0.3)
    parser.add_argument("--motion-blur", type=float, default=0.5)
    parser.add_argument("--noise", type=float, default=2.0, help="sensor noise sigma (grey levels)")
    parser.add_argument("--jpeg-quality", type=int, default=90, help="0 = no JPEG artefacts")
    parser.add_argument("--background", choices=("real", "noise", "black"), default="real")
    parser.add_argument("--rgb-ext", choices=("png", "jpg"), default="png")
    parser.add_argument("--no-masks", action="store_true", help="do not write mask_visib/")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> SynthConfig:
    return SynthConfig(
        width=args.width, height=args.height, fps=args.fps, z_range=tuple(args.z_range),
        translation_speed=args.translation_speed, rotation_speed_deg=args.rotation_speed,
        distractors=args.distractors, passing_planes=args.passing_planes,
        occlusion_start=args.occlusion_start, occlusion_frames=args.occlusion_frames,
        lighting_change=args.lighting_change, motion_blur=args.motion_blur, noise_sigma=args.noise,
        jpeg_quality=args.jpeg_quality or None, background=args.background,
    )


def run(args: argparse.Namespace) -> int:
    from rbpose.scene.assets import ensure_assets
    from rbpose.scene.objects import get_object
    from rbpose.scene.synth import write_synthetic_dataset

    names = [s.strip() for s in args.objects.split(",") if s.strip()]
    if not names:
        raise ValueError("--objects is empty")
    if args.frames < 1 or args.scenes < 1:
        raise ValueError("--frames and --scenes must be >= 1")
    infos = [get_object(n) for n in names]
    if any(i.source == "ycb" for i in infos) or args.background == "real":
        ensure_assets(progress=not args.quiet)
    out = write_synthetic_dataset(Path(args.out), infos, n_frames=args.frames, n_scenes=args.scenes,
                                  seed=args.seed, config=config_from_args(args), split=args.split,
                                  rgb_ext=args.rgb_ext, write_masks=not args.no_masks, progress=not args.quiet)
    print(out, file=sys.stdout)
    return 0
