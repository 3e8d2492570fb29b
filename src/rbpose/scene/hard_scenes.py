"""The hard scenes of ``rbpose bench accuracy``: what each kind of scene is, and their cached BOP datasets.

A :class:`SceneFamily` is one synthetic scene definition (objects, :class:`~rbpose.scene.synth.SynthConfig` as a
function of the number of frames, a seed base); a :class:`Kind` is one row of the benchmark's table: one tracked
object in one family (the cracker box hidden by a passing mustard bottle, and that mustard bottle itself, are two
kinds of the same family). Every family is 640x480 at 30 Hz with YCB-V intrinsics over a real photo background.
Seed ``s`` of a family is scene seed ``seed_base + s``; the seed bases (13100 ... 13600) are disjoint from the
demo's seed 0 and from every scene used to tune the filter before.

:func:`ensure_dataset` writes (once) a family's scenes as a BOP dataset under ``cache``
(default ``assets_dir() / "bench_accuracy"``), in a folder named by a hash of the definition and of the
generator's code (this module, ``scene/synth.py`` and ``scene/motion_plans.py``), so that a changed definition
regenerates. Scene ``s`` of the dataset is seed ``s``; scenes missing from a cached dataset are added (more
seeds), each written to a staging folder first and moved into place when complete.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rbpose.common.paths import assets_dir
from rbpose.scene.synth import SynthConfig

__all__ = [
    "YCBV_K",
    "GENERATOR_VERSION",
    "SceneFamily",
    "Kind",
    "FAMILIES",
    "KINDS",
    "kinds_by_name",
    "family_key",
    "dataset_dir",
    "ensure_dataset",
    "default_cache",
]

YCBV_K = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])
"""Intrinsics of the YCB-Video camera (its first camera, 640x480), px."""

GENERATOR_VERSION = 1
"""Bumped by hand when generation changes in a way the code hash would not show (e.g. an asset change)."""

_SOURCES = (Path(__file__), Path(__file__).with_name("synth.py"), Path(__file__).with_name("motion_plans.py"))


def _base(**changes) -> SynthConfig:
    """The common setting: 640x480, 30 Hz, real background, no planes or distractors, mild lighting drift."""
    cfg = dict(width=640, height=480, fps=30.0, passing_planes=0, distractors=0, lighting_change=0.2,
               motion_blur=0.5, noise_sigma=2.0, jpeg_quality=90, background="real", margin_px=120.0)
    cfg.update(changes)
    return SynthConfig(**cfg)


def _occlusion(n_frames: int, fps: float) -> tuple[int, int]:
    """(first fully occluded frame, frames) of a 1 s full occlusion placed at 40 % of the scene (shorter in a
    short scene)."""
    frames = int(min(round(fps), max(2, n_frames // 4)))
    return int(round(0.4 * n_frames)), frames


@dataclass(frozen=True)
class SceneFamily:
    """One scene definition. ``objects``: annotated objects (names); ``config(n_frames)`` its synthetic scene
    configuration; ``seed_base``: seed ``s`` is scene seed ``seed_base + s``; ``description``: what it shows."""

    name: str
    description: str
    objects: tuple[str, ...]
    seed_base: int
    config: Callable[[int], SynthConfig]
    K: tuple[tuple[float, ...], ...] = tuple(tuple(float(x) for x in row) for row in YCBV_K)

    def definition(self, n_frames: int) -> dict:
        """Everything that determines the scenes (JSON-ready): the hash of this keys the cache."""
        return {"name": self.name, "objects": list(self.objects), "seed_base": self.seed_base,
                "n_frames": int(n_frames), "K": [list(r) for r in self.K],
                "config": dataclasses.asdict(self.config(n_frames))}


@dataclass(frozen=True)
class Kind:
    """One row of the benchmark: ``object`` tracked in ``family``'s scenes (from the first image's pose)."""

    name: str
    description: str
    family: str
    object: str


def _plain(n: int) -> SynthConfig:
    return _base(z_range=(0.6, 1.1), translation_speed=0.05, rotation_speed_deg=20.0)


def _fast(n: int) -> SynthConfig:
    return _base(z_range=(0.7, 1.2), translation_speed=0.5, rotation_speed_deg=118.0, motion_blur=0.5)


def _passes(n: int) -> SynthConfig:
    return _base(z_range=(1.1, 1.4), translation_speed=0.04, rotation_speed_deg=15.0, margin_px=220.0,
                 occluder_passes=3, occluder_hide=(0.35, 0.7), occluder_gap_m=0.3)


def _hidden_jump(n: int) -> SynthConfig:
    start, frames = _occlusion(n, 30.0)
    return _base(z_range=(0.7, 1.1), translation_speed=0.08, rotation_speed_deg=25.0, occlusion_start=start,
                 occlusion_frames=frames, occlusion_transition=8, occlusion_jump_m=0.15, occlusion_jump_deg=50.0)


def _photometric(n: int) -> SynthConfig:
    return _base(z_range=(0.7, 1.1), translation_speed=0.08, rotation_speed_deg=25.0, gain_range=(0.3, 2.0),
                 gain_period_s=4.0, light_tint=0.35, noise_sigma=8.0, jpeg_quality=60)


def _orbit(n: int) -> SynthConfig:
    return _base(z_range=(0.8, 1.0), rotation_speed_deg=30.0, orbit_radius_m=0.15, orbit_period_s=6.0,
                 orbit_tilt_deg=10.0)


FAMILIES: dict[str, SceneFamily] = {f.name: f for f in (
    SceneFamily("plain", "slow 6D motion in plain view (5 cm/s, 20 deg/s)", ("006_mustard_bottle",), 13100, _plain),
    SceneFamily("fast", "fast motion, 0.5 m/s and 118 deg/s, with motion blur (half-frame exposure)",
                ("035_power_drill",), 13200, _fast),
    SceneFamily("passes", "the mustard bottle passes in front of the cracker box three times, 0.3 m nearer, "
                "each pass planned to hide 35-70 % of the box at its peak", ("003_cracker_box", "006_mustard_bottle"),
                13300, _passes),
    SceneFamily("hidden_jump", "1 s full occlusion by a sliding plane; while hidden the target jumps 15 cm "
                "and 50 deg", ("010_potted_meat_can",), 13400, _hidden_jump),
    SceneFamily("photometric", "light gain x0.3-x2 over 4 s cycles, coloured light (per-channel +-35 %), "
                "sensor noise sigma 8/255, JPEG quality 60", ("005_tomato_soup_can",), 13500, _photometric),
    SceneFamily("orbit", "three objects on one orbit (radius 15 cm, 6 s) passing in front of each other",
                ("010_potted_meat_can", "006_mustard_bottle", "005_tomato_soup_can"), 13600, _orbit),
)}

KINDS: tuple[Kind, ...] = (
    Kind("plain", "slow 6D motion in plain view", "plain", "006_mustard_bottle"),
    Kind("fast", "fast motion (0.5 m/s, 118 deg/s) with motion blur", "fast", "035_power_drill"),
    Kind("occluded", "35-70 % hidden by another object passing in front, three times", "passes", "003_cracker_box"),
    Kind("occluder", "the occluding object itself (same scenes as 'occluded')", "passes", "006_mustard_bottle"),
    Kind("hidden_jump", "1 s full occlusion, the target jumps 15 cm and 50 deg while hidden", "hidden_jump",
         "010_potted_meat_can"),
    Kind("photometric", "gain x0.3-x2, coloured light, noise sigma 8/255, JPEG 60", "photometric",
         "005_tomato_soup_can"),
    Kind("orbit", "three objects orbiting and occluding each other (target: the potted meat can)", "orbit",
         "010_potted_meat_can"),
)


def kinds_by_name(names: Sequence[str] | None = None) -> list[Kind]:
    """The kinds called ``names`` (all when None), in table order; ValueError naming an unknown one."""
    known = {k.name: k for k in KINDS}
    if not names:
        return list(KINDS)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown kind(s) {unknown}; kinds: {', '.join(known)}")
    return [k for k in KINDS if k.name in set(names)]


def default_cache() -> Path:
    return assets_dir() / "bench_accuracy"


def _code_hash() -> str:
    h = hashlib.sha256()
    for p in _SOURCES:
        h.update(p.read_bytes())
    return h.hexdigest()


def family_key(family: SceneFamily, n_frames: int) -> str:
    """Hash (hex) of the family's definition at ``n_frames``, the generator's code and the background images
    available (the scenes draw from them)."""
    from rbpose.scene.assets import background_images

    payload = {"definition": family.definition(n_frames), "generator_version": GENERATOR_VERSION,
               "code": _code_hash(), "backgrounds": [p.name for p in background_images()]}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def dataset_dir(family: SceneFamily, n_frames: int, cache: Path | None = None) -> Path:
    cache = default_cache() if cache is None else Path(cache)
    return cache / f"{family.name}-{n_frames}f-{family_key(family, n_frames)[:12]}"


def _scene_done(root: Path, scene_id: int) -> bool:
    return (root / "test" / f"{scene_id:06d}" / "scene_info.json").is_file()


def ensure_dataset(family: SceneFamily, n_frames: int, seeds: int, cache: Path | None = None,
                   progress: bool = True) -> Path:
    """The BOP dataset of ``family`` with scenes ``0 .. seeds - 1`` (seed ``s`` = scene ``s``) of ``n_frames``
    each, written into the cache where missing. Each scene folder gets a ``scene_info.json`` (seed, planned
    occluder passes, pose jump). Returns the dataset folder."""
    from tqdm import tqdm

    from rbpose.scene.bop import write_models
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh
    from rbpose.scene.synth import SyntheticScene, write_scene

    if n_frames < 2 or seeds < 1:
        raise ValueError(f"need at least 2 frames and 1 seed, got {n_frames} frames and {seeds} seeds")
    root = dataset_dir(family, n_frames, cache)
    missing = [s for s in range(seeds) if not _scene_done(root, s)]
    if not missing:
        return root
    root.mkdir(parents=True, exist_ok=True)
    infos = [get_object(o) for o in family.objects]
    if not (root / "rbpose_objects.json").is_file():
        write_models(root, infos)
    (root / "definition.json").write_text(json.dumps(family.definition(n_frames), indent=1))
    cfg = family.config(n_frames)
    K = np.array(family.K)
    staging = root / f".staging-{os.getpid()}"
    renderer = Renderer(cfg.width, cfg.height, msaa=cfg.msaa)
    meshes: dict[str, RenderMesh] = {}
    bar = tqdm(total=n_frames * len(missing), desc=f"scenes {family.name}", unit="frame", disable=not progress,
               file=sys.stderr)
    try:
        for s in missing:
            shutil.rmtree(staging, ignore_errors=True)
            scene = SyntheticScene(infos, n_frames, seed=family.seed_base + s, config=cfg, K=K, renderer=renderer,
                                   meshes=meshes)
            folder = write_scene(staging, s, scene, bar=bar)
            info = {"family": family.name, "seed": family.seed_base + s, "objects": list(family.objects),
                    "passes": scene.passes, "jump": scene.jump}
            (folder / "scene_info.json").write_text(json.dumps(info, indent=1))
            final = root / "test" / folder.name
            final.parent.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(final, ignore_errors=True)  # an incomplete scene of an interrupted run
            os.replace(folder, final)
    finally:
        bar.close()
        renderer.close()
        shutil.rmtree(staging, ignore_errors=True)
    return root
