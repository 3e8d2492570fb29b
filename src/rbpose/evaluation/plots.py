"""Evaluation plots (matplotlib, Agg backend): trajectories, errors over time, accuracy–threshold curves.

Every function takes plain arrays, writes one PNG and returns its path. Missing estimates are rows of NaN
(they appear as gaps). Units: metres, degrees, seconds (or frame indices, as the caller labels them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: never open a window (must precede pyplot)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rbpose.common.geometry import rotation_angle_deg  # noqa: E402
from rbpose.evaluation.metrics import YCB_AUC_MAX_THRESHOLD_M, accuracy_curve, auc_ycb  # noqa: E402

__all__ = [
    "PlotInputError",
    "plot_trajectory",
    "plot_errors",
    "plot_accuracy_curves",
    "DEFAULT_STATUS_COLOURS",
]

DEFAULT_STATUS_COLOURS: dict[str, str] = {"lost": "tab:red", "stale": "tab:orange"}
"""Tracker statuses shaded in :func:`plot_errors`, with their colours."""

_AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")


class PlotInputError(ValueError):
    """A plot got arrays of mismatched or wrong shapes."""


def _series(x: np.ndarray | Sequence[float], name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or (n is not None and len(a) != n):
        want = "(N,)" if n is None else f"({n},)"
        raise PlotInputError(f"{name} must have shape {want}, got {a.shape}")
    return a


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _status_segments(status: Sequence[str]) -> list[tuple[int, int, str]]:
    """Runs ``(start, stop_exclusive, status)`` of equal consecutive statuses."""
    runs: list[tuple[int, int, str]] = []
    start = 0
    for i in range(1, len(status) + 1):
        if i == len(status) or status[i] != status[start]:
            runs.append((start, i, status[start]))
            start = i
    return runs


def plot_trajectory(
    path: str | Path,
    times: np.ndarray | Sequence[float],
    t_est: np.ndarray,
    t_gt: np.ndarray,
    R_est: np.ndarray | None = None,
    R_gt: np.ndarray | None = None,
    title: str = "",
    time_label: str = "time (s)",
) -> Path:
    """Per-axis translation (one panel each for x, y, z; estimate solid, ground truth dashed) over time and,
    when ``R_est`` and ``R_gt`` are given, the rotation angle between estimate and ground truth (deg).

    ``times`` (N,), ``t_est`` / ``t_gt`` (N, 3) metres, ``R_est`` / ``R_gt`` (N, 3, 3). NaN rows of an
    estimate are frames without an estimate. Returns the PNG path.
    """
    times = _series(times, "times")
    n = len(times)
    t_est = np.asarray(t_est, dtype=np.float64)
    t_gt = np.asarray(t_gt, dtype=np.float64)
    for name, a in (("t_est", t_est), ("t_gt", t_gt)):
        if a.shape != (n, 3):
            raise PlotInputError(f"{name} must have shape ({n}, 3), got {a.shape}")
    with_rotation = R_est is not None and R_gt is not None
    rows = 4 if with_rotation else 3  # one panel per axis: z (~1 m) would flatten x and y (~cm) otherwise
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.0 * rows + 0.6), sharex=True, squeeze=False)
    for k, axis_name in enumerate("xyz"):
        ax = axes[k, 0]
        c = _AXIS_COLOURS[k]
        ax.plot(times, t_est[:, k], color=c, label="estimate")
        ax.plot(times, t_gt[:, k], color="black", linestyle="--", alpha=0.7, label="ground truth")
        ax.set_ylabel(f"t_{axis_name} (m)")
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(ncol=2, fontsize=8, loc="best")
    if with_rotation:
        Re = np.asarray(R_est, dtype=np.float64)
        Rg = np.asarray(R_gt, dtype=np.float64)
        for name, a in (("R_est", Re), ("R_gt", Rg)):
            if a.shape != (n, 3, 3):
                raise PlotInputError(f"{name} must have shape ({n}, 3, 3), got {a.shape}")
        with np.errstate(invalid="ignore"):
            angle = rotation_angle_deg(Re, Rg)
        angle[~np.all(np.isfinite(Re), axis=(1, 2))] = np.nan
        ax2 = axes[3, 0]
        ax2.plot(times, angle, color="tab:purple")
        ax2.set_ylabel("rotation error (deg)")
        finite = angle[np.isfinite(angle)]
        ax2.set_ylim(0.0, max(1.0, 1.1 * float(finite.max())) if len(finite) else 1.0)
        ax2.ticklabel_format(axis="y", useOffset=False)
        ax2.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(time_label)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_errors(
    path: str | Path,
    frames: np.ndarray | Sequence[float],
    translation_error_m: np.ndarray | Sequence[float],
    rotation_error_deg: np.ndarray | Sequence[float],
    status: Sequence[str] | None = None,
    status_colours: Mapping[str, str] | None = None,
    title: str = "",
    frame_label: str = "frame",
) -> Path:
    """Translation error (m) and rotation error (deg) against frame, with the frames whose tracker
    ``status`` is one of ``status_colours`` (default: "lost" red, "stale" orange) shaded.

    ``frames``, ``translation_error_m``, ``rotation_error_deg`` (N,); ``status`` N strings. Infinite or NaN
    errors (no estimate) appear as gaps. Returns the PNG path.
    """
    frames = _series(frames, "frames")
    n = len(frames)
    te = _series(translation_error_m, "translation_error_m", n)
    re = _series(rotation_error_deg, "rotation_error_deg", n)
    te = np.where(np.isfinite(te), te, np.nan)
    re = np.where(np.isfinite(re), re, np.nan)
    colours = dict(DEFAULT_STATUS_COLOURS if status_colours is None else status_colours)
    if status is not None and len(status) != n:
        raise PlotInputError(f"status must have {n} entries, got {len(status)}")
    fig, (ax_t, ax_r) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    ax_t.plot(frames, te, color="tab:blue")
    ax_t.set_ylabel("translation error (m)")
    ax_r.plot(frames, re, color="tab:purple")
    ax_r.set_ylabel("rotation error (deg)")
    for ax in (ax_t, ax_r):
        ax.ticklabel_format(axis="y", useOffset=False)
    ax_r.set_xlabel(frame_label)
    shaded: set[str] = set()
    if status is not None and n > 0:
        # Shade half a frame either side so that single-frame runs are visible.
        half = 0.5 * (np.median(np.diff(frames)) if n > 1 else 1.0)
        for start, stop, s in _status_segments(list(status)):
            if s not in colours:
                continue
            for ax in (ax_t, ax_r):
                ax.axvspan(frames[start] - half, frames[stop - 1] + half, color=colours[s], alpha=0.25,
                           label=s if (s not in shaded and ax is ax_t) else None, linewidth=0)
            shaded.add(s)
    for ax in (ax_t, ax_r):
        ax.grid(alpha=0.3)
    if shaded:
        ax_t.legend(fontsize=8, loc="upper right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_accuracy_curves(
    path: str | Path,
    errors: Mapping[str, np.ndarray | Sequence[float]],
    max_threshold: float = YCB_AUC_MAX_THRESHOLD_M,
    title: str = "",
    samples: int = 201,
) -> Path:
    """Accuracy (% of frames with error <= threshold) against threshold 0…``max_threshold`` (m), one curve
    per entry of ``errors`` (label -> (N,) errors in metres, e.g. {"ADD": …, "ADD-S": …}); the legend gives
    each curve's YCB-Video AUC (:func:`rbpose.evaluation.metrics.auc_ycb`). Returns the PNG path.
    """
    if not errors:
        raise PlotInputError("errors must hold at least one curve")
    thresholds = np.linspace(0.0, max_threshold, samples)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for label, e in errors.items():
        e = _series(e, f"errors[{label!r}]")
        acc = 100.0 * accuracy_curve(e, thresholds)
        ax.step(thresholds * 100.0, acc, where="post", label=f"{label} (AUC {auc_ycb(e, max_threshold):.1f})")
    ax.set_xlabel("threshold (cm)")
    ax.set_ylabel("accuracy (%)")
    ax.set_xlim(0, max_threshold * 100.0)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)
