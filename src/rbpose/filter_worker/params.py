"""Filter parameters: one documented configuration with the reference defaults (docs/algorithm.md §6–11, §13).

:class:`FilterParams` is a frozen dataclass. Every field has the PoseRBPF reference default (NVlabs/PoseRBPF
configs for YCB-Video) or, where the reference has none, a value chosen for this implementation; the field
comments give units. Per-object or per-track overrides go through :meth:`FilterParams.from_dict` (e.g. a
``params`` dict of a track command) or :meth:`FilterParams.override`; both validate and raise
:class:`ParamsError` naming the offending field.

>>> p = FilterParams().override(n_particles=200, motion_model="constant_velocity")
>>> p.n_particles, p.ess_threshold
(200, 0.5)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["FilterParams", "ParamsError", "MOTION_MODELS"]

MOTION_MODELS = ("random_walk", "constant_velocity")


class ParamsError(ValueError):
    """A filter parameter is unknown, of the wrong type or out of range."""


@dataclass(frozen=True)
class FilterParams:
    """Configuration of one RBPF track. Units: px (pixels), m (metres), s (seconds), deg (degrees)."""

    # --- particles (docs/algorithm.md §6, §11.2)
    n_particles: int = 100  # N translation particles while tracking (at most: the compute budget may use fewer)
    # the compute budget's floor (docs/algorithm.md §16): below it a track skips frames instead of thinning further
    min_particles: int = 25
    n_init: int = 300  # candidates scored against the full codebook when initialising from a 2D box

    # --- measurement (§8)
    # σ of L = exp(-(S/S_max - 1)² / (2σ²)), in units of S/S_max. The reference 0.05 suits PoseRBPF's encoder;
    # our fast encoder's similarities are compressed near 1, and 0.02 measured best (rbpose demo --lockstep,
    # 300 frames, no occlusion: ADD/ADD-S AUC 58/70 at 0.05, 82/91 at 0.02, 81/91 at 0.01).
    likelihood_sigma: float = 0.02
    global_top_k: int = 8  # per-particle global top-k codebook entries requested with every scoring plan
    topk_floor: float = 1e-3  # minimum probability given to a particle's global top-k entries (new modes)
    # Tracking replies leave out the support similarities whose likelihood is below this fraction of the best
    # support entry's (they move no particle's marginal by more than that; docs/algorithm.md §8.1); 0: dense.
    reply_likelihood_floor: float = 1e-12
    # σ of the depth likelihood exp(-(D/D_max - 1)² / (2σ²)) of each particle's depth score D (frames with depth;
    # docs/algorithm.md §18.2), D_max the frame's best; None: depth is ignored. PoseRBPF's RGB-D value is 0.1;
    # chosen on the hard-scene benchmark with depth (rbpose bench accuracy --depth, scenes 0-2, pooled ADD AUC):
    # 53.9 at 0.025, 61.2 at 0.05, 57.9 at 0.1 (benchmarks/RESULTS.md, Session 10)
    depth_sigma: float | None = 0.05
    # a measured frame whose weighted depth score is below this is a bad frame, never `ok` (docs/algorithm.md
    # §18.2); None: the depth score plays no part in the status. From the benchmark with depth (scenes 0-2): right
    # frames (< 0.1 d) scored below 0.55 in 0.1 % of frames, grossly wrong ones (> 0.3 d) in 76 %; with it pooled ADD
    # AUC 61.2 -> 62.1 (the occluded kind 37 -> 59: slid-off tracks are lost and found again)
    depth_ok_min: float | None = 0.55
    # a measured frame whose weighted depth score is at or above this is never a bad one, whatever its similarity,
    # and confirms a find on probation; it is `ok` only when its similarity says so (docs/algorithm.md §18.5).
    # None: off. From the benchmark with depth (scenes 0-2, session 11): 90.8 % of right frames (< 0.1 d) score
    # >= 0.7, 0.0 % of grossly wrong ones (> 0.5 d), 56.8 % of those 0.1-0.5 d off; right frames below the
    # confidence threshold were 17 % of the photometric kind's (the light washes the colour out; the track was lost)
    depth_hold_min: float | None = 0.7
    # a global search's find whose depth agreement is below this is no find (docs/algorithm.md §18.5); None: off.
    # Lower than depth_ok_min: the coarse grid's centres and rotations are off even for a right find. From the finds
    # of the benchmark with depth (scenes 0-2, session 11, runs/s11-log2): wrong finds (> 60 px or > 8 cm off)
    # scored <= 0.475 (26), right ones 0.41-0.73 (47); at 0.48 41 right and no wrong finds are kept, at 0.55 14 right
    find_depth_min: float | None = 0.48

    # --- translation motion (§7), per reference frame interval
    # constant_velocity since session 9, chosen on the hard-scene benchmark in lockstep with scene-time stamps
    # (rbpose bench accuracy, 7 kinds x 3 seeds, pooled ADD-S AUC): random_walk 58.8, constant_velocity 63.2,
    # constant_velocity with 1.5x the noise 60.6 (benchmarks/RESULTS.md, Session 9)
    motion_model: str = "constant_velocity"  # "random_walk" | "constant_velocity"
    sigma_uv_px: float = 5.0  # image-centre noise (px) per reference interval
    sigma_z_m: float = 0.015  # depth noise (m) per reference interval
    velocity_damping: float = 0.5  # α of the damped constant-velocity model: uvz += α · Δuvz̄ per interval
    # constant_velocity: each axis's noise std grows with the track's speed, hypot(σ, speed_noise · |Δuvz̄|) per
    # interval (docs/algorithm.md §7); 0 = off
    speed_noise: float = 0.0
    frame_interval_s: float = 1.0 / 30.0  # reference frame interval dt_ref (s) the noise figures refer to
    min_depth_m: float = 0.05  # particle depths are clipped to [min_depth_m, max_depth_m]
    max_depth_m: float = 10.0

    # --- rotation motion (§7): diffusion over codebook neighbours
    rotation_diffusion_deg: float = 10.0  # σ of the neighbour kernel per reference interval (0 = none)
    max_diffusion_steps: int = 4  # long gaps are diffused in at most this many neighbour steps

    # --- sparse rotation support (§6)
    support_max_size: int = 1000  # rotations kept per track after each update and before each prediction's dilation
    support_min_mass: float = 1e-6  # rotations whose weight-summed probability falls below this are dropped

    # --- resampling and estimate (§9, §10)
    ess_threshold: float = 0.5  # resample when ESS < ess_threshold · N
    estimate_top_k: int = 300  # K most probable rotations averaged for the estimate (capped at |support|)
    mode_separation_deg: float = 30.0  # rotations farther than this from a mode seed start a new mode
    mode_min_mass: float = 0.1  # modes holding less than this fraction of the top-K mass are not reported
    max_modes: int = 8

    # --- confidence and loss (§10, §11.4)
    # Best similarity below this counts as a bad frame. Encoder-specific: the reference 0.6 never fires with our
    # fast encoder (tracked crops score 0.95-0.99, a fully occluded object 0.6-0.7; rbpose demo, 2026-12).
    confidence_threshold: float = 0.85
    # Best similarity a measured frame needs to be *reported* `ok` (else `stale`); None = confidence_threshold.
    # Status only: the track's life (bad frames, loss, search) follows confidence_threshold. Not set by default:
    # 0.955 (`rbpose bench confidence` over the hard-scene benchmark) cuts frames `ok` while > 0.5 d off from 9 %
    # to 0.1 % there, but a plain synthetic scene tracked right scores 0.89-0.90 and would never be `ok`: the
    # similarity's level depends on the scene (docs/algorithm.md §11.1).
    ok_threshold: float | None = None
    # The relative `ok` rule (lifecycle.TrackLevel, docs/algorithm.md §11.1): a measured frame is reported `ok` only
    # while it scores at least the track's own level − ok_margin; the level follows the frames that do with weight
    # ok_level_follow and the others with ok_level_decay. None = off. Status only, like ok_threshold. Chosen by
    # `rbpose bench confidence --target 0.015` over three lockstep hard-scene runs (seeds 0-1; checked on seed 2:
    # frames ok while > 0.5 d off 7.3 % -> 1.0 %, right frames ok 96 -> 83 %; an ok_threshold keeping as many
    # right frames ok, 0.925, leaves 3.3 %), AMD AVX2 fp32 machine, RESULTS.md session 6. The level is the
    # track's own, so a dim scene tracked right at 0.89 stays ok, and no constant depends on bf16 vs fp32.
    ok_margin: float | None = 0.025
    ok_level_follow: float = 0.05
    ok_level_decay: float = 0.0
    # --- region-based refinement (docs/algorithm.md §15.4): None = off. A number turns it on: the worker refines
    # each frame's pose on the image and the filter accepts it while its translation is within refine_gate_d
    # diameters and its rotation within refine_gate_deg of the filter's posterior and its contour was found along
    # refine_min_contour of its lines; an accepted pose is reported and re-centres refine_recentre of the particles.
    # Measured (lockstep hard-scene benchmark, AMD AVX2 machine, RESULTS.md session 7): the gate 0.25 with no
    # re-centring beat 0.1 (too tight for the filter's own imprecision: it rejected right refinements) and
    # re-centring 0.3 (plain · fast · occluded seed 0, ADD AUC 88 · 67 · 17 against 85 · 59 · 13 and 79 · 50 · 15);
    # over the whole benchmark pooled ADD / ADD-S AUC 44-47 / 55-58 without, 57 / 65 with it.
    refine_gate_d: float | None = 0.25
    refine_gate_deg: float = 30.0
    refine_min_contour: float = 0.5
    # An agreed refined pose whose contour was found along fewer than refine_ok_contour of its lines is published
    # `stale`, not `ok` (status only; None: off). Chosen on the RGB hard-scene benchmark (RESULTS.md session 12:
    # the refiner's contour fraction, `ok` frames < 0.1 d off: p10 0.86, median 0.98; > 0.5 d off, all frames:
    # median 0.48) as the largest value that keeps >= 95 % of the right `ok` frames: 0.8 kept 95.9 % and took
    # `ok` while > 0.1 d off from 4.5 to 2.9 % of the frames (0.85: 90.6 %, 2.5 %).
    refine_ok_contour: float | None = 0.8
    refine_recentre: float = 0.0
    # frames in a row a refined chain the filter agreed with is held against a disagreeing filter (0: none)
    refine_hold_frames: int = 0
    # with depth, a refined pose is moved along its ray to the filter's range (docs/algorithm.md §18.5): refined
    # `ok` poses of the benchmark were off along the ray by 5-7 mm (median; p90 11-19 mm), across it by < 1 mm
    refine_range_from_depth: bool = True
    # The published translation covariance of a refined pose (docs/algorithm.md §15.5): the contour's error in
    # pixels, across the ray (refined_lateral_px, each axis) and in the object's scale (refined_scale_px, at its
    # projected radius), moved into metres at the pose's range; the particle cloud's covariance (too wide by ~5x
    # in σ on refined frames) stays for the rest. None: the particle cloud's for every pose. Fitted on the
    # development RGB hard scenes (medians of the `ok` refined frames' errors, RESULTS.md session 13).
    refined_lateral_px: float | None = 0.63
    refined_scale_px: float | None = 0.79
    # ... and its rotation covariance, for objects without a continuous symmetry: refined_rotation_px / r_px rad
    # about each axis (r_px the projected radius; the posterior's spread, ~10x too wide in σ, stays for symmetric
    # objects and when None). Fitted the same way (the Maxwell median: the error's median over 1.538).
    refined_rotation_px: float | None = 1.16
    # A refined pose whose standard deviation along the line of sight (of that covariance; with depth, the
    # filter's) exceeds ok_max_range_sigma_d diameters is published `stale`, not `ok` (status only; None: off):
    # a small far object's range is not known from its colour image to the precision `ok` promises. Chosen on the
    # development RGB benchmark as the smallest of 0.08 / 0.09 / 0.10 keeping >= 95 % of the right `ok` frames
    # (93.1 / 96.5 / 97.2 %; RESULTS.md session 13).
    ok_max_range_sigma_d: float | None = 0.09
    # A pose whose rotation posterior holds more than ok_max_ambiguity of its mass farther than 30° from the
    # reported rotation (symmetric twins excepted; docs/algorithm.md §10.2) is published `stale`, not `ok` (status
    # only; None: off): another pose explains the image as well. Chosen on the development RGB benchmark as the
    # smallest of 0.1 / 0.15 / 0.2 keeping >= 99.9 % of the right `ok` frames (99.5 / 99.8 / 99.9 %; RESULTS.md
    # session 14); LM-O starts from a box are `ok` at 0.3-0.8.
    ok_max_ambiguity: float | None = 0.2
    lost_after_frames: int = 5  # consecutive bad frames before the track is "lost"
    # A track measured doubt_lost_frames frames in a row without one `ok` frame, for reasons that doubt the pose
    # (not confirmed by the thresholds or the track's level, contradicted by the refinement or awaiting its first
    # agreement, ambiguous; the range rule of ok_max_range_sigma_d excepted: it doubts the precision, not the
    # pose), is given up as lost and searched for again (docs/algorithm.md §11.8); None: never. Without it such a
    # track stays `stale` for good. Chosen on the development hard scenes (lockstep) among 30 / 60 / 100: pooled
    # ADD / ADD-S AUC 58.85 / 66.03, 58.17 / 65.30, 60.89 / 68.30 against 59.62 / 66.84 without (RESULTS.md
    # session 20): a shorter wait gives up tracks that were converging back (hidden jump, orbit, occluder kinds).
    doubt_lost_frames: int | None = 100
    # A search find not published `ok` once in find_ok_frames doubted frames (counted as for doubt_lost_frames) is
    # given up sooner: lost, searched again, nothing hidden (§11.8); None: the doubt rule alone. Over the
    # development hard scenes a right find was `ok` within 12 frames (median 3) while 12 of 38 wrong ones lived
    # 10-173 frames never `ok`; 30 (2.5x) then gave development 59.74 / 68.09 -> 62.29 / 70.93, held-out 51.14 /
    # 59.20 -> 51.51 / 59.31; hiding the find's region as a rejected probation does: 60.28 / 68.48 and 53.05 /
    # 60.93 (it hid a right find converging slowly; RESULTS.md session 21).
    find_ok_frames: int | None = 30
    lost_noise_factor: float = 3.0  # translation noise multiplier while lost

    # --- initialisation from a 2D box (§11.2)
    box_uv_spread_px: float = 20.0  # candidate centres: box centre ± U(box_uv_spread_px)
    box_depth_spread: float = 0.25  # candidate depths: z0 · U(1 - spread, 1 + spread)
    # None: z0 from the object's diameter (rbpose.common.roi.box_depth: the candidates end at the farthest depth at
    # which the object can fill the box); a number: codebook crop side / detector box side at the same depth (the
    # old rule; 1.0 put the candidates 1.2-1.3x too deep, the crop being 1.1-1.2x the object's projected size)
    box_to_crop_ratio: float | None = None

    # --- detector-free global search (§11.3)
    search_depths_m: tuple[float, ...] = field(default=(0.5, 0.75, 1.1, 1.6))
    search_stride: float = 0.25  # grid step as a fraction of the crop side at each depth
    search_max_rois: int = 512  # the stride grows until the grid fits (2048 took 0.6-0.9 s on 2 CPU cores)
    # after a global search finds the object, n_init candidates around it within ± this fraction of the crop side
    # (and ± box_depth_spread in depth) are scored on the next frame (coarse to fine); 0 = no refinement
    search_refine_frac: float = 0.3
    # ... or, above 1: on a regular pattern (9 points × 3 depths; 9 with depth) around each of this many best
    # distinct grid cells (apart in the image or in depth), the rest of n_init around the find (search.py). 8:
    # `rbpose bench search` right finds 79 → 94 of 244 (4: 92, 11: 88); hard scenes development 60.89 / 68.30 →
    # 59.74 / 68.09, held-out 46.90 / 54.99 → 51.14 / 59.20 (session 21). 1 = the find alone
    search_refine_cells: int = 8
    # with depth: search candidates (one layer of cells) and a box start's / a find's candidates are moved onto the
    # observed surface by the scorer (docs/algorithm.md §18.5), their particles spread ± surface_depth_spread_m in z
    search_on_surface: bool = True
    surface_depth_spread_m: float = 0.03
    search_interval_frames: int = 5  # frames between global searches while lost (5 re-acquired sooner than 10)
    # best similarity a global search needs to (re)start the track; None = confidence_threshold. A coarse grid
    # peaks lower than a tracked crop (its centres and scales are off by up to half a step).
    # our encoder: crops of a fully occluded object score 0.6-0.7; 0.8 missed many true finds (grid peaks
    # 0.73-0.79 with the object in view) and let lookalikes in anyway; the probation below now catches those.
    search_threshold: float | None = 0.75
    # A global search also "finds" background that looks like the object (measured: 0.82-0.89 on far, small crops
    # while the object was hidden, then tracked at 0.89-0.94 a metre off). A find of a track that had been
    # tracked must score its old level, the running mean of its confident frames minus confirm_margin, within
    # confirm_frames tracked frames; otherwise the track is lost again and the spot is ignored by the next 10
    # searches (twice as many each time the same spot is rejected again). 0 frames = accept every find.
    confirm_frames: int = 5
    confirm_margin: float = 0.03

    # ------------------------------------------------------------------------------------------------
    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ParamsError` naming the first field that is out of range."""
        ints_pos = ("n_particles", "min_particles", "n_init", "estimate_top_k", "max_modes", "lost_after_frames",
                    "support_max_size", "max_diffusion_steps", "search_max_rois", "search_interval_frames",
                    "search_refine_cells")
        for name in ints_pos:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ParamsError(f"{name} must be a positive integer, got {v!r}")
        for name in ("confirm_frames", "refine_hold_frames"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ParamsError(f"{name} must be a non-negative integer, got {v!r}")
        if not isinstance(self.global_top_k, int) or isinstance(self.global_top_k, bool) or not (
            0 <= self.global_top_k <= 64
        ):
            raise ParamsError(f"global_top_k must be an integer in [0, 64], got {self.global_top_k!r}")
        floats_pos = ("likelihood_sigma", "frame_interval_s", "min_depth_m", "max_depth_m",
                      "lost_noise_factor", "search_stride", "mode_separation_deg", "surface_depth_spread_m")
        for name in floats_pos:
            v = getattr(self, name)
            if not _is_real(v) or v <= 0:
                raise ParamsError(f"{name} must be a positive number, got {v!r}")
        floats_nonneg = ("sigma_uv_px", "sigma_z_m", "rotation_diffusion_deg", "box_uv_spread_px", "search_refine_frac",
                         "confirm_margin", "speed_noise")
        for name in floats_nonneg:
            v = getattr(self, name)
            if not _is_real(v) or v < 0:
                raise ParamsError(f"{name} must be a non-negative number, got {v!r}")
        unit = (("velocity_damping", 0.0, 1.0), ("ess_threshold", 0.0, 1.0), ("topk_floor", 0.0, 0.5),
                ("support_min_mass", 0.0, 0.1), ("mode_min_mass", 0.0, 1.0), ("box_depth_spread", 0.0, 0.95),
                ("confidence_threshold", -1.0, 1.0), ("reply_likelihood_floor", 0.0, 0.5),
                ("ok_level_follow", 0.0, 1.0), ("ok_level_decay", 0.0, 1.0), ("refine_min_contour", 0.0, 1.0),
                ("refine_recentre", 0.0, 1.0), ("refine_gate_deg", 0.0, 180.0))
        for name, lo, hi in unit:
            v = getattr(self, name)
            if not _is_real(v) or not (lo <= v <= hi):
                raise ParamsError(f"{name} must be a number in [{lo}, {hi}], got {v!r}")
        for name in ("search_on_surface", "refine_range_from_depth"):
            if not isinstance(getattr(self, name), bool):
                raise ParamsError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.motion_model not in MOTION_MODELS:
            raise ParamsError(f"motion_model must be one of {MOTION_MODELS}, got {self.motion_model!r}")
        if self.min_depth_m >= self.max_depth_m:
            raise ParamsError(
                f"min_depth_m ({self.min_depth_m}) must be below max_depth_m ({self.max_depth_m})"
            )
        for name in ("doubt_lost_frames", "find_ok_frames"):
            doubt = getattr(self, name)
            if doubt is not None and (not isinstance(doubt, int) or isinstance(doubt, bool) or doubt < 1):
                raise ParamsError(f"{name} must be None or a positive integer, got {doubt!r}")
        ratio = self.box_to_crop_ratio
        if ratio is not None and (not _is_real(ratio) or ratio <= 0):
            raise ParamsError(f"box_to_crop_ratio must be None or a positive number, got {ratio!r}")
        ok = self.ok_threshold
        if ok is not None and (not _is_real(ok) or not (-1.0 <= ok <= 1.0)):
            raise ParamsError(f"ok_threshold must be None or a number in [-1, 1], got {ok!r}")
        om = self.ok_margin
        if om is not None and (not _is_real(om) or not (0.0 <= om <= 1.0)):
            raise ParamsError(f"ok_margin must be None or a number in [0, 1], got {om!r}")
        for name in ("depth_ok_min", "depth_hold_min", "find_depth_min", "refine_ok_contour", "ok_max_ambiguity"):
            dm = getattr(self, name)
            if dm is not None and not (_is_real(dm) and 0.0 <= dm <= 1.0):
                raise ParamsError(f"{name} must be None or a number in [0, 1], got {dm!r}")
        for name in ("refined_lateral_px", "refined_scale_px", "refined_rotation_px", "ok_max_range_sigma_d"):
            v = getattr(self, name)
            if v is not None and not (_is_real(v) and v > 0):
                raise ParamsError(f"{name} must be None or a positive number, got {v!r}")
        ds = self.depth_sigma
        if ds is not None and (not _is_real(ds) or ds <= 0):
            raise ParamsError(f"depth_sigma must be None or a positive number, got {ds!r}")
        rg = self.refine_gate_d
        if rg is not None and (not _is_real(rg) or rg <= 0):
            raise ParamsError(f"refine_gate_d must be None or a positive number, got {rg!r}")
        st = self.search_threshold
        if st is not None and (not _is_real(st) or not (-1.0 <= st <= 1.0)):
            raise ParamsError(f"search_threshold must be None or a number in [-1, 1], got {st!r}")
        depths = self.search_depths_m
        if not isinstance(depths, tuple) or not depths or not all(_is_real(d) and d > 0 for d in depths):
            raise ParamsError(f"search_depths_m must be a non-empty tuple of positive depths, got {depths}")

    # ------------------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, values: dict[str, Any] | None, base: FilterParams | None = None) -> FilterParams:
        """Parameters from a (JSON/YAML) dict of overrides on top of ``base`` (the defaults if None).

        Ints given as floats with an integral value are accepted, lists become tuples; unknown keys raise.
        """
        base = cls() if base is None else base
        if values is None:
            return base
        if not isinstance(values, dict):
            raise ParamsError(f"filter parameters must be a dict, got {type(values).__name__}")
        return base.override(**values)

    def override(self, **changes: Any) -> FilterParams:
        """A copy with ``changes`` applied (validated)."""
        fields = {f.name: f for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - set(fields))
        if unknown:
            raise ParamsError(f"unknown filter parameter(s) {unknown}; valid: {sorted(fields)}")
        coerced: dict[str, Any] = {}
        for name, v in changes.items():
            default = getattr(self, name)
            if isinstance(default, bool):
                coerced[name] = bool(v) if isinstance(v, bool) or (_is_real(v) and v in (0, 1)) else v
            elif default is None:
                coerced[name] = float(v) if _is_real(v) else v
            elif isinstance(default, int) and isinstance(v, float) and v.is_integer():
                coerced[name] = int(v)
            elif isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
                coerced[name] = float(v)
            elif isinstance(default, tuple) and isinstance(v, list):
                coerced[name] = tuple(float(x) if _is_real(x) else x for x in v)
            else:
                coerced[name] = v
        return dataclasses.replace(self, **coerced)

    def to_dict(self) -> dict[str, Any]:
        """All fields as a JSON-able dict (tuples as lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


def _is_real(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
