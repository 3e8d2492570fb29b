"""The camera model of rbpose: :class:`Intrinsics`, the one place a camera matrix ``K`` is validated.

Every ``K`` that enters rbpose — decoded from the wire (:mod:`rbpose.proto.messages`), given to the client
library, the tracker, the renderer, the frame sources, the BOP reader or the metrics — goes through
:meth:`Intrinsics.from_K`, so they all accept and refuse the same matrices with the same messages.

The rule (OpenCV pinhole camera, pixels, pixel centres at integer coordinates)::

    K = [[fx, 0,  cx],
         [0,  fy, cy],
         [0,  0,  1 ]]

- shape (3, 3), every entry finite (no NaN / inf);
- ``fx > 0`` and ``fy > 0``;
- zero skew and last row ``0 0 1``: the five fixed entries ``K[0, 1]``, ``K[1, 0]``, ``K[2, 0]``, ``K[2, 1]``
  and ``K[2, 2] - 1`` each within ``1e-9`` of zero (nothing in rbpose — projection, crops, rendering — models
  skew, so a skewed camera would be silently wrong rather than merely less accurate).

A valid matrix is represented exactly by (fx, fy, cx, cy); :attr:`Intrinsics.K` rebuilds it with exact zeros
and one. ``width`` / ``height`` (pixels) are optional: a frame knows its image size, a bare ``K`` does not.

This module is part of the bottom layer (``rbpose.proto``): it imports nothing of the project.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

__all__ = ["Intrinsics", "check_K", "K_TOLERANCE"]

K_TOLERANCE = 1e-9  # absolute tolerance on the fixed entries (skew, last row) of K


def _positive_int(name: str, v: object) -> int | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or int(v) < 1:
        raise ValueError(f"{name} must be a positive integer number of pixels or None, got {v!r}")
    return int(v)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels: focal lengths ``fx``, ``fy`` (> 0), principal point ``cx``, ``cy``, and
    optionally the image size ``width`` × ``height`` (px). Validated on construction (see module docstring).

    ``np.asarray(intrinsics)`` is the (3, 3) float64 matrix, so an :class:`Intrinsics` can be passed wherever a
    ``K`` array is expected.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None

    def __post_init__(self) -> None:
        vals = {}
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise ValueError(f"K: {name} must be a real number, got {v!r}")
            vals[name] = float(v)
            object.__setattr__(self, name, vals[name])
        if not all(math.isfinite(v) for v in vals.values()):
            raise ValueError("K contains NaN or infinite values")
        if vals["fx"] <= 0 or vals["fy"] <= 0:
            raise ValueError(f"K must have positive focal lengths, got fx={vals['fx']}, fy={vals['fy']}")
        object.__setattr__(self, "width", _positive_int("width", self.width))
        object.__setattr__(self, "height", _positive_int("height", self.height))

    # ------------------------------------------------------------------------------------------------
    @classmethod
    def from_K(cls, K: object, width: int | None = None, height: int | None = None) -> Intrinsics:
        """The intrinsics of a (3, 3) camera matrix (any array-like, or an :class:`Intrinsics`).

        Raises ValueError naming the problem: wrong shape, NaN / inf, fx or fy <= 0, skew or a last row other
        than ``0 0 1``. ``width`` / ``height`` (px) are checked to be positive integers when given.
        """
        if isinstance(K, Intrinsics):
            if width is None and height is None:
                return K
            return cls(K.fx, K.fy, K.cx, K.cy, width, height)
        try:
            a = np.asarray(K, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"K must be a (3, 3) matrix of numbers ({exc})") from None
        if a.shape != (3, 3):
            raise ValueError(f"K must be a (3, 3) matrix, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError("K contains NaN or infinite values")
        if a[0, 0] <= 0 or a[1, 1] <= 0:
            raise ValueError(f"K must have positive focal lengths, got fx={a[0, 0]}, fy={a[1, 1]}")
        fixed = np.array([a[0, 1], a[1, 0], a[2, 0], a[2, 1], a[2, 2] - 1.0])
        if np.abs(fixed).max() > K_TOLERANCE:
            raise ValueError(
                "K is not a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (zero skew, last row 0 0 1), "
                f"got {a.tolist()}"
            )
        return cls(a[0, 0], a[1, 1], a[0, 2], a[1, 2], width, height)

    # ------------------------------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix (a new array each time)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_inv(self) -> np.ndarray:
        """(3, 3) float64 inverse of :attr:`K` (pixels → normalised rays)."""
        return np.array(
            [[1.0 / self.fx, 0.0, -self.cx / self.fx], [0.0, 1.0 / self.fy, -self.cy / self.fy], [0.0, 0.0, 1.0]]
        )

    @property
    def f_mean(self) -> float:
        """``(fx + fy) / 2`` px: the one focal length of image-space lengths that are not along an axis (the RoI
        side, :mod:`rbpose.common.roi`)."""
        return 0.5 * (self.fx + self.fy)

    @property
    def size(self) -> tuple[int, int] | None:
        """``(width, height)`` px, or None when unknown."""
        if self.width is None or self.height is None:
            return None
        return (self.width, self.height)

    def with_size(self, width: int | None, height: int | None) -> Intrinsics:
        """The same camera with the image size ``width`` × ``height`` px."""
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, width, height)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        K = self.K
        return K if dtype is None else K.astype(dtype)


def check_K(K: object) -> np.ndarray:
    """``K`` validated by :meth:`Intrinsics.from_K`, as a fresh (3, 3) float64 array (exact zeros and one)."""
    return Intrinsics.from_K(K).K
