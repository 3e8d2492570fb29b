"""Results files and summaries: per-frame error records, BOP results CSV, metrics.json-like summaries.

- :class:`FrameRecord` one estimate of one object in one frame with its errors (metres, degrees);
  :func:`write_frame_errors_csv` / :func:`read_frame_errors_csv` store a list of them.
- :class:`BopEstimate` one row of a BOP-challenge results file; :func:`write_bop_csv` / :func:`read_bop_csv`.
  BOP files use millimetres for ``t``; the dataclass holds metres and the conversion happens here only.
- :func:`summarise` per object and over all objects: YCB-Video AUCs, ADD(-S) < 0.1·d accuracies, error
  statistics. The values are plain floats/ints (``None`` for undefined), ready for ``json.dump``.

Only :func:`summarise` and the dataclasses are pure; the read/write functions do file I/O and nothing else.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rbpose.evaluation import metrics

__all__ = [
    "ResultsFormatError",
    "FrameRecord",
    "write_frame_errors_csv",
    "read_frame_errors_csv",
    "recorded_covariance",
    "BopEstimate",
    "write_bop_csv",
    "read_bop_csv",
    "summarise",
    "BOP_CSV_HEADER",
]

BOP_CSV_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


class ResultsFormatError(ValueError):
    """A results file or record is malformed (wrong header, wrong number of values, bad numbers)."""


@dataclass(frozen=True)
class FrameRecord:
    """Errors of one estimate of one object in one frame.

    ``add_m`` / ``adds_m`` / ``translation_error_m`` in metres, ``rotation_error_deg`` in degrees; a frame
    without an estimate has ``inf`` errors. ``diameter_m`` is the model diameter (for the 0.1·d accuracy),
    ``symmetric`` says whether ADD(-S) uses ADD-S for this object. ``status`` is the tracker status string
    (e.g. "tracking", "lost", "stale"); ``confidence`` the tracker confidence (NaN if unknown).
    """

    object_name: str
    frame: int
    add_m: float
    adds_m: float
    rotation_error_deg: float
    translation_error_m: float
    diameter_m: float
    symmetric: bool = False
    time_s: float = math.nan
    status: str = ""
    confidence: float = math.nan
    mssd_m: float = math.nan
    mspd_px: float = math.nan
    refined: bool = False  # the published pose was the refined one (docs/algorithm.md §15.4)
    # the translation error's squared Mahalanobis distance under the published covariance (metrics.translation_nees;
    # NaN without one)
    translation_nees: float = math.nan
    rotation_nees: float = math.nan  # the same for the rotation (metrics.rotation_nees); NaN for symmetric objects

    @classmethod
    def from_errors(
        cls,
        object_name: str,
        frame: int,
        errors: metrics.PoseErrors,
        diameter_m: float,
        symmetric: bool = False,
        time_s: float = math.nan,
        status: str = "",
        confidence: float = math.nan,
        refined: bool = False,
        translation_nees: float = math.nan,
        rotation_nees: float = math.nan,
    ) -> FrameRecord:
        """A record from :class:`rbpose.evaluation.metrics.PoseErrors`."""
        return cls(
            object_name=object_name,
            frame=int(frame),
            add_m=errors.add_m,
            adds_m=errors.adds_m,
            rotation_error_deg=errors.rotation_error_deg,
            translation_error_m=errors.translation_error_m,
            diameter_m=float(diameter_m),
            symmetric=bool(symmetric),
            time_s=float(time_s),
            status=status,
            confidence=float(confidence),
            mssd_m=math.nan if errors.mssd_m is None else errors.mssd_m,
            mspd_px=math.nan if errors.mspd_px is None else errors.mspd_px,
            refined=bool(refined),
            translation_nees=float(translation_nees),
            rotation_nees=float(rotation_nees),
        )

    @classmethod
    def missing(
        cls, object_name: str, frame: int, diameter_m: float, symmetric: bool = False, **kwargs: object
    ) -> FrameRecord:
        """A record for a frame where the tracker gave no estimate: every error is ``inf``."""
        inf = math.inf
        return cls(object_name, int(frame), inf, inf, inf, inf, float(diameter_m), bool(symmetric), **kwargs)


def recorded_covariance(pose: Mapping) -> np.ndarray | None:
    """The 6×6 covariance of a recorded pose (a ``poses.jsonl`` dict: ``cov``, 36 numbers row-major), or None."""
    cov = pose.get("cov")
    return np.asarray(cov, dtype=np.float64).reshape(6, 6) if cov is not None and len(cov) == 36 else None


_FRAME_FIELDS = [f.name for f in dataclasses.fields(FrameRecord)]
_LATER_FIELDS = {"refined", "translation_nees", "rotation_nees"}  # since sessions 7, 13; absent from older files


def write_frame_errors_csv(path: str | Path, records: Iterable[FrameRecord]) -> Path:
    """Write ``records`` to a CSV file with one column per :class:`FrameRecord` field. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(_FRAME_FIELDS)
        for r in records:
            row = []
            for name in _FRAME_FIELDS:
                v = getattr(r, name)
                row.append(int(v) if isinstance(v, bool) else (repr(v) if isinstance(v, float) else v))
            writer.writerow(row)
    return path


def read_frame_errors_csv(path: str | Path) -> list[FrameRecord]:
    """Read a file written by :func:`write_frame_errors_csv`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"frame errors CSV not found: {path}")
    types = {f.name: f.type for f in dataclasses.fields(FrameRecord)}
    out = []
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        # columns added later (``_LATER_FIELDS``) may be absent: files of older runs read with their defaults
        if reader.fieldnames is None or not set(_FRAME_FIELDS) - _LATER_FIELDS <= set(reader.fieldnames) \
                or not set(reader.fieldnames) <= set(_FRAME_FIELDS):
            raise ResultsFormatError(f"{path}: header {reader.fieldnames} is not {_FRAME_FIELDS}")
        for line, row in enumerate(reader, start=2):
            kwargs: dict[str, object] = {}
            try:
                for name, value in row.items():
                    t = types[name]
                    if t == "str":
                        kwargs[name] = value
                    elif t == "int":
                        kwargs[name] = int(value)
                    elif t == "bool":
                        kwargs[name] = bool(int(value))
                    else:
                        kwargs[name] = float(value)
            except ValueError as exc:
                raise ResultsFormatError(f"{path}:{line}: {exc}") from exc
            out.append(FrameRecord(**kwargs))  # type: ignore[arg-type]
    return out


@dataclass(frozen=True)
class BopEstimate:
    """One BOP results row: ``R`` (3, 3) row-major, ``t_m`` (3,) metres (written as mm), ``time_s`` seconds
    (BOP wants the same time for every estimate of an image; -1 if unknown); ``refined``: the tracker published
    the refined pose; ``cov``: the published covariance (6, 6) m², rad², None if unknown (neither is written to the
    BOP file)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t_m: np.ndarray
    time_s: float = -1.0
    refined: bool = False
    cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t_m, dtype=np.float64).reshape(-1)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ResultsFormatError(f"BopEstimate.R must be a finite (3, 3) matrix, got {R.shape}")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ResultsFormatError(f"BopEstimate.t_m must be finite with shape (3,), got {t.shape}")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t_m", t)


def write_bop_csv(path: str | Path, estimates: Iterable[BopEstimate]) -> Path:
    """Write a BOP-challenge results CSV: ``scene_id,im_id,obj_id,score,R,t,time`` with R as 9
    space-separated row-major values and t as 3 space-separated values in millimetres. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        fh.write(",".join(BOP_CSV_HEADER) + "\n")
        for e in estimates:
            R = " ".join(f"{v:.9g}" for v in e.R.reshape(-1))
            t = " ".join(f"{v:.9g}" for v in e.t_m * 1000.0)
            fh.write(f"{e.scene_id},{e.im_id},{e.obj_id},{e.score:.9g},{R},{t},{e.time_s:.6g}\n")
    return path


def read_bop_csv(path: str | Path) -> list[BopEstimate]:
    """Read a BOP-challenge results CSV (t converted from mm to metres)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"BOP results CSV not found: {path}")
    out = []
    with path.open() as fh:
        header = fh.readline().strip().split(",")
        if tuple(h.strip() for h in header) != BOP_CSV_HEADER:
            raise ResultsFormatError(f"{path}: header {header} is not {list(BOP_CSV_HEADER)}")
        for line_no, line in enumerate(fh, start=2):
            if not line.strip():
                continue
            cols = line.strip().split(",")
            if len(cols) != 7:
                raise ResultsFormatError(f"{path}:{line_no}: expected 7 columns, got {len(cols)}")
            try:
                R = np.array([float(v) for v in cols[4].split()])
                t = np.array([float(v) for v in cols[5].split()])
                if R.size != 9 or t.size != 3:
                    raise ValueError(f"R has {R.size} values (want 9), t has {t.size} (want 3)")
                out.append(
                    BopEstimate(
                        scene_id=int(cols[0]),
                        im_id=int(cols[1]),
                        obj_id=int(cols[2]),
                        score=float(cols[3]),
                        R=R.reshape(3, 3),
                        t_m=t / 1000.0,
                        time_s=float(cols[6]),
                    )
                )
            except ValueError as exc:
                raise ResultsFormatError(f"{path}:{line_no}: {exc}") from exc
    return out


def _stat(values: np.ndarray, fn: str) -> float | None:
    finite = values[np.isfinite(values)]
    if len(finite) == 0:
        return None
    return float(np.mean(finite) if fn == "mean" else np.median(finite))


def _none_if_nan(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def _group_summary(records: Sequence[FrameRecord], max_threshold: float) -> dict[str, float | int | None]:
    add = np.array([r.add_m for r in records], dtype=np.float64)
    adds = np.array([r.adds_m for r in records], dtype=np.float64)
    addx = np.where([r.symmetric for r in records], adds, add)
    d01 = 0.1 * np.array([r.diameter_m for r in records], dtype=np.float64)
    rot = np.array([r.rotation_error_deg for r in records], dtype=np.float64)
    trans = np.array([r.translation_error_m for r in records], dtype=np.float64)
    return {
        "frames": len(records),
        "frames_without_estimate": int(np.sum(~np.isfinite(add))),
        "add_auc": _none_if_nan(metrics.auc_ycb(add, max_threshold)),
        "adds_auc": _none_if_nan(metrics.auc_ycb(adds, max_threshold)),
        "add_or_adds_auc": _none_if_nan(metrics.auc_ycb(addx, max_threshold)),
        "add_01d": _none_if_nan(metrics.accuracy_below(add, d01)),
        "adds_01d": _none_if_nan(metrics.accuracy_below(adds, d01)),
        "add_or_adds_01d": _none_if_nan(metrics.accuracy_below(addx, d01)),
        "rotation_error_deg_mean": _stat(rot, "mean"),
        "rotation_error_deg_median": _stat(rot, "median"),
        "translation_error_m_mean": _stat(trans, "mean"),
        "translation_error_m_median": _stat(trans, "median"),
    }


def summarise(
    records: Iterable[FrameRecord], max_threshold: float = metrics.YCB_AUC_MAX_THRESHOLD_M
) -> dict[str, object]:
    """A metrics.json-like summary of per-frame ``records``.

    Returns ``{"objects": {name: S}, "all": S, "mean_over_objects": M, "auc_max_threshold_m": 0.1}`` where
    each ``S`` has ``frames``, ``frames_without_estimate``, ``add_auc``, ``adds_auc``, ``add_or_adds_auc``
    (YCB-Video AUC 0–100, :func:`rbpose.evaluation.metrics.auc_ycb`), ``add_01d``, ``adds_01d``,
    ``add_or_adds_01d`` (% of frames with error < 0.1·diameter), ``rotation_error_deg_mean/median`` and
    ``translation_error_m_mean/median`` (over frames with an estimate). ``"all"`` pools the frames of every
    object; ``M`` holds the unweighted mean over objects of each AUC and accuracy. ADD(-S) uses ADD-S for
    records marked ``symmetric``. Undefined values are ``None``.
    """
    records = list(records)
    by_object: dict[str, list[FrameRecord]] = {}
    for r in records:
        if not isinstance(r, FrameRecord):
            raise ResultsFormatError(f"summarise expects FrameRecord items, got {type(r).__name__}")
        by_object.setdefault(r.object_name, []).append(r)
    objects = {name: _group_summary(recs, max_threshold) for name, recs in sorted(by_object.items())}
    mean_keys = ("add_auc", "adds_auc", "add_or_adds_auc", "add_01d", "adds_01d", "add_or_adds_01d")
    mean_over: dict[str, float | None] = {}
    for key in mean_keys:
        vals = [s[key] for s in objects.values() if s[key] is not None]
        mean_over[key] = float(np.mean(vals)) if vals else None
    return {
        "objects": objects,
        "all": _group_summary(records, max_threshold),
        "mean_over_objects": mean_over,
        "auc_max_threshold_m": max_threshold,
    }
