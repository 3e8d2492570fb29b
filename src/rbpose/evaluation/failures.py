"""Does a tracker know when it is wrong? Per-frame figures of one track against its ground truth.

Pure functions over one track's frame sequence (in frame order): its published ``status`` per frame
(``ok``, ``initialising``, ``stale``, ``lost``; ``held`` / ``missing`` for frames without a pose of their own),
its ADD(-S) error (m; ADD-S for symmetric objects, ADD otherwise; ``inf`` without an estimate), the object's
diameter and the ground-truth visible fraction of the object (BOP ``visib_fract``). A frame is **wrong** when
its error exceeds ``0.1 x diameter`` (a frame without an estimate is wrong).

- :func:`confidently_wrong_rate` fraction of frames published ``ok`` while wrong (also with the coarser
  :data:`GROSS_FRACTION`: ``ok`` while more than half a diameter off, the silent failure);
- :func:`reacquisitions` after each full occlusion, the time from the first frame the object is half visible
  again to the first frame ``ok`` and right;
- :func:`slide_offs` each episode where the track is wrong for ``min_frames`` frames while the object is visible,
  and how many frames pass until the track says ``lost`` (or never);
- :func:`failure_summary` all three, JSON-ready.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "WRONG_FRACTION",
    "GROSS_FRACTION",
    "FULLY_HIDDEN_BELOW",
    "VISIBLE_AGAIN",
    "VISIBLE_FOR_SLIDE",
    "wrong_frames",
    "confidently_wrong_rate",
    "Reacquisition",
    "reacquisitions",
    "SlideOff",
    "slide_offs",
    "failure_summary",
    "pooled_rate",
]

WRONG_FRACTION = 0.1
"""A frame is wrong when its ADD(-S) error exceeds this fraction of the object's diameter."""

GROSS_FRACTION = 0.5
"""A frame is grossly wrong when its ADD(-S) error exceeds this fraction of the diameter (the estimate hardly
overlaps the object)."""

FULLY_HIDDEN_BELOW = 0.05
"""A full occlusion: visible fraction below this (a few leaking pixels of an occluder's edge do not end it)."""

VISIBLE_AGAIN = 0.5
"""After a full occlusion the object counts as back when at least this fraction of it is visible."""

VISIBLE_FOR_SLIDE = 0.25
"""A track that is wrong while at least this fraction of the object is visible has slid off (not just lost
sight of a hidden object)."""


def _arrays(status: Sequence[str], error_m: Sequence[float], *more: Sequence[float]) -> list[np.ndarray]:
    n = len(status)
    out = [np.asarray(status, dtype=object), np.asarray(error_m, dtype=np.float64)]
    out += [np.asarray(m, dtype=np.float64) for m in more]
    if any(len(a) != n for a in out):
        raise ValueError(f"sequences of different lengths: {[len(a) for a in out]}")
    return out


def wrong_frames(error_m: Sequence[float], diameter_m: float, fraction: float = WRONG_FRACTION) -> np.ndarray:
    """(N,) bool: error above ``fraction`` x ``diameter_m``; NaN and inf (no estimate) count as wrong."""
    if not diameter_m > 0:
        raise ValueError(f"diameter must be > 0, got {diameter_m}")
    e = np.asarray(error_m, dtype=np.float64)
    return ~(e <= fraction * diameter_m)


def confidently_wrong_rate(status: Sequence[str], error_m: Sequence[float], diameter_m: float,
                           fraction: float = WRONG_FRACTION) -> float | None:
    """Fraction (0-1) of all frames published with status ``ok`` while wrong (error above ``fraction`` x
    diameter); None for no frames."""
    st, err = _arrays(status, error_m)
    if len(st) == 0:
        return None
    return float(np.mean((st == "ok") & wrong_frames(err, diameter_m, fraction)))


@dataclass(frozen=True)
class Reacquisition:
    """One full occlusion: hidden from frame ``hidden_from``; half visible again at ``visible_from`` (None: never
    again in the sequence); back ``ok`` and right at ``reacquired_at`` (None: never), ``frames`` /
    ``seconds`` after ``visible_from``."""

    hidden_from: int
    visible_from: int | None
    reacquired_at: int | None
    frames: int | None
    seconds: float | None


def reacquisitions(status: Sequence[str], error_m: Sequence[float], visib_fract: Sequence[float], diameter_m: float,
                   fps: float, hidden_below: float = FULLY_HIDDEN_BELOW,
                   visible_again: float = VISIBLE_AGAIN) -> list[Reacquisition]:
    """Every full occlusion of the sequence and how long the track took to come back.

    An occlusion starts at a frame with ``visib_fract < hidden_below`` and ends at the first later frame with
    ``visib_fract >= visible_again`` (further hidden frames before that belong to the same occlusion; a hidden
    first frame is not an occlusion the track lived through and starts none). Re-acquired: the first frame from
    there on with status ``ok`` and not wrong (time 0 if the track is right at once)."""
    st, err, vis = _arrays(status, error_m, visib_fract)
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    good = (st == "ok") & ~wrong_frames(err, diameter_m)
    out: list[Reacquisition] = []
    n, i = len(st), 1
    while i < n:
        if vis[i] >= hidden_below:
            i += 1
            continue
        start = i
        back = next((k for k in range(start + 1, n) if vis[k] >= visible_again), None)
        if back is None:
            out.append(Reacquisition(start, None, None, None, None))
            break
        at = next((k for k in range(back, n) if good[k]), None)
        frames = None if at is None else at - back
        out.append(Reacquisition(start, back, at, frames, None if frames is None else round(frames / fps, 4)))
        i = back + 1
    return out


@dataclass(frozen=True)
class SlideOff:
    """One episode of a track wrong for at least ``min_frames`` frames in a row while the object is visible:
    from ``start`` (its first frame) to ``end`` (the first frame right again, or the sequence length);
    ``lost_at`` the first frame from ``start`` on with status ``lost`` before ``end`` (None: never),
    ``frames_to_lost`` = ``lost_at - start``."""

    start: int
    end: int
    lost_at: int | None
    frames_to_lost: int | None
    recovered: bool  # right again before the sequence ended


def slide_offs(status: Sequence[str], error_m: Sequence[float], visib_fract: Sequence[float], diameter_m: float,
               min_frames: int = 10, visible: float = VISIBLE_FOR_SLIDE) -> list[SlideOff]:
    """Every slide-off episode of the sequence (see :class:`SlideOff`).

    A spell of wrong frames (a maximal run) is an episode when it holds ``min_frames`` consecutive frames with
    ``visib_fract >= visible``; the episode starts at the first frame of the first such run (frames wrong while
    the object was hidden before it do not count: being wrong then is expected)."""
    st, err, vis = _arrays(status, error_m, visib_fract)
    if min_frames < 1:
        raise ValueError(f"min_frames must be >= 1, got {min_frames}")
    wrong = wrong_frames(err, diameter_m)
    out: list[SlideOff] = []
    n, i = len(st), 0
    while i < n:
        if not wrong[i]:
            i += 1
            continue
        end = i
        while end < n and wrong[end]:
            end += 1
        run, start = 0, None
        for k in range(i, end):
            run = run + 1 if vis[k] >= visible else 0
            if run >= min_frames:
                start = k - min_frames + 1
                break
        if start is not None:
            lost_at = next((k for k in range(start, end) if st[k] == "lost"), None)
            out.append(SlideOff(start, end, lost_at, None if lost_at is None else lost_at - start, end < n))
        i = end
    return out


def _rate(flags: list[bool]) -> float | None:
    return float(np.mean(flags)) if flags else None


def failure_summary(status: Sequence[str], error_m: Sequence[float], visib_fract: Sequence[float],
                    diameter_m: float, fps: float, lost_within: int = 30, min_slide_frames: int = 10) -> dict:
    """The three figures of one track, JSON-ready: ``confidently_wrong_rate`` (0-1; and
    ``confidently_grossly_wrong_rate`` at :data:`GROSS_FRACTION`), ``reacquisitions`` (list of
    :class:`Reacquisition` dicts) with ``reacquired_within_1s`` (fraction of the occlusions after which the
    object was visible again), ``slide_offs`` (list of :class:`SlideOff` dicts) with ``lost_within_frames``
    (``lost_within``) and ``lost_within_rate`` (fraction of the episodes declared lost within that many frames;
    None when there are none)."""
    st, err, vis = _arrays(status, error_m, visib_fract)
    reacq = [r for r in reacquisitions(st, err, vis, diameter_m, fps) if r.visible_from is not None]
    slides = slide_offs(st, err, vis, diameter_m, min_frames=min_slide_frames)
    within = [r.seconds is not None and r.seconds <= 1.0 + 1e-9 for r in reacq]
    return {
        "frames": len(st),
        "confidently_wrong_rate": confidently_wrong_rate(st, err, diameter_m),
        "confidently_grossly_wrong_rate": confidently_wrong_rate(st, err, diameter_m, GROSS_FRACTION),
        "wrong_rate": float(np.mean(wrong_frames(err, diameter_m))) if len(st) else None,
        "reacquisitions": [asdict(r) for r in reacq],
        "reacquired_within_1s": _rate(within),
        "slide_offs": [asdict(s) for s in slides],
        "lost_within_frames": int(lost_within),
        "lost_within_rate": _rate([s.frames_to_lost is not None and s.frames_to_lost <= lost_within
                                   for s in slides]),
    }


def pooled_rate(values: Sequence[float | None], weights: Sequence[int]) -> float | None:
    """Frame-weighted mean of per-track rates (None entries skipped); None when nothing is left."""
    pairs = [(v, w) for v, w in zip(values, weights, strict=True) if v is not None and w > 0]
    if not pairs:
        return None
    total = sum(w for _, w in pairs)
    return float(sum(v * w for v, w in pairs) / total) if total else None

