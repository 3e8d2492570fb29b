"""What one load run is: its configuration, the criteria it must hold, the shapes a sweep tries."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


class LoadError(ValueError):
    """A load test that cannot run as asked (bad arguments, a service that failed or never answered)."""


@dataclass(frozen=True)
class LoadConfig:
    """One load configuration: ``cameras`` synthetic cameras, each showing ``objects`` (names, one track each),
    publishing at ``fps`` Hz images of ``width`` × ``height`` px looping over ``frames`` prerendered frames;
    measured for ``duration_s`` s after ``warmup_s`` s. ``particles`` None: the deployment's default."""

    cameras: int
    objects: tuple[str, ...]
    fps: float = 15.0
    duration_s: float = 10.0
    warmup_s: float = 3.0
    particles: int | None = None
    width: int = 640
    height: int = 480
    frames: int = 60
    translation_speed: float = 0.0
    rotation_speed_deg: float = 0.0
    stability_period_s: float = 60.0  # a soak's timeline period (reported when the run lasts two or more)

    def __post_init__(self) -> None:
        if self.cameras < 1:
            raise LoadError(f"--cameras must be >= 1, got {self.cameras}")
        if not self.objects:
            raise LoadError("--objects must be >= 1")
        if not self.fps > 0:
            raise LoadError(f"--fps must be > 0, got {self.fps}")
        if not self.stability_period_s > 0:
            raise LoadError(f"--stability-period must be > 0 s, got {self.stability_period_s}")
        if not self.duration_s > 0:
            raise LoadError(f"--duration must be > 0 s, got {self.duration_s}")
        if self.warmup_s < 0:
            raise LoadError(f"--warmup must be >= 0 s, got {self.warmup_s}")
        if self.particles is not None and self.particles < 1:
            raise LoadError(f"--particles must be >= 1, got {self.particles}")
        if self.width < 64 or self.height < 64:
            raise LoadError(f"--width/--height must be at least 64 px, got {self.width}x{self.height}")
        if self.frames < 1:
            raise LoadError(f"--frames must be >= 1, got {self.frames}")
        if self.translation_speed < 0 or self.rotation_speed_deg < 0:
            raise LoadError("--translation-speed and --rotation-speed must be >= 0")

    @property
    def tracks(self) -> int:
        return self.cameras * len(self.objects)

    def label(self) -> str:
        return f"{self.cameras}x{len(self.objects)}"


@dataclass(frozen=True)
class Criteria:
    """When a configuration holds: every track publishes measured poses (from a scoring reply of their own
    frame) at no less than ``target_hz × (1 - rate_tolerance)`` and its latency p99 is at most ``max_p99_ms``."""

    target_hz: float = 15.0
    rate_tolerance: float = 0.05
    max_p99_ms: float = 150.0

    @property
    def min_rate_hz(self) -> float:
        return self.target_hz * (1.0 - self.rate_tolerance)

    def to_json(self) -> dict:
        return {
            "target_hz": self.target_hz,
            "min_rate_hz": round(self.min_rate_hz, 3),
            "rate": "measured poses (from a scoring reply of their own frame) per second, every track",
            "max_p99_ms": self.max_p99_ms,
        }


def object_cycle(n_objects: int, names: Sequence[str]) -> tuple[str, ...]:
    """``n_objects`` names taken from ``names`` in order, cycling when there are fewer names."""
    if n_objects < 1:
        raise LoadError(f"--objects must be >= 1, got {n_objects}")
    if not names:
        raise LoadError("no objects to track: no shipped model folders (models/*/ with model.json and encoder.pt)")
    return tuple(names[i % len(names)] for i in range(n_objects))


def resolve_object_names(requested: str | None, shipped: Sequence[str]) -> list[str]:
    """The object names to cycle through: ``requested`` (comma-separated, each a shipped model) or all shipped
    ones. Raises :class:`LoadError` naming an unknown object."""
    if not requested:
        if not shipped:
            raise LoadError("no shipped model folders found (models/*/ with model.json and encoder.pt): "
                            "train one first")
        return list(shipped)
    names = [n.strip() for n in requested.split(",") if n.strip()]
    if not names:
        raise LoadError(f"--object-names is empty: {requested!r}")
    for n in names:
        if n not in shipped:
            raise LoadError(f"unknown object {n!r}: no shipped model; shipped models: {', '.join(shipped) or 'none'}")
    return names


def sweep_shapes(max_tracks: int = 16, max_cameras: int = 4) -> list[tuple[int, int]]:
    """(cameras, objects) pairs by growing track count, fewer cameras first within a count:
    1×1, 1×2, 2×1, 1×3, 3×1, 1×4, 2×2, 4×1, ... up to ``max_tracks`` tracks and ``max_cameras`` cameras."""
    out = []
    for n in range(1, max_tracks + 1):
        pairs = [(c, n // c) for c in range(1, min(n, max_cameras) + 1) if n % c == 0]
        out += pairs
    return out


# -------------------------------------------------------------------------------------------------------------
# Recording what the bus carries (Zenoh callbacks only append)


def scene_config(cfg: LoadConfig):
    """The :class:`rbpose.scene.synth.SynthConfig` of the cameras' scene. The camera process gets the same
    through its command line (:func:`camera_args`); ``tests/services/tools/test_load.py`` checks that the camera's
    own parse of those arguments gives exactly this."""
    from rbpose.scene.synth import SynthConfig

    return SynthConfig(width=cfg.width, height=cfg.height, fps=cfg.fps, occlusion_start=None, occlusion_frames=0,
                       translation_speed=cfg.translation_speed, rotation_speed_deg=cfg.rotation_speed_deg,
                       jpeg_quality=None)


def camera_args(cfg: LoadConfig, camera: str, seed: int) -> list[str]:
    """The ``rbpose camera`` command line of camera ``camera`` (its scene: :func:`scene_config`, ``seed``)."""
    return [
        "camera", "--source", "synthetic", "--camera", camera, "--objects", ",".join(cfg.objects),
        "--frames", str(cfg.frames), "--fps", f"{cfg.fps:g}", "--seed", str(seed), "--width", str(cfg.width),
        "--height", str(cfg.height), "--translation-speed", f"{cfg.translation_speed:g}",
        "--rotation-speed", f"{cfg.rotation_speed_deg:g}", "--loop", "--wait-roles", "launcher",
    ]
