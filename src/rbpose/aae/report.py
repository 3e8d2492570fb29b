"""Quality report of a model folder (``rbpose model report DIR``): retrieval, depth cue, throughput.

- **Retrieval**: held-out renders at uniformly random rotations (rendered directly, not warped), clean and
  augmented (random real background, occluders covering up to 30 % of the object, lighting: gain,
  contrast, brightness; mild noise). Error = geodesic angle between the query rotation and the best
  codebook entry (for continuous symmetric objects the angle between the symmetry axes, i.e. the rotation
  about the axis is ignored).
  The grid floor (error of the nearest codebook rotation, a perfect encoder) is reported beside it.
- **Depth cue**: mean best similarity against crop-scale error 0.70 … 1.40 (the crop side scaled, the
  object rendered exactly): must peak at 1.0 for depth to be observable through crop scale.
- **Throughput**: RoIs/s of ``Encoder.encode`` at batch 1 and 100 on the selected device.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from rbpose.aae.augment import AugmentConfig, augment_batch
from rbpose.aae.model_folder import geometry_from_meta, load_model
from rbpose.aae.precision import encoder_throughput
from rbpose.aae.target_object import object_from_meta
from rbpose.aae.views import ViewRenderer
from rbpose.common.geometry import quaternion_to_matrix, random_rotations
from rbpose.common.symmetry import symmetric_angle_deg, symmetry_rotations

__all__ = ["rotation_errors_deg", "model_report", "BOX_AND_DRILL"]

# Objects for which the augmented-retrieval bar (< 20°) applies.
BOX_AND_DRILL = ("003_cracker_box", "004_sugar_box", "008_pudding_box", "009_gelatin_box", "010_potted_meat_can",
                 "035_power_drill")
DEPTH_SCALES = tuple(float(x) for x in np.round(np.arange(0.70, 1.4001, 0.05), 2))


def rotation_errors_deg(R_est: np.ndarray, R_gt: np.ndarray, symmetry: dict | None = None) -> np.ndarray:
    """Rotation errors (N,) degrees between (N, 3, 3) estimates and truths, modulo the object's ``symmetry``
    (:func:`rbpose.common.symmetry.symmetric_angle_deg`)."""
    return symmetric_angle_deg(np.asarray(R_est, np.float64), np.asarray(R_gt, np.float64), symmetry)


def _nearest_grid_error(R_q: np.ndarray, R_cb: np.ndarray, symmetry: dict) -> np.ndarray:
    """Error (N,) of the nearest codebook rotation to each query (the floor set by the grid)."""
    if symmetry.get("type") == "continuous":
        a = np.asarray(symmetry["axis"], np.float64)
        a = a / np.linalg.norm(a)
        cos = (R_q @ a) @ (R_cb @ a).T  # (N, M)
        return np.degrees(np.arccos(np.clip(cos.max(1), -1.0, 1.0)))
    best = np.full(len(R_q), -1.0)
    for S in symmetry_rotations(symmetry):  # the nearest codebook rotation to any symmetric twin
        best = np.maximum(best, np.einsum("nij,mij->nm", R_q @ S, R_cb).max(1))  # trace((R_q S)^T R_cb)
    return np.degrees(np.arccos(np.clip((best - 1.0) / 2.0, -1.0, 1.0)))


def _encode_views(encoder, views_rgba: np.ndarray) -> torch.Tensor:
    return encoder.encode(np.ascontiguousarray(views_rgba[..., :3]))


def model_report(folder: str | os.PathLike, n_queries: int = 300, n_depth: int = 40, seed: int = 1234,
                 png_path: str | os.PathLike | None = None, device: str | None = None,
                 progress: bool = True) -> dict:
    """Measure a model folder; return the figures (JSON-able) and write a PNG (default ``<folder>/report.png``)."""
    folder = Path(folder)
    lm = load_model(folder, device=device)
    enc, cb, meta = lm.encoder, lm.codebook, lm.meta
    geometry = geometry_from_meta(meta)
    target = object_from_meta(meta["object"])
    sym = cb.symmetry
    rng = np.random.default_rng(seed)
    R_q = random_rotations(n_queries, rng)
    R_cb = quaternion_to_matrix(cb.quaternions.astype(np.float64))
    codes = torch.from_numpy(cb.codes.astype(np.float32)).to(enc.device)

    vr = ViewRenderer(target.render_mesh, geometry)
    try:
        clean = vr.render_many(R_q, progress=progress, desc="report: queries")
        depth_R = R_q[:n_depth]
        depth_views = {k: vr.render_many(depth_R, crop_scale=k) for k in DEPTH_SCALES}
    finally:
        vr.close()

    def retrieve(rgb_u8: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        z = enc.encode(rgb_u8)
        sims = z @ codes.T
        best, idx = sims.max(1)
        return idx.cpu().numpy(), best.float().cpu().numpy()

    idx_c, sim_c = retrieve(np.ascontiguousarray(clean[..., :3]))
    err_c = rotation_errors_deg(R_cb[idx_c], R_q, sym)

    pool = _report_backgrounds(geometry.input_size, seed + 1)  # built once: reading the photos is the slow part
    aug_u8, occlusion = _augmented_queries(clean, pool, seed)
    idx_a, sim_a = retrieve(aug_u8)
    err_a = rotation_errors_deg(R_cb[idx_a], R_q, sym)
    floor = _nearest_grid_error(R_q, R_cb, sym)
    confidence = _confidence_section(lambda u8: retrieve(u8)[1], clean, pool, sim_a, rng, seed)
    depth_curve = [float(retrieve(np.ascontiguousarray(depth_views[k][..., :3]))[1].mean()) for k in DEPTH_SCALES]
    peak = _depth_peak(depth_curve)

    thr = encoder_throughput(enc)
    spacing = cb.spacing_deg
    res = {
        "model": str(folder),
        "object": cb.object_name,
        "profile": meta.get("profile"),
        "codebook_size": cb.size,
        "spacing_deg": spacing,
        "symmetry": sym,
        "geometry": geometry.to_json(),
        "n_queries": n_queries,
        "retrieval": {
            "clean": _retrieval_stats(err_c, sim_c),
            "augmented": {**_retrieval_stats(err_a, sim_a), "occlusion_budget": 0.3,
                          "occlusion_mean": float(occlusion.mean()),
                          "occlusion_p90": float(np.percentile(occlusion, 90)),
                          "protocol": "real background, occluders <= 30 % of the object, lighting "
                                      "(gain/contrast/brightness), noise 0.02"},
            "grid_floor": {"median_deg": float(np.median(floor)), "p90_deg": float(np.percentile(floor, 90))},
        },
        "confidence": confidence,
        "depth_cue": {"crop_scales": list(DEPTH_SCALES), "mean_best_similarity": [round(s, 5) for s in depth_curve],
                      "peak_scale": round(float(peak), 4), "n_rotations": n_depth},
        "throughput": {"device": str(enc.device), "dtype": enc.precision,
                       "reason": enc.reason, "threads": torch.get_num_threads(), **thr},
        "training": meta.get("train_stats", {}),
    }
    res["bars"] = {
        "clean_median_below_1.5x_spacing": bool(res["retrieval"]["clean"]["median_deg"] < 1.5 * spacing),
        "augmented_median_below_20deg": bool(res["retrieval"]["augmented"]["median_deg"] < 20.0),
        "augmented_bar_applies": cb.object_name in BOX_AND_DRILL,
        "depth_peak_within_5pct": bool(abs(peak - 1.0) <= 0.05),
    }
    png = folder / "report.png" if png_path is None else Path(png_path)
    _plot(png, res, err_c, err_a, floor, clean, aug_u8.numpy(), R_cb, idx_a)
    res["png"] = str(png)
    return res


def _confidence_section(best_sims, clean: np.ndarray, pool, sim_a: np.ndarray, rng: np.random.Generator,
                        seed: int) -> dict:
    """The report's single-crop calibration: ``best_sims(u8 crops) -> (n,)`` best similarities over the codebook,
    ``clean`` the query views, ``sim_a`` the augmented queries' best similarities (the positives)."""
    off_u8, _ = _augmented_queries(_off_target(clean, rng), pool, seed + 10)
    sim_off = best_sims(off_u8)
    blank = np.zeros_like(clean)  # alpha 0: the augmentation draws background (and occluders) only
    bg_u8, _ = _augmented_queries(blank, pool, seed + 20)
    sim_bg = best_sims(bg_u8)
    return {**confidence_calibration(sim_a, np.concatenate([sim_off, sim_bg])),
            "negatives": {"off_target": _quantiles(sim_off), "background": _quantiles(sim_bg)},
            "protocol": "single crops. positives: the augmented queries; negatives: the same views moved half a "
                        "crop side off the crop centre (a track slid off), and background-only crops, augmented "
                        "alike; best similarity over the codebook. Not yet the filter's threshold: its confidence "
                        "is the best over all its particles, so its wrong frames score higher than one wrong crop"}


CONFIDENCE_FALSE_RATE = 0.01
"""The model's confidence threshold lets at most this fraction of the report's wrong crops (off target or
background only) through (:func:`confidence_calibration`)."""


def confidence_calibration(positive: np.ndarray, negative: np.ndarray,
                           false_rate: float = CONFIDENCE_FALSE_RATE) -> dict:
    """The similarity threshold above which at most ``false_rate`` of the ``negative`` best similarities lie (the
    filter's per-model ``confidence_threshold``), and the fraction of ``positive`` ones it keeps (recall)."""
    thr = float(np.quantile(np.asarray(negative, np.float64), 1.0 - false_rate))
    return {"threshold": round(thr, 4), "false_rate": false_rate,
            "recall": round(float(np.mean(np.asarray(positive) >= thr)), 4), "positives": _quantiles(positive)}


def _quantiles(x: np.ndarray) -> dict:
    q = np.quantile(np.asarray(x, np.float64), [0.01, 0.1, 0.5, 0.9, 0.99])
    return {f"p{int(round(100 * k))}": round(float(v), 4) for k, v in zip((0.01, 0.1, 0.5, 0.9, 0.99), q, strict=True)}


def _off_target(views: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The RGBA views (N, S, S, 4) moved by half their side in a random direction (black, transparent fill)."""
    n, size = views.shape[0], views.shape[1]
    out = np.zeros_like(views)
    for i in range(n):
        a = rng.uniform(0, 2 * np.pi)
        dx, dy = (int(round(0.5 * size * np.cos(a))), int(round(0.5 * size * np.sin(a))))
        src = views[i, max(0, -dy):size - max(0, dy), max(0, -dx):size - max(0, dx)]
        out[i, max(0, dy):max(0, dy) + src.shape[0], max(0, dx):max(0, dx) + src.shape[1]] = src
    return out


def _retrieval_stats(err_deg: np.ndarray, best_sim: np.ndarray) -> dict:
    """Median / p90 rotation error (deg) and mean best similarity of a set of queries."""
    return {"median_deg": float(np.median(err_deg)), "p90_deg": float(np.percentile(err_deg, 90)),
            "mean_best_similarity": float(best_sim.mean())}


def _report_backgrounds(input_size: int, seed: int):
    """The report's background pool: the photos only (noise textures without them), whatever the training uses
    now, so that reports of models trained at different times compare."""
    from rbpose.aae.augment import BackgroundPool
    from rbpose.scene.assets import background_images

    photos = background_images()
    if not photos:
        return BackgroundPool.noise(input_size, seed=seed)
    return BackgroundPool.from_images(photos, input_size, seed=seed)


def _augmented_queries(clean: np.ndarray, pool, seed: int) -> tuple[torch.Tensor, np.ndarray]:
    """The clean query crops (N, S, S, 4) uint8 augmented over ``pool`` (:func:`_report_backgrounds`): random
    real background, occluders (as many shapes as fit in 30 % of the object), lighting (gain 0.6-1.4, contrast
    0.6-1.4, brightness ±0.15; fixed, like the pool) and mild sensor noise; no colour shift, no blur, no geometric
    jitter. Returns (N, S, S, 3) uint8 and the occluded fraction (N,) of each."""
    acfg = AugmentConfig(gain=(0.6, 1.4), scale_min=1.0, scale_max=1.0, shift_frac=0.0, p_occlusion=1.0,
                         min_occlusion=0.3,
                         max_occlusion=0.3, n_occluders=6, p_dropout=0.0, hue_deg=0.0, saturation=(1.0, 1.0),
                         p_blur=0.0, noise_sigma=0.02)
    g = torch.Generator().manual_seed(seed + 2)
    v = torch.from_numpy(clean).permute(0, 3, 1, 2).contiguous()
    aug_info: dict = {}
    x, _ = augment_batch(v, pool, acfg, g, random_inplane=False, info=aug_info)
    aug_u8 = (x.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()
    return aug_u8, aug_info["occlusion"].numpy()


def _depth_peak(depth_curve: list[float]) -> float:
    """The crop scale of the best mean similarity over :data:`DEPTH_SCALES`, refined by a parabola through the
    peak and its neighbours."""
    i_pk = int(np.argmax(depth_curve))
    peak = DEPTH_SCALES[i_pk]
    if 0 < i_pk < len(DEPTH_SCALES) - 1:
        y0, y1, y2 = depth_curve[i_pk - 1:i_pk + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            peak = float(peak + 0.05 * 0.5 * (y0 - y2) / den)
    return float(peak)


def _plot(path: Path, res: dict, err_c, err_a, floor, clean, aug, R_cb, idx_a) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 7.5))
    ax = fig.add_subplot(2, 2, 1)
    bins = np.linspace(0, 180, 61)
    ax.hist(floor, bins=bins, alpha=0.5, label=f"grid floor (median {np.median(floor):.1f}°)")
    ax.hist(err_c, bins=bins, alpha=0.6, label=f"clean (median {np.median(err_c):.1f}°)")
    ax.hist(err_a, bins=bins, alpha=0.6, label=f"augmented (median {np.median(err_a):.1f}°)")
    ax.set_xlabel("rotation error of best codebook entry (deg)")
    ax.set_ylabel("queries")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title(f"{res['object']}: retrieval, {res['codebook_size']} rotations @ {res['spacing_deg']}°")
    ax = fig.add_subplot(2, 2, 2)
    d = res["depth_cue"]
    ax.plot(d["crop_scales"], d["mean_best_similarity"], "o-")
    ax.axvline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("crop scale (1 = correct depth)")
    ax.set_ylabel("mean best cosine similarity")
    ax.set_title(f"depth cue: peak at {d['peak_scale']:.3f}")
    ax = fig.add_subplot(2, 1, 2)
    n = min(10, len(clean))
    strip = np.concatenate([np.concatenate(list(clean[:n, ..., :3]), 1), np.concatenate(list(aug[:n]), 1)], 0)
    ax.imshow(strip)
    ax.set_axis_off()
    ax.set_title("held-out queries: clean (top), augmented (bottom); errors " +
                 " ".join(f"{e:.0f}/{a:.0f}" for e, a in zip(err_c[:n], err_a[:n], strict=True)), fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
