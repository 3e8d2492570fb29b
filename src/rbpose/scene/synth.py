"""Synthetic scenes: textured objects moving smoothly in front of a real background, with ground truth.

A :class:`SyntheticScene` is fully determined by its objects, :class:`SynthConfig` and seed. Trajectories
are computed at construction; :meth:`SyntheticScene.frame` renders any frame on demand (random access,
same result every time), and iterating yields all frames in order. Each :class:`SynthFrame` holds the
image, the depth, ``K`` and per-object ground truth (``T_cam_obj``, visible fraction, boxes, masks).

What a scene contains (all configurable):
- annotated objects on smooth 6D trajectories: constant speed along a smooth closed curve in (u, v, z)
  (kept in view, z in ``z_range``), rotation at constant angular speed about a slowly turning axis;
- unannotated distractor objects (occluders that are objects) and textured planes crossing the view;
- a full-occlusion period: a textured plane slides in front of the annotated objects, hides them
  completely for ``occlusion_frames`` frames from ``occlusion_start``, and slides out again;
- slow lighting changes (ambient and directional intensity, light direction, colour temperature);
- a real background image (from ``rbpose assets fetch``) composited behind the render, at a constant depth;
- motion blur along each frame's image motion, Gaussian sensor noise, JPEG artefacts, depth noise.

Options for harder scenes (all off by default; a default scene is the same, pixel for pixel, as before they
existed, because each option draws from its own random stream ``default_rng([seed, tag])``):
- ``occluder_passes``: annotated object 1 (the occluder) passes in front of annotated object 0 (the target)
  that many times, each pass planned to hide a fraction in ``occluder_hide`` of the target at its peak;
- ``occlusion_jump_m`` / ``occlusion_jump_deg``: in the middle of the full-occlusion period every annotated
  object's pose jumps by that distance (random direction, kept in view) and rotation (random axis);
- ``gain_range``: an image gain that swings between the two values over time (exposure), ``light_tint``: a
  slowly changing colour of the light (per-channel gains of that relative amplitude);
- ``orbit_radius_m``: the annotated objects circle one common centre, equally spaced, on an orbit tilted
  ``orbit_tilt_deg`` out of the horizontal plane, so that they pass in front of each other.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix, project_points, random_rotations
from rbpose.scene.motion_plans import MotionPlanner
from rbpose.scene.objects import ObjectInfo, get_object
from rbpose.scene.renderer import Light, Lights, Renderer, RenderMesh

_SKY_TEXTURES = {"cloudy", "dawn", "night", "stormy"}

__all__ = ["SynthConfig", "SynthObjectGT", "SynthFrame", "SyntheticScene", "default_K", "textured_plane", "write_scene",
           "write_synthetic_dataset"]


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of a synthetic scene (lengths in metres, speeds per second, times in frames).

    ``occlusion_start`` None: no full-occlusion period. ``jpeg_quality`` None: no JPEG artefacts.
    ``background`` ``"real"`` (an image from the assets; falls back to noise if none), ``"noise"``
    (smooth random colours) or ``"black"``.
    """

    width: int = 640
    height: int = 480
    fps: float = 30.0
    z_range: tuple[float, float] = (0.5, 1.2)
    translation_speed: float = 0.10  # m/s along the path
    rotation_speed_deg: float = 30.0  # deg/s
    margin_px: float = 40.0  # object centres stay this far inside the image
    distractors: int = 0  # unannotated YCB objects moving around as occluders
    passing_planes: int = 0  # textured planes crossing the view once each
    occlusion_start: int | None = None
    occlusion_frames: int = 0
    occlusion_transition: int = 8  # frames for the occluder to slide in / out
    lighting_change: float = 0.3  # relative amplitude of the slow lighting changes (0 = constant)
    motion_blur: float = 0.5  # exposure as a fraction of the frame interval (0 = no blur)
    noise_sigma: float = 2.0  # Gaussian sensor noise, grey levels
    jpeg_quality: int | None = 90
    depth_noise: bool = True  # z-dependent Gaussian noise on the depth image
    background: str = "real"
    background_depth_range: tuple[float, float] = (1.6, 3.0)
    msaa: bool = False
    max_texture_px: int = 1024
    # -- options for harder scenes (see the module docstring); the defaults leave a scene as it always was
    occluder_passes: int = 0  # passes of annotated object 1 in front of annotated object 0
    occluder_hide: tuple[float, float] = (0.35, 0.7)  # peak hidden fraction of the target per pass, drawn in
    occluder_gap_m: float = 0.3  # the occluder's reference point is this much nearer than the target's
    occlusion_jump_m: float = 0.0  # pose jump in the middle of the full occlusion: translation (m) ...
    occlusion_jump_deg: float = 0.0  # ... and rotation (deg)
    gain_range: tuple[float, float] | None = None  # image gain over time, between these two values
    gain_period_s: float = 4.0
    light_tint: float = 0.0  # relative amplitude of the per-channel gains of a slowly changing light colour
    orbit_radius_m: float = 0.0  # > 0: the annotated objects orbit one centre (m)
    orbit_period_s: float = 6.0
    orbit_tilt_deg: float = 10.0  # tilt of the orbit's plane out of the horizontal (camera x-z) plane

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size must be at least 16x16, got {self.width}x{self.height}")
        if not 0 < self.z_range[0] < self.z_range[1]:
            raise ValueError(f"z_range must satisfy 0 < near < far, got {self.z_range}")
        if self.fps <= 0 or self.translation_speed < 0 or self.rotation_speed_deg < 0:
            raise ValueError("fps must be > 0 and speeds >= 0")
        if self.occlusion_start is not None and (self.occlusion_start < 0 or self.occlusion_frames < 0):
            raise ValueError("occlusion_start and occlusion_frames must be >= 0")
        if self.background not in ("real", "noise", "black"):
            raise ValueError(f"background must be 'real', 'noise' or 'black', got {self.background!r}")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100] or None, got {self.jpeg_quality}")
        if 2 * self.margin_px >= min(self.width, self.height):
            raise ValueError(f"margin_px {self.margin_px} too large for {self.width}x{self.height}")
        if self.occluder_passes < 0 or not 0 <= self.occluder_hide[0] <= self.occluder_hide[1] <= 1:
            raise ValueError(f"occluder_passes must be >= 0 and occluder_hide within [0, 1] in order, got "
                             f"{self.occluder_passes} and {self.occluder_hide}")
        if self.occluder_gap_m <= 0:
            raise ValueError(f"occluder_gap_m must be > 0, got {self.occluder_gap_m}")
        if self.occlusion_jump_m < 0 or self.occlusion_jump_deg < 0:
            raise ValueError("occlusion_jump_m and occlusion_jump_deg must be >= 0")
        if (self.occlusion_jump_m or self.occlusion_jump_deg) and (self.occlusion_start is None
                                                                   or self.occlusion_frames < 2):
            raise ValueError("a pose jump needs a full-occlusion period of at least 2 frames")
        if self.gain_range is not None and not 0 < self.gain_range[0] <= self.gain_range[1]:
            raise ValueError(f"gain_range must satisfy 0 < low <= high, got {self.gain_range}")
        if self.gain_period_s <= 0 or not 0 <= self.light_tint < 1:
            raise ValueError("gain_period_s must be > 0 and light_tint in [0, 1)")
        if self.orbit_radius_m < 0 or self.orbit_period_s <= 0:
            raise ValueError("orbit_radius_m must be >= 0 and orbit_period_s > 0")
        if self.orbit_radius_m > 0 and self.occluder_passes > 0:
            raise ValueError("an orbit and planned occluder passes cannot be combined")


@dataclass
class SynthObjectGT:
    """Ground truth of one annotated object in one frame.

    T_cam_obj (4, 4) metres, mesh frame; visib_fract = visible / unoccluded pixels (0 when out of view);
    bbox_obj / bbox_visib (x, y, w, h) px of the projected model / visible mask ([-1]*4 when empty);
    px_count_all / px_count_visib pixels; mask_visib (H, W) bool.
    """

    name: str
    bop_id: int | None
    T_cam_obj: np.ndarray
    visib_fract: float
    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_visib: int
    px_count_valid: int
    mask_visib: np.ndarray = field(repr=False)


@dataclass
class SynthFrame:
    """One frame: rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = invalid), K (3, 3), stamp_ns,
    ground truth per annotated object (in the scene's object order), mask (H, W) uint16 (i + 1 = objects[i]
    visible, 0 elsewhere)."""

    index: int
    stamp_ns: int
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    objects: list[SynthObjectGT]
    mask: np.ndarray = field(repr=False)


def default_K(width: int, height: int) -> np.ndarray:
    """A RealSense-like pinhole camera: f = 600 px at 640 px width, principal point at the image centre."""
    f = 600.0 * width / 640.0
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def textured_plane(size_m: tuple[float, float], image: np.ndarray | None, rng: np.random.Generator):
    """A ``trimesh`` rectangle in its z = 0 plane, centred, textured with ``image`` (H, W, 3) uint8 (or a
    random smooth pattern when None)."""
    import trimesh
    from PIL import Image

    w, h = size_m
    v = np.array([[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]])
    f = np.array([[0, 2, 1], [0, 3, 2]])  # facing -z, i.e. towards a camera looking along +z
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], dtype=np.float64)
    if image is None:
        image = _smooth_noise((64, 64), rng)
    vis = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(np.ascontiguousarray(image)))
    return trimesh.Trimesh(v, f, visual=vis, process=False)


def _smooth_noise(hw: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    import cv2

    small = rng.integers(0, 256, size=(max(2, hw[0] // 16), max(2, hw[1] // 16), 3)).astype(np.uint8)
    return cv2.resize(small, (hw[1], hw[0]), interpolation=cv2.INTER_CUBIC)


def _load_rgb(path: Path, max_side: int = 1024) -> np.ndarray:
    from PIL import Image

    im = Image.open(path).convert("RGB")
    if max(im.size) > max_side:
        s = max_side / max(im.size)
        im = im.resize((max(1, int(im.size[0] * s)), max(1, int(im.size[1] * s))))
    return np.asarray(im)


# ---------------------------------------------------------------------------------------------------------
# Trajectories


def _smooth_closed_curve(rng: np.random.Generator, n: int, harmonics: int = 3) -> np.ndarray:
    """A smooth periodic curve (n, 3) with each coordinate in [-1, 1] (sum of random low harmonics)."""
    s = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    out = np.zeros((n, 3))
    for d in range(3):
        for k in range(1, harmonics + 1):
            out[:, d] += rng.normal() / k * np.sin(k * s + rng.uniform(0, 2 * np.pi))
        out[:, d] -= out[:, d].mean()
        out[:, d] /= max(np.abs(out[:, d]).max(), 1e-9)
    return out


def _translation_path(rng, n_frames, K, cfg: SynthConfig, z_range=None) -> np.ndarray:
    """Translations (n_frames, 3) m at constant speed along a smooth closed curve kept inside the image."""
    z0, z1 = cfg.z_range if z_range is None else z_range
    # sub-range of the image and depth this object explores
    u_lo, u_hi = cfg.margin_px, cfg.width - 1 - cfg.margin_px
    v_lo, v_hi = cfg.margin_px, cfg.height - 1 - cfg.margin_px
    fine = 4096
    c = _smooth_closed_curve(rng, fine)
    span = rng.uniform(0.3, 0.9, size=3)
    centre = rng.uniform(-1 + span, 1 - span)
    c = centre + span * c  # still in [-1, 1]
    u = u_lo + (c[:, 0] + 1) / 2 * (u_hi - u_lo)
    v = v_lo + (c[:, 1] + 1) / 2 * (v_hi - v_lo)
    z = z0 + (c[:, 2] + 1) / 2 * (z1 - z0)
    t = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    # arc-length re-parametrisation: constant speed, starting at a random point, wrapping around
    seg = np.linalg.norm(np.diff(np.vstack([t, t[:1]]), axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    step = cfg.translation_speed / cfg.fps
    s = (rng.uniform(0, total) + step * np.arange(n_frames)) % max(total, 1e-12)
    tt = np.vstack([t, t[:1]])
    return np.stack([np.interp(s, arc, tt[:, d]) for d in range(3)], axis=1)


def _rotation_path(rng, n_frames, cfg: SynthConfig) -> np.ndarray:
    """Rotations (n_frames, 3, 3): constant angular speed about an axis that turns slowly."""
    R = random_rotations(1, rng)[0]
    omega = np.radians(cfg.rotation_speed_deg) / cfg.fps
    axis_path = _smooth_closed_curve(rng, max(n_frames, 2), harmonics=2) + rng.normal(size=3) * 0.5
    out = np.empty((n_frames, 3, 3))
    for i in range(n_frames):
        out[i] = R
        a = axis_path[i] / max(np.linalg.norm(axis_path[i]), 1e-9)
        R = axis_angle_to_matrix(a * omega) @ R
    return out


def _ramp(i: int, a: int, b: int) -> float:
    """0 before frame a, 1 after frame b, linear in between."""
    if b <= a:
        return float(i >= a)
    return float(np.clip((i - a) / (b - a), 0.0, 1.0))


# ---------------------------------------------------------------------------------------------------------
# The scene


class SyntheticScene:
    """A deterministic synthetic video of ``objects`` (names, BOP ids or :class:`ObjectInfo`).

    ``n_frames``: length; ``seed``: everything random derives from it; ``K``: intrinsics (3, 3), default
    :func:`default_K`; ``renderer``: share one :class:`Renderer` between scenes (created if None);
    ``meshes``: optional cache name -> :class:`RenderMesh` shared between scenes.
    """

    def __init__(
        self,
        objects: Sequence[str | int | ObjectInfo],
        n_frames: int,
        seed: int = 0,
        config: SynthConfig | None = None,
        K: np.ndarray | None = None,
        renderer: Renderer | None = None,
        meshes: dict[str, RenderMesh] | None = None,
        start_ns: int = 0,
    ) -> None:
        if n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        if not objects:
            raise ValueError("a synthetic scene needs at least one object")
        self.config = cfg = config or SynthConfig()
        self.infos = [o if isinstance(o, ObjectInfo) else get_object(o) for o in objects]
        self.n_frames, self.seed, self.start_ns = int(n_frames), int(seed), int(start_ns)
        self.K = default_K(cfg.width, cfg.height) if K is None else np.asarray(K, dtype=np.float64)
        if self.K.shape != (3, 3):
            raise ValueError(f"K must be (3, 3), got {self.K.shape}")
        self._own_renderer = renderer is None
        self._renderer = renderer
        self._meshes = {} if meshes is None else meshes
        rng = np.random.default_rng(self.seed)

        # annotated objects
        self._paths = [(_translation_path(rng, n_frames, self.K, cfg), _rotation_path(rng, n_frames, cfg))
                       for _ in self.infos]
        # distractors: other YCB objects, annotated nowhere
        from rbpose.scene.objects import YCB_OBJECTS

        pool = [n for n in YCB_OBJECTS if n not in {i.name for i in self.infos}] or list(YCB_OBJECTS)
        self._distractors = [get_object(pool[int(rng.integers(len(pool)))]) for _ in range(cfg.distractors)]
        self._distractor_paths = [(_translation_path(rng, n_frames, self.K, cfg), _rotation_path(rng, n_frames, cfg))
                                  for _ in self._distractors]
        # textures for planes and the background
        from rbpose.scene.assets import background_images, texture_images

        # sky boxes (cloudy, dawn, night, stormy) do not look like surfaces
        textures = [p for p in texture_images() if p.stem not in _SKY_TEXTURES]
        backgrounds = background_images()
        self._plane_images = [
            _load_rgb(textures[int(rng.integers(len(textures)))], 512) if textures else _smooth_noise((64, 64), rng)
            for _ in range(cfg.passing_planes + 1)
        ]
        self._passing = []
        for _ in range(cfg.passing_planes):
            t0 = int(rng.integers(0, max(1, n_frames)))
            dur = int(rng.integers(max(2, n_frames // 6), max(3, n_frames // 2) + 1))
            z = float(rng.uniform(0.3, cfg.z_range[0]))
            side = float(rng.uniform(0.08, 0.25))
            v = float(rng.uniform(cfg.margin_px, cfg.height - cfg.margin_px))
            self._passing.append((t0, dur, z, side, v, int(rng.choice([-1, 1]))))
        if cfg.background == "real" and backgrounds:
            self._background = self._fit_background(_load_rgb(backgrounds[int(rng.integers(len(backgrounds)))],
                                                              2048), rng)
        elif cfg.background == "black":
            self._background = np.zeros((cfg.height, cfg.width, 3), np.uint8)
        else:
            self._background = _smooth_noise((cfg.height, cfg.width), rng)
        self._background_depth = float(rng.uniform(*cfg.background_depth_range))
        self._light_phase = rng.uniform(0, 2 * np.pi, size=4)
        self._plane_meshes: dict[tuple, RenderMesh] = {}

        # Options for harder scenes, each drawing from its own random stream (a default scene draws nothing more).
        # self.passes: planned occluder passes (frame, drawn and planned hidden fraction); self.jump: the pose jump
        # (frame, translation m, rotation deg); self._unjumped: the paths without the jump (scene/motion_plans.py)
        plans = MotionPlanner(self.infos, self._paths, self.K, cfg, self.n_frames, self._hull_points)
        if cfg.orbit_radius_m > 0:
            plans.plan_orbit(np.random.default_rng([self.seed, 1303]))
        if cfg.occluder_passes > 0:
            plans.plan_passes(np.random.default_rng([self.seed, 1302]))
        if cfg.occlusion_jump_m > 0 or cfg.occlusion_jump_deg > 0:
            plans.plan_jump(np.random.default_rng([self.seed, 1301]))
        self.passes, self.jump, self._unjumped = plans.passes, plans.jump, plans.unjumped
        self._photo_phase = np.random.default_rng([self.seed, 1304]).uniform(0, 2 * np.pi, size=4)

    def _hull_points(self, info: ObjectInfo, max_points: int = 3000) -> np.ndarray:
        """Mesh vertices (V, 3) relative to the reference point, subsampled (for silhouettes)."""
        v = self._mesh(info).vertices - info.center_m
        return v[:: max(1, int(np.ceil(len(v) / max_points)))]

    def _unjumped_poses(self, i: int) -> list[np.ndarray]:
        assert self._unjumped is not None
        return [pose_matrix(R[i], t[i]) for t, R in self._unjumped]

    def photometric_gains(self, i: int) -> np.ndarray:
        """Per-channel gains (3,) float32 multiplying frame ``i`` (exposure ``gain_range`` x light colour
        ``light_tint``); ones when neither option is set."""
        cfg, ph = self.config, self._photo_phase
        s = i / cfg.fps
        g = np.ones(3)
        if cfg.gain_range is not None:
            lo, hi = np.log(cfg.gain_range[0]), np.log(cfg.gain_range[1])
            g *= np.exp(lo + (hi - lo) * 0.5 * (1.0 + np.sin(2 * np.pi * s / cfg.gain_period_s + ph[0])))
        if cfg.light_tint > 0:
            tint = 1.0 + cfg.light_tint * np.sin(2 * np.pi * s / np.array([5.0, 7.0, 9.0]) + ph[1:])
            g *= tint / tint.mean()
        return g.astype(np.float32)

    # -- helpers --------------------------------------------------------------------------------------
    def _fit_background(self, img: np.ndarray, rng) -> np.ndarray:
        """Random crop of the image with the output aspect ratio, resized to the output size."""
        import cv2

        H, W = self.config.height, self.config.width
        h, w = img.shape[:2]
        scale = rng.uniform(0.6, 1.0)
        ch = int(min(h, w * H / W) * scale)
        cw = int(ch * W / H)
        y = int(rng.integers(0, h - ch + 1))
        x = int(rng.integers(0, w - cw + 1))
        crop = img[y:y + ch, x:x + cw]
        if rng.uniform() < 0.5:
            crop = crop[:, ::-1]
        return cv2.resize(np.ascontiguousarray(crop), (W, H), interpolation=cv2.INTER_AREA)

    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            self._renderer = Renderer(self.config.width, self.config.height, msaa=self.config.msaa)
        return self._renderer

    def _mesh(self, info: ObjectInfo) -> RenderMesh:
        m = self._meshes.get(info.name)
        if m is None:
            m = RenderMesh.from_object(info, max_texture_px=self.config.max_texture_px)
            self._meshes[info.name] = m
        return m

    def _plane(self, key: tuple, size: tuple[float, float], image: np.ndarray) -> RenderMesh:
        m = self._plane_meshes.get(key)
        if m is None:
            m = RenderMesh.from_trimesh(textured_plane(size, image, np.random.default_rng(0)), f"plane{key}")
            self._plane_meshes[key] = m
        return m

    def poses(self, i: int) -> list[np.ndarray]:
        """Ground-truth ``T_cam_obj`` (4, 4) of the annotated objects at frame ``i`` (no rendering)."""
        self._check_index(i)
        return [pose_matrix(R[i], t[i]) for t, R in self._paths]

    def _check_index(self, i: int) -> None:
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame {i} out of range [0, {self.n_frames})")

    def stamp_ns(self, i: int) -> int:
        return self.start_ns + int(round(i * 1e9 / self.config.fps))

    def _lights(self, i: int) -> Lights:
        a = self.config.lighting_change
        ph = self._light_phase
        s = i / self.config.fps
        amb = 0.5 * (1 + a * np.sin(2 * np.pi * s / 7.0 + ph[0]))
        inten = 2.0 * (1 + a * np.sin(2 * np.pi * s / 5.0 + ph[1]))
        tilt = 0.6 * a * np.array([np.sin(2 * np.pi * s / 6.0 + ph[2]), np.cos(2 * np.pi * s / 9.0 + ph[3]), 0.0])
        warm = 0.15 * a * np.sin(2 * np.pi * s / 11.0 + ph[2])
        colour = (1.0, 1.0 - abs(warm) * 0.5, 1.0 - warm) if warm > 0 else (1.0 + warm, 1.0 + warm * 0.5, 1.0)
        return Lights(ambient=(amb, amb, amb),
                      lights=(Light("directional", color=tuple(float(c) for c in colour), intensity=float(inten),
                                    direction=tuple(float(x) for x in np.array([0, 0, 1.0]) + tilt)),))

    def _occluder_items(self, i: int, T_objs: list[np.ndarray]) -> list[tuple[RenderMesh, np.ndarray]]:
        cfg = self.config
        items = []
        K = self.K
        # full-occlusion plane: covers all annotated objects from occlusion_start for occlusion_frames
        if cfg.occlusion_start is not None and cfg.occlusion_frames > 0:
            a, n, tr = cfg.occlusion_start, cfg.occlusion_frames, max(1, cfg.occlusion_transition)
            cover = _ramp(i, a - tr, a) * (1.0 - _ramp(i, a + n, a + n + tr))
            if cover > 0:
                cover_T, cover_infos = T_objs, self.infos
                if self._unjumped is not None:  # cover the objects where they are both before and after the jump
                    cover_T, cover_infos = T_objs + self._unjumped_poses(i), self.infos + self.infos
                z = max(0.12, 0.6 * min(T[2, 3] for T in cover_T))
                # cover the union of the objects' projected bounding spheres, at depth z
                uv = np.array([project_points(T[:3, 3], K) for T in cover_T])
                rad = np.array([info.diameter_m / 2 * K[0, 0] / T[2, 3] for info, T in zip(cover_infos, cover_T,
                                                                                               strict=True)])
                lo = (uv - rad[:, None]).min(axis=0) - 20
                hi = (uv + rad[:, None]).max(axis=0) + 20
                side_px = float(max(hi - lo)) * 1.3
                side_m = side_px * z / K[0, 0]
                c = (lo + hi) / 2
                # slide in from the left edge and out to the right edge
                off_px = (1.0 - cover) * (cfg.width + side_px) * (1 if i >= a + n else -1)
                u_c = c[0] + off_px
                t = np.array([(u_c - K[0, 2]) / K[0, 0] * z, (c[1] - K[1, 2]) / K[1, 1] * z, z])
                # one unit plane, scaled by its pose (pyrender nodes accept scaled poses)
                mesh = self._plane(("occ",), (1.0, 1.0), self._plane_images[-1])
                T = pose_matrix(np.eye(3) * side_m, t)
                items.append((mesh, T))
        for k, (t0, dur, z, side, v, direction) in enumerate(self._passing):
            if t0 <= i < t0 + dur:
                p = (i - t0) / max(1, dur - 1)
                side_px = side * K[0, 0] / z
                u = -side_px + p * (cfg.width + 2 * side_px)
                if direction < 0:
                    u = cfg.width - u
                t = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
                R = axis_angle_to_matrix(np.array([0.0, 0.0, 0.3 * k]))
                items.append((self._plane(("pass", k), (side, side), self._plane_images[k]), pose_matrix(R, t)))
        return items

    # -- frames ---------------------------------------------------------------------------------------
    def frame(self, i: int) -> SynthFrame:
        """Render frame ``i`` (deterministic: the same pixels for the same scene, seed and frame)."""
        import cv2

        self._check_index(i)
        cfg = self.config
        H, W = cfg.height, cfg.width
        rng = np.random.default_rng([self.seed, i, 7])
        T_objs = self.poses(i)
        items = [(self._mesh(info), T) for info, T in zip(self.infos, T_objs, strict=True)]
        items += [(self._mesh(info), pose_matrix(R[i], t[i]))
                  for info, (t, R) in zip(self._distractors, self._distractor_paths, strict=True)]
        items += self._occluder_items(i, T_objs)
        n_obj = len(self.infos)
        out = self.renderer.render(items, self.K, width=W, height=H, lights=self._lights(i), amodal=True)

        fg = out.depth > 0
        alpha = fg.astype(np.float32)
        layer = out.rgb.astype(np.float32)
        if cfg.motion_blur > 0 and i > 0:
            # image motion of the annotated objects' centres over the exposure
            cur, prev = T_objs, self.poses(i - 1)
            if self._unjumped is not None and self.jump is not None and i == self.jump["frame"]:
                cur, prev = self._unjumped_poses(i), self._unjumped_poses(i - 1)  # no blur from the jump itself
            d = np.mean([project_points(T[:3, 3], self.K) - project_points(P[:3, 3], self.K)
                         for T, P in zip(cur, prev, strict=True)], axis=0) * cfg.motion_blur
            length = float(np.linalg.norm(d))
            if length >= 1.0:
                k = int(np.ceil(length)) | 1
                kernel = np.zeros((k, k), np.float32)
                c = k // 2
                for s in np.linspace(-0.5, 0.5, 2 * k):
                    kernel[int(round(c + s * d[1])), int(round(c + s * d[0]))] += 1
                kernel /= kernel.sum()
                layer = cv2.filter2D(layer * alpha[..., None], -1, kernel)
                alpha = cv2.filter2D(alpha, -1, kernel)
                layer = np.where(alpha[..., None] > 1e-6, layer / np.maximum(alpha[..., None], 1e-6), 0)
        rgb = layer * alpha[..., None] + self._background.astype(np.float32) * (1 - alpha[..., None])
        if cfg.gain_range is not None or cfg.light_tint > 0:
            rgb = rgb * self.photometric_gains(i)[None, None, :]
        if cfg.noise_sigma > 0:
            rgb += rng.normal(0.0, cfg.noise_sigma, size=rgb.shape).astype(np.float32)
        rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        if cfg.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY,
                                                                                  cfg.jpeg_quality])
            rgb = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

        depth = np.where(fg, out.depth, np.float32(self._background_depth)).astype(np.float32)
        if cfg.depth_noise:
            sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2  # Kinect-like axial noise (m)
            depth = (depth + rng.normal(size=depth.shape).astype(np.float32) * sigma).astype(np.float32)
            depth[depth < 0] = 0
        valid = depth > 0

        gts = []
        mask = np.where(out.mask <= n_obj, out.mask, 0).astype(np.uint16)
        for k, (info, T) in enumerate(zip(self.infos, T_objs, strict=True)):
            amodal = out.amodal_depth[k] > 0
            visib = out.mask == k + 1
            n_all, n_vis = int(amodal.sum()), int(visib.sum())
            gts.append(SynthObjectGT(
                name=info.name, bop_id=info.bop_id, T_cam_obj=T,
                visib_fract=float(n_vis / n_all) if n_all else 0.0,
                bbox_obj=self._projected_bbox(items[k][0], T),
                bbox_visib=_bbox(visib),
                px_count_all=n_all, px_count_visib=n_vis, px_count_valid=int((amodal & valid).sum()),
                mask_visib=visib,
            ))
        return SynthFrame(index=i, stamp_ns=self.stamp_ns(i), rgb=rgb, depth=depth, K=self.K.copy(),
                          objects=gts, mask=mask)

    def _projected_bbox(self, mesh: RenderMesh, T: np.ndarray) -> tuple[int, int, int, int]:
        v = mesh.vertices @ T[:3, :3].T + T[:3, 3]
        v = v[v[:, 2] > 1e-6]
        if len(v) == 0:
            return (-1, -1, -1, -1)
        uv = project_points(v, self.K)
        x0, y0 = np.floor(uv.min(axis=0)).astype(int)
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int)
        return (int(x0), int(y0), int(x1 - x0), int(y1 - y0))

    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[SynthFrame]:
        for i in range(self.n_frames):
            yield self.frame(i)

    def close(self) -> None:
        """Close the renderer if this scene created it."""
        if self._own_renderer and self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def with_config(self, **changes) -> SyntheticScene:
        """The same objects and seed with some config fields changed (a new scene; trajectories may change)."""
        return SyntheticScene(self.infos, self.n_frames, self.seed, replace(self.config, **changes), self.K,
                              self._renderer, self._meshes, self.start_ns)


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return (-1, -1, -1, -1)
    return (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))


def write_scene(out: str | Path, scene_id: int, scene: SyntheticScene, split: str = "test", rgb_ext: str = "png",
                write_masks: bool = True, bar=None) -> Path:
    """Render every frame of ``scene`` into BOP scene ``scene_id`` of the dataset ``out`` (rgb, depth, masks,
    scene_camera / scene_gt / scene_gt_info); ``bar`` a tqdm bar updated per frame. Returns the scene folder."""
    from rbpose.scene.bop import BopSceneWriter, gt_info_entry

    with BopSceneWriter(out, scene_id, split=split, rgb_ext=rgb_ext, write_masks=write_masks) as w:
        for f in scene:
            gt_infos = [gt_info_entry(o.px_count_all, o.px_count_valid, o.px_count_visib, o.bbox_obj,
                                      o.bbox_visib) for o in f.objects]
            w.add_frame(f.index, f.rgb, f.depth, f.K, [(o.bop_id, o.T_cam_obj) for o in f.objects],
                        gt_infos, [o.mask_visib for o in f.objects])
            if bar is not None:
                bar.update(1)
    return w.folder


def write_synthetic_dataset(
    out: str | Path,
    objects: Sequence[str | int | ObjectInfo],
    n_frames: int,
    n_scenes: int = 1,
    seed: int = 0,
    config: SynthConfig | None = None,
    split: str = "test",
    rgb_ext: str = "png",
    write_masks: bool = True,
    progress: bool = True,
    K: np.ndarray | None = None,
) -> Path:
    """Write ``n_scenes`` synthetic scenes of ``n_frames`` each as a BOP dataset under ``out``.

    Scene ``k`` uses seed ``seed * 1000 + k``; ``K`` the intrinsics (3, 3) of every scene (default
    :func:`default_K`). Returns the dataset folder. Depth is written with ``depth_scale`` 0.1 (0.1 mm per unit).
    """
    from tqdm import tqdm

    from rbpose.scene.bop import write_models

    out = Path(out)
    cfg = config or SynthConfig()
    infos = [o if isinstance(o, ObjectInfo) else get_object(o) for o in objects]
    write_models(out, infos)
    renderer = Renderer(cfg.width, cfg.height, msaa=cfg.msaa)
    meshes: dict[str, RenderMesh] = {}
    bar = tqdm(total=n_frames * n_scenes, desc="synth", unit="frame", disable=not progress, file=sys.stderr)
    try:
        for k in range(n_scenes):
            scene = SyntheticScene(infos, n_frames, seed=seed * 1000 + k, config=cfg, K=K, renderer=renderer,
                                   meshes=meshes)
            write_scene(out, k, scene, split=split, rgb_ext=rgb_ext, write_masks=write_masks, bar=bar)
    finally:
        bar.close()
        renderer.close()
    return out
