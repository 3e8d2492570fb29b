"""Confidence benchmark: which ``ok_threshold`` keeps `ok` from meaning "grossly wrong", from a hard-scene run.

Reads the per-frame errors of a ``rbpose bench accuracy --out DIR`` run (``DIR/<family>/scene_*/
frame_errors.csv``: ADD(-S), diameter, status, confidence of every frame of every track) and re-reports each
frame's status under each candidate ``ok_threshold`` τ: a frame is `ok` at τ when it was `ok` and its
confidence is ≥ τ. This is exact, not a model: ``ok_threshold`` changes the reported status only, never the
track's life (``filter_worker/lifecycle.py``), so the run's poses are the same at every τ.

Several runs (``--run`` repeated) are pooled. The scenes are split by seed into a calibration set
(``--calibrate-scenes``, default 0,1) and a check set (the others). The chosen τ is the lowest of the grid
whose rate of frames `ok` while more than ``--gross`` diameters off is at most ``--target`` on the
calibration set; its figures on the check set say whether it holds on scenes it was not chosen on.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_arguments", "run", "load_frames", "figures", "choose_threshold"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, action="append",
                        help="the --out folder of a `rbpose bench accuracy` run (repeatable: the runs are pooled)")
    parser.add_argument("--calibrate-scenes", default="0,1", help="scene ids (seeds) to choose on (default 0,1)")
    parser.add_argument("--gross", type=float, default=0.5, help="grossly wrong: ADD(-S) above this many diameters")
    parser.add_argument("--wrong", type=float, default=0.1, help="wrong: ADD(-S) above this many diameters")
    parser.add_argument("--target", type=float, default=0.01,
                        help="highest rate of frames ok while grossly wrong allowed (default 0.01)")
    parser.add_argument("--grid", default="0.80:0.99:0.005", help="candidate thresholds lo:hi:step")


def load_frames(run_dir: Path) -> dict[str, np.ndarray]:
    """Every frame of every track of a bench-accuracy run: ``scene`` (int), ``error_d`` (ADD(-S) / diameter),
    ``ok`` (bool: reported ok), ``confidence``. Raises FileNotFoundError when the folder has no frame errors."""
    cols: dict[str, list] = {"scene": [], "error_d": [], "ok": [], "confidence": [], "object": []}
    files = sorted(run_dir.glob("*/scene_*/frame_errors.csv"))
    if not files:
        raise FileNotFoundError(f"no */scene_*/frame_errors.csv under {run_dir} (a `rbpose bench accuracy --out`)")
    for f in files:
        scene = int(f.parent.name.split("_")[1])
        with f.open() as fh:
            for r in csv.DictReader(fh):
                err = float(r["adds_m"] if r["symmetric"] == "1" else r["add_m"])
                cols["scene"].append(scene)
                cols["error_d"].append(err / float(r["diameter_m"]))
                cols["ok"].append(r["status"] == "ok")
                cols["confidence"].append(float(r["confidence"]))
                cols["object"].append(r["object_name"])
    return {k: np.asarray(v) for k, v in cols.items()}


def figures(frames: dict[str, np.ndarray], tau: float, wrong: float, gross: float) -> dict[str, Any]:
    """Rates over all frames of ``frames`` with `ok` re-reported at threshold ``tau``."""
    ok = frames["ok"] & (frames["confidence"] >= tau)
    err = frames["error_d"]
    n = max(len(err), 1)
    right, not_gross = err <= wrong, err <= gross
    return {"tau": round(float(tau), 4), "frames": int(len(err)), "ok": round(ok.sum() / n, 4),
            "ok_while_wrong": round((ok & ~right).sum() / n, 4),
            "ok_while_grossly_wrong": round((ok & ~not_gross).sum() / n, 4),
            "ok_of_right_frames": round((ok & right).sum() / max(right.sum(), 1), 4),
            "ok_of_not_gross_frames": round((ok & not_gross).sum() / max(not_gross.sum(), 1), 4)}


def choose_threshold(frames: dict[str, np.ndarray], grid: np.ndarray, target: float, wrong: float,
                     gross: float) -> float | None:
    """The lowest τ of ``grid`` with at most ``target`` of the frames `ok` while grossly wrong (None: none)."""
    for tau in grid:
        if figures(frames, tau, wrong, gross)["ok_while_grossly_wrong"] <= target:
            return float(tau)
    return None


def _subset(frames: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[mask] for k, v in frames.items()}


def run(args: argparse.Namespace) -> int:
    lo, hi, step = (float(x) for x in args.grid.split(":"))
    grid = np.round(np.arange(lo, hi + step / 2, step), 4)
    loaded = [load_frames(Path(r)) for r in args.run]
    frames = {k: np.concatenate([f[k] for f in loaded]) for k in loaded[0]}
    cal_ids = {int(s) for s in args.calibrate_scenes.split(",") if s.strip()}
    in_cal = np.isin(frames["scene"], sorted(cal_ids))
    if not in_cal.any() or in_cal.all():
        raise SystemExit(f"--calibrate-scenes {sorted(cal_ids)} must leave scenes on both sides; the run has "
                         f"{sorted(set(frames['scene'].tolist()))}")
    cal, check = _subset(frames, in_cal), _subset(frames, ~in_cal)
    tau = choose_threshold(cal, grid, args.target, args.wrong, args.gross)
    per_object = {}
    if tau is not None:
        for name in sorted(set(check["object"].tolist())):
            sub = _subset(check, check["object"] == name)
            per_object[name] = {"before": figures(sub, -1.0, args.wrong, args.gross),
                                "after": figures(sub, tau, args.wrong, args.gross)}
    report = {
        "bench": "confidence", "runs": [str(r) for r in args.run], "calibrate_scenes": sorted(cal_ids),
        "check_scenes": sorted(set(check["scene"].tolist())), "wrong_d": args.wrong, "gross_d": args.gross,
        "target": args.target, "chosen_ok_threshold": tau,
        "as_run": {"calibrate": figures(cal, -1.0, args.wrong, args.gross),
                   "check": figures(check, -1.0, args.wrong, args.gross)},
        "chosen": None if tau is None else {"calibrate": figures(cal, tau, args.wrong, args.gross),
                                            "check": figures(check, tau, args.wrong, args.gross)},
        "check_per_object": per_object,
        "grid": [{"calibrate": figures(cal, t, args.wrong, args.gross), "check": figures(check, t, args.wrong,
                                                                                          args.gross)}
                 for t in grid],
    }
    print(json.dumps(report, indent=1))
    return 0
