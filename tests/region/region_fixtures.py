"""Shared constants of the region tests."""

import numpy as np

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
"""The intrinsics (3, 3) of the rendered test frame (640 x 480)."""
