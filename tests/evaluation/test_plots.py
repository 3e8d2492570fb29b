"""Plots write readable, non-empty PNGs; status shading shows up."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from rbpose.common.geometry import axis_angle_to_matrix
from rbpose.evaluation import plots


def _read(path: Path) -> np.ndarray:
    assert path.is_file() and path.stat().st_size > 1000
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    return img


def _reddish_pixels(img_bgr: np.ndarray) -> int:
    b, g, r = (img_bgr[..., k].astype(int) for k in range(3))
    return int(np.sum((r - g > 25) & (r - b > 25)))


def test_trajectory_plot(tmp_path: Path) -> None:
    n = 50
    times = np.arange(n) / 30.0
    t_gt = np.stack([0.1 * np.sin(times), 0.05 * np.cos(times), 0.8 + 0.1 * times], 1)
    t_est = t_gt + 0.005
    t_est[10:13] = np.nan  # frames without an estimate: gaps
    R_gt = axis_angle_to_matrix(np.stack([times, 0 * times, 0 * times], 1))
    R_est = axis_angle_to_matrix(np.stack([times + 0.05, 0 * times, 0 * times], 1))
    R_est[10:13] = np.nan
    with_rot = _read(plots.plot_trajectory(tmp_path / "traj.png", times, t_est, t_gt, R_est, R_gt, title="x"))
    without = _read(plots.plot_trajectory(tmp_path / "traj_t.png", times, t_est, t_gt))
    assert with_rot.shape[0] > without.shape[0]  # the rotation panel adds height
    with pytest.raises(plots.PlotInputError, match=r"t_est must have shape \(50, 3\)"):
        plots.plot_trajectory(tmp_path / "bad.png", times, t_est[:10], t_gt)


def test_error_plot_with_status_shading(tmp_path: Path) -> None:
    n = 100
    frames = np.arange(n)
    te = np.abs(np.sin(frames / 10.0)) * 0.02
    re = np.abs(np.cos(frames / 10.0)) * 10.0
    te[50] = np.inf  # no estimate
    status = ["tracking"] * n
    status[40:60] = ["lost"] * 20
    status[80:85] = ["stale"] * 5
    shaded = _read(plots.plot_errors(tmp_path / "err.png", frames, te, re, status=status))
    plain = _read(plots.plot_errors(tmp_path / "err_plain.png", frames, te, re))
    assert _reddish_pixels(shaded) > _reddish_pixels(plain) + 2000  # the lost segment is shaded red
    with pytest.raises(plots.PlotInputError, match="status must have 100 entries"):
        plots.plot_errors(tmp_path / "bad.png", frames, te, re, status=status[:5])


def test_accuracy_curves(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    add = rng.uniform(0, 0.15, 300)
    adds = add * 0.5
    img = _read(plots.plot_accuracy_curves(tmp_path / "acc.png", {"ADD": add, "ADD-S": adds}, title="t"))
    assert img.std() > 5  # not blank
    with pytest.raises(plots.PlotInputError, match="at least one"):
        plots.plot_accuracy_curves(tmp_path / "none.png", {})
