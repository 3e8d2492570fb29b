"""``rbpose bench accuracy``: tracking accuracy on hard synthetic scenes the filter was never tuned on.

Each kind of scene (``rbpose.scene.hard_scenes``: plain view, fast motion with blur, an object passing in front
of the target three times and that occluder itself, a 1 s full occlusion during which the target jumps, harsh
light and sensor, three objects orbiting each other) is generated for ``--seeds`` seeds of ``--frames`` frames at
640x480, 30 Hz, YCB-V intrinsics, over real photo backgrounds (cached under ``assets/bench_accuracy``, keyed by
the definition and the generator's code), then played through the real services by ``rbpose eval`` (one run per
scene family, every seed a scene; ``--init first-pose``; ``--fps 0`` lockstep by default, ``--fps 30`` real
time) with the shipped models (or ``--models DIR``).

Reported per scene and per kind, and pooled over all kinds (``rbpose.evaluation.failures``): ADD and ADD-S AUC
(YCB-Video, 0-100), ADD(-S) < 0.1 d, the **confidently-wrong rate** (frames published ``ok`` while the ADD(-S)
error exceeds 0.1 x diameter; ADD-S for the symmetric soup can, ADD otherwise), the **time to re-acquire** after
each full occlusion (from the first frame the target is half visible again to the first frame ``ok`` and within
0.1 d; per run, and the fraction of occlusions re-acquired within 1 s) and, for every **slide-off** (wrong for
10 frames in a row while at least a quarter visible), how many frames pass until the track says ``lost``
(the fraction within ``--lost-within`` frames). One JSON object on stdout (and ``--json-out``); ``--results-md
FILE`` appends a Markdown section (command, machine, date, git revision, tables) to FILE.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from rbpose.common.machine import machine_info
from rbpose.scene.depth_sensor import DEPTH_NOISE_MODELS
from rbpose.services.camera import depth_arguments

__all__ = ["add_arguments", "run", "score_family", "summarise_rows", "markdown_section"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rbpose.scene.hard_scenes import KINDS

    parser.add_argument("--kinds", help="comma-separated kinds (default all: " + ",".join(k.name for k in KINDS) + ")")
    parser.add_argument("--seeds", type=int, default=3, help="seeds (scenes) per kind (default 3)")
    parser.add_argument("--first-seed", type=int, default=0, dest="first_seed",
                        help="the first scene (seed) of each kind: 0 (default) the development scenes 0-2; 3 the "
                             "held-out scenes 3-5, for checking a choice made on the others")
    parser.add_argument("--frames", type=int, default=240, help="frames per scene (default 240)")
    parser.add_argument("--fps", type=float, default=0.0, help="0: lockstep (default); 30: real time")
    parser.add_argument("--particles", type=int, default=100, help="particles per track (default 100)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="filter parameter for every track (repeatable; as rbpose eval --param)")
    parser.add_argument("--in-flight", type=int, choices=(1, 2), default=1, dest="in_flight",
                        help="tracking requests in flight per track (as rbpose eval --in-flight; real time only)")
    parser.add_argument("--budget", metavar="FRACTION|off",
                        help="the filter's compute budget (as rbpose eval --budget; default off in lockstep)")
    parser.add_argument("--depth", action="store_true",
                        help="frames carry the scenes' depth (as rbpose eval --depth): RGB-D tracking")
    parser.add_argument("--depth-noise", choices=DEPTH_NOISE_MODELS, default="none",
                        help="with --depth: add a stereo sensor's errors to the scenes' depth (rbpose camera "
                             "--depth-noise; default none: the scenes' depth, Gaussian σ 1–3 mm)")
    parser.add_argument("--lost-within", type=int, default=30, help="frames after a slide-off (default 30)")
    parser.add_argument("--models", help="folder of model folders to use instead of the shipped ones")
    parser.add_argument("--cache", help="scene cache (default <assets>/bench_accuracy)")
    parser.add_argument("--out", help="eval outputs (default runs/bench-accuracy-<timestamp>)")
    parser.add_argument("--json-out", help="also write the JSON report here")
    parser.add_argument("--results-md", help="append a Markdown section to this file")
    parser.add_argument("--quiet", action="store_true", help="no progress bars, no eval output")


def git_info() -> dict:
    """The checkout's revision and whether its working tree has changes (None outside a checkout)."""
    from rbpose.common.paths import checkout_root

    root = checkout_root()
    if root is None:
        return {"revision": None, "dirty": None}
    try:
        rev = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=10).stdout.strip()
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                 capture_output=True, text=True, timeout=30).stdout.splitlines()
    except (OSError, subprocess.SubprocessError):
        return {"revision": None, "dirty": None}
    return {"revision": rev or None, "dirty": bool(changed), "changed_files": len(changed)}


# ------------------------------------------------------------------------------------------------ scoring


def _round(x: float | None, nd: int = 2) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def score_family(dataset: Path, eval_out: Path, kinds: list, scene_ids: list[int], scene_fps: float,
                 lost_within: int) -> list[dict]:
    """One row per (kind, scene) of a family's eval run: the frame records of the kind's object (its
    ``frame_errors.csv``) against the dataset's visible fractions; ``scene_fps`` the scenes' frame rate (for
    re-acquisition times in seconds, in lockstep too)."""
    from rbpose.evaluation import metrics
    from rbpose.evaluation.failures import failure_summary
    from rbpose.evaluation.results import read_frame_errors_csv
    from rbpose.scene.bop import BopDataset
    from rbpose.scene.objects import get_object

    ds = BopDataset(dataset)
    rows = []
    for sid in scene_ids:
        scene = ds.scene(sid)
        info = json.loads((scene.folder / "scene_info.json").read_text())
        records = read_frame_errors_csv(eval_out / f"scene_{sid:06d}" / "frame_errors.csv")
        for kind in kinds:
            obj_id = get_object(kind.object).bop_id
            recs = sorted((r for r in records if r.object_name == kind.object), key=lambda r: r.frame)
            if not recs:
                raise RuntimeError(f"no frames of {kind.object} in {eval_out} scene {sid}")
            visib = []
            for r in recs:
                gts = [g for g in scene.ground_truth(r.frame) if g.obj_id == obj_id]
                visib.append(float(gts[0].visib_fract) if gts and gts[0].visib_fract is not None else 0.0)
            status = [r.status for r in recs]
            add = np.array([r.add_m for r in recs])
            adds = np.array([r.adds_m for r in recs])
            symmetric = bool(recs[0].symmetric)
            err = adds if symmetric else add
            d = recs[0].diameter_m
            fail = failure_summary(status, err, visib, d, fps=scene_fps, lost_within=lost_within)
            statuses: dict[str, int] = {}
            for s in status:
                statuses[s] = statuses.get(s, 0) + 1
            rows.append({
                "kind": kind.name, "scene": sid, "seed": info["seed"], "object": kind.object,
                "symmetric": symmetric, "diameter_m": d, "frames": len(recs),
                "add_auc": _round(metrics.auc_ycb(add)), "adds_auc": _round(metrics.auc_ycb(adds)),
                "add_or_adds_01d": _round(metrics.accuracy_below(err, 0.1 * d)),
                "min_visib_fract": _round(min(visib), 3), "statuses": statuses,
                "passes": info.get("passes"), "jump": info.get("jump"),
                **fail,
                "_err": err.tolist(), "_add": add.tolist(), "_adds": adds.tolist(),
                "_nees_ok": [r.translation_nees for r in recs if r.status == "ok"],
                "_rot_nees_ok": [r.rotation_nees for r in recs if r.status == "ok"],
            })
    return rows


def summarise_rows(rows: list[dict], lost_within: int) -> dict:
    """Pooled figures of rows (frames pooled for the AUCs and rates; occlusions and slide-offs pooled)."""
    from rbpose.evaluation import metrics

    if not rows:
        return {}
    add = np.concatenate([r["_add"] for r in rows])
    adds = np.concatenate([r["_adds"] for r in rows])
    err = np.concatenate([r["_err"] for r in rows])
    d01 = np.concatenate([np.full(r["frames"], 0.1 * r["diameter_m"]) for r in rows])
    frames = int(sum(r["frames"] for r in rows))
    conf_wrong = sum(r["confidently_wrong_rate"] * r["frames"] for r in rows) / frames
    gross = sum(r["confidently_grossly_wrong_rate"] * r["frames"] for r in rows) / frames
    reacq = [a for r in rows for a in r["reacquisitions"]]
    slides = [s for r in rows for s in r["slide_offs"]]
    lost = [s["frames_to_lost"] for s in slides]
    return {
        "runs": len(rows), "frames": frames,
        "add_auc": _round(metrics.auc_ycb(add)), "adds_auc": _round(metrics.auc_ycb(adds)),
        "add_or_adds_01d": _round(metrics.accuracy_below(err, d01)),
        "confidently_wrong_rate": _round(conf_wrong, 4),
        "confidently_grossly_wrong_rate": _round(gross, 4),
        "occlusions": len(reacq),
        "reacquired_within_1s": _round(np.mean([a["seconds"] is not None and a["seconds"] <= 1.0 for a in reacq]), 3)
        if reacq else None,
        "reacquisition_s": [a["seconds"] for a in reacq],
        "slide_offs": len(slides),
        "lost_within_frames": lost_within,
        "lost_within_rate": _round(np.mean([x is not None and x <= lost_within for x in lost]), 3) if lost else None,
        "never_lost": sum(x is None for x in lost),
        "frames_to_lost": lost,
        **covariance_consistency(np.concatenate([r.get("_nees_ok", []) for r in rows]), "ok"),
        **covariance_consistency(np.concatenate([r.get("_rot_nees_ok", []) for r in rows]), "ok_rotation"),
    }


def covariance_consistency(nees: np.ndarray, prefix: str) -> dict:
    """Whether the published covariance of the `ok` frames describes their error (translation or rotation NEES,
    NaN entries skipped): ``{prefix}_nees_median`` (χ²₃ 2.37 if it does; smaller: too wide, larger: too narrow)
    and ``{prefix}_within_95``, the share of frames inside the covariance's 95 % ellipsoid (0.95 if it does)."""
    from rbpose.evaluation.metrics import CHI2_3_95

    v = np.asarray(nees, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return {f"{prefix}_nees_median": None, f"{prefix}_within_95": None}
    return {f"{prefix}_nees_median": _round(float(np.median(v)), 3),
            f"{prefix}_within_95": _round(float(np.mean(v <= CHI2_3_95)), 3)}


# ------------------------------------------------------------------------------------------------ report


def _pct(x: float | None, scale: float = 100.0, nd: int = 1) -> str:
    return "–" if x is None else f"{x * scale:.{nd}f}"


def _num(x: float | None, nd: int = 1) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def _wrong_cell(s: dict) -> str:
    return f"{_pct(s['confidently_wrong_rate'])} ({_pct(s['confidently_grossly_wrong_rate'])})"


def _reacq_cell(s: dict) -> str:
    if not s.get("occlusions"):
        return "–"
    times = ", ".join("never" if t is None else f"{t:.2f}" for t in s["reacquisition_s"])
    return f"{_pct(s['reacquired_within_1s'], nd=0)} % ({times} s)"


def _cov_cell(s: dict) -> str:
    cells = [f"{s[f'{k}_nees_median']:.2f}, {_pct(s[f'{k}_within_95'], nd=0)} %" if s.get(f"{k}_nees_median")
             is not None else "–" for k in ("ok", "ok_rotation")]
    return " · ".join(cells)


def _slide_cell(s: dict) -> str:
    if not s.get("slide_offs"):
        return "none"
    lost = sorted(x for x in s["frames_to_lost"] if x is not None)
    never = len(s["frames_to_lost"]) - len(lost)
    parts = ([f"lost after {', '.join(map(str, lost))} f"] if lost else []) + ([f"{never} never"] if never else [])
    return f"{_pct(s['lost_within_rate'], nd=0)} % of {s['slide_offs']} ({'; '.join(parts)})"


def markdown_section(report: dict) -> str:
    """The Markdown section ``--results-md`` appends: command, machine, date, revision, tables."""
    m, g = report["machine"], report["git"]
    mode = "lockstep (`--fps 0`)" if report["fps"] <= 0 else f"real time (`--fps {report['fps']:g}`)"
    dirty = " (working tree with uncommitted changes)" if g.get("dirty") else ""
    lines = [
        f"## Hard scenes, {mode}: `{report['command']}`",
        "",
        f"{report['date']}; git {g.get('revision')}{dirty}; "
        f"{m['cpu']}, {m['cores']} cores, {'AMX' if m['amx'] else 'no AMX'} (vector ISA {m.get('isa', '?')}), "
        f"load average {m['load_average_1min']} "
        f"at the start; wall time {report['wall_s'] / 60:.1f} min (scene generation {report['generation_s'] / 60:.1f} "
        f"min, evaluation {report['evaluation_s'] / 60:.1f} min); {report['seeds']} seeds x {report['frames']} frames "
        f"per kind, {report['particles']} particles, `--init first-pose`, shipped models"
        f"{'' if not report.get('models') else ' from ' + report['models']}.",
        "",
        f"Confidently wrong: frames published `ok` while ADD(-S) > 0.1 d (% of all frames; in brackets: while "
        f"> 0.5 d). Re-acquired: occlusions "
        f"re-acquired within 1 s (times per occlusion). Lost after slide-off: episodes (wrong >= 10 frames while "
        f">= 25 % visible) declared `lost` within {report['lost_within']} frames (frames to `lost` per episode). "
        f"Covariance: of the `ok` frames, the median squared Mahalanobis distance of the translation error under the "
        f"published covariance (2.37 if it describes the error) and the share inside its 95 % ellipsoid; then the "
        f"same for the rotation (objects without symmetry only).",
        "",
        "| kind | object | what | ADD AUC | ADD-S AUC | ADD(-S) < 0.1 d % | confidently wrong % | re-acquired <= 1 s "
        f"| lost <= {report['lost_within']} f after slide-off | covariance |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, k in report["kinds"].items():
        s = k["summary"]
        lines.append(f"| {name} | {k['object']} | {k['description']} | {_num(s['add_auc'])} | {_num(s['adds_auc'])} "
                     f"| {_num(s['add_or_adds_01d'])} | {_wrong_cell(s)} | {_reacq_cell(s)} | {_slide_cell(s)} "
                     f"| {_cov_cell(s)} |")
    p = report["pooled"]
    lines.append(f"| **pooled** | | all kinds, frames pooled | **{_num(p['add_auc'])}** | **{_num(p['adds_auc'])}** "
                 f"| {_num(p['add_or_adds_01d'])} | {_wrong_cell(p)} | {_reacq_cell(p)} | {_slide_cell(p)} "
                 f"| {_cov_cell(p)} |")
    lines += ["", "Per scene:", "",
              "| kind | seed | ADD AUC | ADD-S AUC | confidently wrong % | min visible | statuses "
              "| re-acquisition s | frames to lost after slide-offs |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, k in report["kinds"].items():
        for r in k["scenes"]:
            st = ", ".join(f"{s} {n}" for s, n in sorted(r["statuses"].items()))
            re = ", ".join("never" if a["seconds"] is None else f"{a['seconds']:.2f}" for a in r["reacquisitions"])
            sl = ", ".join("never" if s["frames_to_lost"] is None else str(s["frames_to_lost"])
                           for s in r["slide_offs"])
            lines.append(f"| {name} | {r['seed']} | {_num(r['add_auc'])} | {_num(r['adds_auc'])} "
                         f"| {_wrong_cell(r)} "
                         f"| {_num(r['min_visib_fract'], 2)} | {st} "
                         f"| {re or '–'} | {sl or 'none'} |")
    lines += ["", "Scene families: " + "; ".join(f"**{n}** {f['description']} ({', '.join(f['objects'])})"
                                                 for n, f in report["families"].items()) + ".", ""]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------ run


def _command(args: argparse.Namespace) -> str:
    argv = sys.argv[1:]
    if argv[:2] == ["bench", "accuracy"]:
        return shlex.join(["rbpose", *argv])
    return "rbpose bench accuracy"


def _run_eval(dataset: Path, out: Path, scene_ids: list[int], obj_ids: list[int], args: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "rbpose.services.cli", "eval", "--dataset", str(dataset),
           "--scenes", ",".join(map(str, scene_ids)), "--objects", ",".join(map(str, obj_ids)),
           "--init", "first-pose", "--fps", f"{args.fps:g}", "--particles", str(args.particles), "--out", str(out),
           "--no-plots", "--no-bop-metrics", "--json", "--in-flight", str(args.in_flight),
           *(f"--param={p}" for p in args.param), *(["--budget", args.budget] if args.budget else []),
           *depth_arguments(args)]
    env = dict(os.environ)
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if args.models:
        env["RBPOSE_MODELS"] = str(Path(args.models).resolve())
    r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL if args.quiet else None, text=True,
                       env=env)
    if r.returncode != 0:
        raise RuntimeError(f"rbpose eval failed (exit {r.returncode}) on {dataset}; see {out / 'logs'}")
    return json.loads(r.stdout)


def run(args: argparse.Namespace) -> int:
    from rbpose.common.paths import runs_dir
    from rbpose.scene.assets import ensure_assets
    from rbpose.scene.hard_scenes import FAMILIES, ensure_dataset, kinds_by_name
    from rbpose.scene.objects import get_object
    from rbpose.services.filter_worker import checked_params

    if (args.seeds < 1 or args.first_seed < 0 or args.frames < 2 or args.fps < 0 or args.particles < 1
            or args.lost_within < 0):
        raise ValueError("--seeds >= 1, --first-seed >= 0, --frames >= 2, --fps >= 0, --particles >= 1 and "
                         "--lost-within >= 0")
    try:  # refused here, not after the scenes are generated
        checked_params(args.param)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--param: {exc}") from None
    kinds = kinds_by_name([k.strip() for k in args.kinds.split(",") if k.strip()] if args.kinds else None)
    t0 = time.monotonic()
    date = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    machine = machine_info()
    ensure_assets(progress=not args.quiet)
    out = Path(args.out) if args.out else runs_dir() / datetime.now().strftime("bench-accuracy-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    families = list(dict.fromkeys(k.family for k in kinds))
    cache = Path(args.cache) if args.cache else None
    datasets = {f: ensure_dataset(FAMILIES[f], args.frames, args.first_seed + args.seeds, cache=cache,
                                  progress=not args.quiet)
                for f in families}
    generation_s = time.monotonic() - t0
    scene_ids = list(range(args.first_seed, args.first_seed + args.seeds))
    rows: list[dict] = []
    fam_report = {}
    for f in families:
        fk = [k for k in kinds if k.family == f]
        obj_ids = sorted({get_object(k.object).bop_id for k in fk})
        t = time.monotonic()
        ev = _run_eval(datasets[f], out / f, scene_ids, obj_ids, args)
        fam = FAMILIES[f]
        rows += score_family(datasets[f], out / f, fk, scene_ids, fam.config(args.frames).fps, args.lost_within)
        fam_report[f] = {"description": fam.description, "objects": list(fam.objects), "dataset": str(datasets[f]),
                         "eval_out": str(out / f), "eval_wall_s": round(time.monotonic() - t, 1),
                         "timing": ev.get("timing")}
    evaluation_s = time.monotonic() - t0 - generation_s
    kinds_report = {}
    for k in kinds:
        krows = [r for r in rows if r["kind"] == k.name]
        kinds_report[k.name] = {"description": k.description, "family": k.family, "object": k.object,
                                "error": "ADD-S" if krows and krows[0]["symmetric"] else "ADD",
                                "summary": summarise_rows(krows, args.lost_within),
                                "scenes": [{kk: v for kk, v in r.items() if not kk.startswith("_")} for r in krows]}
    report = {
        "bench": "accuracy", "command": _command(args), "date": date, "fps": args.fps, "frames": args.frames,
        "seeds": args.seeds, "first_seed": args.first_seed, "particles": args.particles,
        "filter_params": list(args.param),
        "in_flight": args.in_flight, "depth": (args.depth_noise if args.depth else False),
        "budget": args.budget or ("off" if args.fps == 0 else "default"),
        "lost_within": args.lost_within,
        "models": str(args.models) if args.models else None, "machine": machine, "git": git_info(),
        "wall_s": round(time.monotonic() - t0, 1), "generation_s": round(generation_s, 1),
        "evaluation_s": round(evaluation_s, 1), "out": str(out),
        "kinds": kinds_report, "pooled": summarise_rows(rows, args.lost_within), "families": fam_report,
    }
    text = json.dumps(report, indent=1)
    (out / "report.json").write_text(text)
    if args.json_out:
        Path(args.json_out).write_text(text)
    if args.results_md:
        with open(args.results_md, "a") as fh:
            fh.write("\n" + markdown_section(report))
    print(text)
    return 0
