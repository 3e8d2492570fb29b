"""Confidence benchmark: which `ok` rule keeps `ok` from meaning "grossly wrong", from hard-scene runs.

Reads the per-frame errors of ``rbpose bench accuracy --out DIR`` runs (``DIR/<kind>/scene_*/
frame_errors.csv``: ADD(-S), diameter, status, confidence of every frame of every track) and re-reports each
frame's status under each candidate rule. Two families (docs/algorithm.md §11.1):

- an absolute ``ok_threshold`` τ: a frame is `ok` at τ when it was `ok` and its confidence is ≥ τ;
- the relative rule (``ok_margin`` m, ``ok_level_follow``, ``ok_level_decay``): a frame is `ok` when it was
  `ok` and :class:`rbpose.filter_worker.lifecycle.TrackLevel` — the very class the filter uses — judges it within
  m of its track's level, the frames of each track replayed in order.

This is exact, not a model, for runs made with neither rule set: both change the reported status only, never
the track's life (``filter_worker/lifecycle.py``), so the run's poses are the same under every candidate. The
relative rule is the default since session 6: make the runs for this benchmark with it off, ``rbpose bench
accuracy --param ok_margin=none`` (a run with it on has already demoted frames no candidate can bring back).

Several runs (``--run`` repeated) are pooled. The scenes are split by seed into a calibration set
(``--calibrate-scenes``, default 0,1) and a check set (the others). The chosen τ is the lowest of its grid, the
chosen margin the largest of its grid (for each follow / decay pair; the pair keeping most right frames `ok`
wins), whose rate of frames `ok` while more than ``--gross`` diameters off is at most ``--target`` on the
calibration set; their figures on the check set, pooled and per kind, say whether they hold on scenes they were
not chosen on. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from rbpose.filter_worker.lifecycle import TrackLevel

__all__ = ["add_arguments", "run", "load_frames", "pooled", "figures", "per_kind", "ok_at_threshold",
           "ok_at_margin", "choose_threshold", "choose_margin"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, action="append",
                        help="the --out folder of a `rbpose bench accuracy` run (repeatable: the runs are pooled)")
    parser.add_argument("--calibrate-scenes", default="0,1", help="scene ids (seeds) to choose on (default 0,1)")
    parser.add_argument("--gross", type=float, default=0.5, help="grossly wrong: ADD(-S) above this many diameters")
    parser.add_argument("--wrong", type=float, default=0.1, help="wrong: ADD(-S) above this many diameters")
    parser.add_argument("--target", type=float, default=0.01,
                        help="highest rate of frames ok while grossly wrong allowed (default 0.01)")
    parser.add_argument("--grid", default="0.80:0.99:0.005", help="candidate thresholds lo:hi:step")
    parser.add_argument("--margins", default="0.005:0.06:0.005", help="candidate ok_margin values lo:hi:step")
    parser.add_argument("--follow", default="0.02,0.05,0.1", help="candidate ok_level_follow values")
    parser.add_argument("--decay", default="0,0.002,0.005,0.01", help="candidate ok_level_decay values")


def load_frames(run_dir: Path) -> dict[str, np.ndarray]:
    """Every frame of every track of a bench-accuracy run, each track's frames in order: ``scene`` (int),
    ``kind`` (the scene family), ``track`` (int, one per scene file and object), ``frame``, ``error_d``
    (ADD(-S) / diameter), ``ok`` (bool: reported ok), ``confidence``, ``object``. Raises FileNotFoundError when
    the folder has no frame errors."""
    cols: dict[str, list] = {k: [] for k in ("scene", "kind", "track", "frame", "error_d", "ok", "confidence",
                                              "object")}
    files = sorted(run_dir.glob("*/scene_*/frame_errors.csv"))
    if not files:
        raise FileNotFoundError(f"no */scene_*/frame_errors.csv under {run_dir} (a `rbpose bench accuracy --out`)")
    tracks: dict[tuple[Path, str], int] = {}
    for f in files:
        scene = int(f.parent.name.split("_")[1])
        with f.open() as fh:
            rows = sorted(csv.DictReader(fh), key=lambda r: (r["object_name"], int(r["frame"])))
        for r in rows:
            err = float(r["adds_m"] if r["symmetric"] == "1" else r["add_m"])
            cols["scene"].append(scene)
            cols["kind"].append(f.parent.parent.name)
            cols["track"].append(tracks.setdefault((f, r["object_name"]), len(tracks)))
            cols["frame"].append(int(r["frame"]))
            cols["error_d"].append(err / float(r["diameter_m"]))
            cols["ok"].append(r["status"] == "ok")
            cols["confidence"].append(float(r["confidence"]))
            cols["object"].append(r["object_name"])
    return {k: np.asarray(v) for k, v in cols.items()}


def pooled(loaded: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Frames of several runs in one set (track ids kept apart)."""
    out: dict[str, list[np.ndarray]] = {k: [] for k in loaded[0]}
    offset = 0
    for f in loaded:
        for k, v in f.items():
            out[k].append(v + offset if k == "track" else v)
        offset += int(f["track"].max()) + 1 if len(f["track"]) else 0
    return {k: np.concatenate(v) for k, v in out.items()}


def ok_at_threshold(frames: dict[str, np.ndarray], tau: float) -> np.ndarray:
    """Frames reported `ok` under ``ok_threshold`` = ``tau`` (bool per frame)."""
    return frames["ok"] & (frames["confidence"] >= tau)


def ok_at_margin(frames: dict[str, np.ndarray], margin: float, follow: float, decay: float) -> np.ndarray:
    """Frames reported `ok` under the relative rule: each track's `ok` frames judged in order by its own
    :class:`TrackLevel` (bool per frame)."""
    out = np.zeros(len(frames["ok"]), dtype=bool)
    levels: dict[int, TrackLevel] = {}
    for i in np.flatnonzero(frames["ok"]):
        level = levels.setdefault(int(frames["track"][i]), TrackLevel(margin, follow, decay))
        out[i] = level.judge(float(frames["confidence"][i]))
    return out


def figures(frames: dict[str, np.ndarray], ok: np.ndarray, wrong: float, gross: float) -> dict[str, Any]:
    """Rates over all frames of ``frames`` reported `ok` where ``ok`` is set."""
    err = frames["error_d"]
    n = max(len(err), 1)
    right, not_gross = err <= wrong, err <= gross
    return {"frames": int(len(err)), "ok": round(ok.sum() / n, 4),
            "ok_while_wrong": round((ok & ~right).sum() / n, 4),
            "ok_while_grossly_wrong": round((ok & ~not_gross).sum() / n, 4),
            "ok_of_right_frames": round((ok & right).sum() / max(right.sum(), 1), 4),
            "ok_of_not_gross_frames": round((ok & not_gross).sum() / max(not_gross.sum(), 1), 4)}


def per_kind(frames: dict[str, np.ndarray], ok: np.ndarray, wrong: float, gross: float) -> dict[str, Any]:
    """:func:`figures` of each scene kind."""
    return {k: figures(_subset(frames, frames["kind"] == k), ok[frames["kind"] == k], wrong, gross)
            for k in sorted(set(frames["kind"].tolist()))}


def choose_threshold(frames: dict[str, np.ndarray], grid: np.ndarray, target: float, wrong: float,
                     gross: float) -> float | None:
    """The lowest τ of ``grid`` with at most ``target`` of the frames `ok` while grossly wrong (None: none)."""
    for tau in grid:
        if figures(frames, ok_at_threshold(frames, tau), wrong, gross)["ok_while_grossly_wrong"] <= target:
            return float(tau)
    return None


def choose_margin(frames: dict[str, np.ndarray], margins: np.ndarray, follows: list[float], decays: list[float],
                  target: float, wrong: float, gross: float) -> dict[str, float] | None:
    """For each (follow, decay) the largest margin with at most ``target`` of the frames `ok` while grossly
    wrong; of those, the rule keeping the most right frames `ok` (None: no candidate meets the target)."""
    best: tuple[float, dict[str, float]] | None = None
    for follow in follows:
        for decay in decays:
            for m in sorted(margins, reverse=True):
                fig = figures(frames, ok_at_margin(frames, m, follow, decay), wrong, gross)
                if fig["ok_while_grossly_wrong"] <= target:
                    if best is None or fig["ok_of_right_frames"] > best[0]:
                        best = (fig["ok_of_right_frames"], {"margin": float(m), "follow": follow, "decay": decay})
                    break
    return None if best is None else best[1]


def _subset(frames: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[mask] for k, v in frames.items()}


def _grid(spec: str) -> np.ndarray:
    lo, hi, step = (float(x) for x in spec.split(":"))
    return np.round(np.arange(lo, hi + step / 2, step), 4)


def run(args: argparse.Namespace) -> int:
    grid, margins = _grid(args.grid), _grid(args.margins)
    follows = [float(x) for x in args.follow.split(",") if x.strip()]
    decays = [float(x) for x in args.decay.split(",") if x.strip()]
    frames = pooled([load_frames(Path(r)) for r in args.run])
    cal_ids = {int(s) for s in args.calibrate_scenes.split(",") if s.strip()}
    in_cal = np.isin(frames["scene"], sorted(cal_ids))
    if not in_cal.any() or in_cal.all():
        raise SystemExit(f"--calibrate-scenes {sorted(cal_ids)} must leave scenes on both sides; the run has "
                         f"{sorted(set(frames['scene'].tolist()))}")
    cal, check = _subset(frames, in_cal), _subset(frames, ~in_cal)
    w, g = args.wrong, args.gross

    def both(rule) -> dict[str, Any]:  # figures of one rule on both sets, and per kind on the check set
        on_check = rule(check)
        return {"calibrate": figures(cal, rule(cal), w, g), "check": figures(check, on_check, w, g),
                "check_per_kind": per_kind(check, on_check, w, g)}

    tau = choose_threshold(cal, grid, args.target, w, g)
    margin = choose_margin(cal, margins, follows, decays, args.target, w, g)
    per_object = {}
    if tau is not None:
        for name in sorted(set(check["object"].tolist())):
            sub = _subset(check, check["object"] == name)
            per_object[name] = {"before": figures(sub, sub["ok"], w, g),
                                "after": figures(sub, ok_at_threshold(sub, tau), w, g)}
    report = {
        "bench": "confidence", "runs": [str(r) for r in args.run], "calibrate_scenes": sorted(cal_ids),
        "check_scenes": sorted(set(check["scene"].tolist())), "wrong_d": w, "gross_d": g,
        "target": args.target, "as_run": both(lambda f: f["ok"]),
        "chosen_ok_threshold": tau,
        "chosen": None if tau is None else both(lambda f: ok_at_threshold(f, tau)),
        "check_per_object": per_object,
        "chosen_margin_rule": margin,
        "margin_rule": None if margin is None else both(
            lambda f: ok_at_margin(f, margin["margin"], margin["follow"], margin["decay"])),
        "grid": [{"tau": float(t), "calibrate": figures(cal, ok_at_threshold(cal, t), w, g),
                  "check": figures(check, ok_at_threshold(check, t), w, g)} for t in grid],
    }
    print(json.dumps(report, indent=1))
    return 0
