"""The GPU worker's frame store: the last few frames of every camera, by frame id, already on the device.

A filter asks for a frame by id; keeping a short history means a request for a slightly older frame still
succeeds while memory stays bounded (``keep`` frames per camera).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class StoredFrame:
    """One frame ready for cropping. ``image`` is (H, W, 3) uint8 RGB: numpy, or a tensor on the device."""

    camera: str
    frame_id: int
    stamp_ns: int
    K: np.ndarray
    image: Any
    arrival_s: float
    depth: np.ndarray | None = None  # (H, W) float32 m, 0 = no reading; None: the camera sends no depth


class FrameStore:
    """Last ``keep`` frames per camera. ``put`` ignores duplicates and frames older than the newest kept."""

    def __init__(self, keep: int = 8) -> None:
        if keep < 1:
            raise ValueError("keep must be >= 1")
        self.keep = keep
        self._frames: dict[str, OrderedDict[int, StoredFrame]] = {}
        self.duplicates = 0
        self.out_of_order = 0

    def put(self, frame: StoredFrame) -> bool:
        """Store ``frame``; False (and counted) for a duplicate or a frame older than the newest kept."""
        frames = self._frames.setdefault(frame.camera, OrderedDict())
        if frame.frame_id in frames:
            self.duplicates += 1
            return False
        if frames and frame.frame_id < next(reversed(frames)):
            self.out_of_order += 1
            return False
        frames[frame.frame_id] = frame
        while len(frames) > self.keep:
            frames.popitem(last=False)
        return True

    def get(self, camera: str, frame_id: int) -> StoredFrame | None:
        frames = self._frames.get(camera)
        return None if frames is None else frames.get(frame_id)

    def newest_id(self, camera: str) -> int | None:
        frames = self._frames.get(camera)
        return next(reversed(frames)) if frames else None

    def oldest_id(self, camera: str) -> int | None:
        frames = self._frames.get(camera)
        return next(iter(frames)) if frames else None

    @property
    def cameras(self) -> list[str]:
        return sorted(self._frames)
