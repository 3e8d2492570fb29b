"""A stereo depth sensor's errors, applied to a rendered (or any clean) depth image.

Rendered depth is exact; a RealSense D4xx-class active-stereo camera is not. :class:`StereoDepthModel` turns a
clean depth image into what such a sensor reports (docs/algorithm.md §18.3):

- **noise growing with z²**: stereo measures disparity ``d = f · b / z`` (f the depth imager's focal, px; b the
  baseline, m) with a sub-pixel error σ_d, so ``σ_z = z² · σ_d / (f · b)`` — with the defaults (f 380 px, b 50
  mm, σ_d 0.08 px: a D435 at 848 × 480) 4.2 mm at 1 m, 17 mm at 2 m; the D435's datasheet bound is 2 % at 2 m;
- **quantisation**: depth leaves the camera as ``z16`` in units of ``depth_unit_m`` (1 mm);
- **holes at silhouette edges**: beside a depth step of more than ``edge_step_m`` the far surface is hidden
  from one of the two imagers (the stereo shadow) and reads 0 over ``edge_band_px`` pixels;
- **holes on dark surfaces**: where the colour is darker than ``dark_level`` (grey level) the pattern is not
  seen and a pixel reads 0 with probability ``dark_dropout``;
- a few random holes everywhere (``dropout``).

``rbpose camera --depth --depth-noise stereo`` applies it to every published depth image (seeded per frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["StereoDepthModel", "DEPTH_NOISE_MODELS"]

DEPTH_NOISE_MODELS = ("none", "stereo")


@dataclass(frozen=True)
class StereoDepthModel:
    """Errors of an active-stereo depth camera (module docstring). Lengths in metres, focal in px."""

    focal_px: float = 380.0
    baseline_m: float = 0.05
    disparity_sigma_px: float = 0.08
    depth_unit_m: float = 0.001
    edge_step_m: float = 0.03
    edge_band_px: int = 2
    dark_level: float = 25.0
    dark_dropout: float = 0.6
    dropout: float = 0.005

    def apply(self, depth: np.ndarray, rgb: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
        """The sensor's reading (H, W) float32 m (0 = no reading) of the clean ``depth`` (H, W) m (0 = none)
        with colour ``rgb`` (H, W, 3) uint8 (None: no dark-surface holes)."""
        import cv2

        z = np.asarray(depth, dtype=np.float32)
        if z.ndim != 2:
            raise ValueError(f"depth must be (H, W), got {z.shape}")
        have = z > 0
        sigma = z * z * np.float32(self.disparity_sigma_px / (self.focal_px * self.baseline_m))
        out = z + rng.standard_normal(z.shape, dtype=np.float32) * sigma
        out = np.round(out / self.depth_unit_m) * np.float32(self.depth_unit_m)
        holes = ~have | (out <= 0)
        if self.edge_band_px > 0:
            k = 2 * self.edge_band_px + 1
            near = cv2.erode(np.where(have, z, np.float32(1e3)), np.ones((k, k), np.uint8))  # nearest around
            holes |= have & (z - near > self.edge_step_m)  # the far side of a step
        if rgb is not None and self.dark_dropout > 0:
            grey = np.asarray(rgb, dtype=np.float32).mean(axis=2)
            holes |= (grey < self.dark_level) & (rng.random(z.shape) < self.dark_dropout)
        if self.dropout > 0:
            holes |= rng.random(z.shape) < self.dropout
        out[holes] = 0.0
        return out.astype(np.float32)
