"""Building the rotation codebook of a model folder (renders + encodes; needs torch and the renderer).

For each viewing direction of the near-uniform grid (:mod:`rbpose.aae.so3_grid`) the object is rendered once
in the codebook geometry (:mod:`rbpose.aae.views`); its ``n_inplane`` in-plane rotations are 2D warps of that
view about the crop centre. Every crop is quantised to uint8 (as camera crops are) and encoded with the
folder's own ``encoder.pt`` (loaded through :func:`rbpose.aae.model.load_encoder`, so the codebook and run-time
codes come from the same fp16 weights and precision). The codebook records the encoder's sha256.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch

from rbpose.aae.codebook import CODEBOOK_JSON, ModelFolderError, RotationCodebook, codebook_location
from rbpose.aae.model import Encoder, load_encoder, read_model_json
from rbpose.aae.model_folder import geometry_from_meta, git_revision
from rbpose.aae.so3_grid import make_rotation_grid, nearest_neighbours
from rbpose.aae.target_object import TargetObject, object_from_meta
from rbpose.aae.views import ViewRenderer, inplane_warp

__all__ = ["build_codebook", "ensure_codebook", "encode_grid_views", "DEFAULT_NEIGHBOURS"]

DEFAULT_NEIGHBOURS = 26


def encode_grid_views(view_renderer: ViewRenderer, encoder: Encoder, spacing_deg: float,
                      progress: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Quaternions (M, 4) float32 and codes (M, D) float32 unit rows of the grid with ``spacing_deg``."""
    from tqdm import tqdm

    grid = make_rotation_grid(spacing_deg)
    n_ip = grid.n_inplane
    gammas = torch.from_numpy(grid.inplane_deg).float()
    codes = np.empty((grid.size, encoder.code_dim), np.float32)
    for v in tqdm(range(grid.n_views), desc=f"codebook {grid.size} rotations", unit="view", disable=not progress):
        view = torch.from_numpy(view_renderer.render(grid.view_rotations[v])).permute(2, 0, 1).float()
        warped = inplane_warp(view.unsqueeze(0).expand(n_ip, -1, -1, -1).contiguous(), gammas)
        crops = warped[:, :3].round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()
        codes[v * n_ip:(v + 1) * n_ip] = encoder.encode(crops).cpu().numpy()
    return grid.quaternions.astype(np.float32), codes


def _warn_if_colours_changed(meta: dict, target: TargetObject, folder: Path) -> None:
    """A vertex-coloured object whose encoder was trained on renders of another colour revision
    (:data:`rbpose.scene.renderer.COLOUR_REVISION`) gets a codebook its encoder never saw: say so."""
    from rbpose.scene.renderer import COLOUR_REVISION

    trained = int(meta.get("train_stats", {}).get("render_colour_revision", 1))
    visual = getattr(target.render_mesh.trimesh, "visual", None)
    if trained != COLOUR_REVISION and getattr(visual, "kind", None) == "vertex":
        logging.getLogger("rbpose.codebook").warning(
            "%s was trained on renders of colour revision %d and its mesh is vertex-coloured: vertex colours now "
            "render as revision %d (sRGB, darker); retrain it (rbpose train ... --out %s)", folder, trained,
            COLOUR_REVISION, folder)


def build_codebook(folder: str | os.PathLike, spacing_deg: float | None = None,
                   k_neighbours: int = DEFAULT_NEIGHBOURS,
                   device: str | torch.device | None = None, progress: bool = True,
                   target: TargetObject | None = None, renderer=None, out: str | os.PathLike | None = None,
                   ) -> RotationCodebook:
    """Render, encode and save (``codebook.npz`` / ``.json``) the codebook of the model folder ``folder``
    (into ``out``, default the model folder itself).

    ``spacing_deg``: grid spacing (10° → 14,868 rotations; None: the training's, ``model.json``
    ``training.spacing_deg``, else 10°); ``k_neighbours``: neighbours per rotation for the
    filter's rotation diffusion; ``target`` / ``renderer``: reuse an already opened object / renderer.
    """
    folder = Path(folder)
    meta = read_model_json(folder)
    if spacing_deg is None:
        spacing_deg = float(meta.get("training", {}).get("spacing_deg", 10.0))
    geometry = geometry_from_meta(meta)
    target = object_from_meta(meta["object"]) if target is None else target
    encoder = load_encoder(folder, device=device)
    _warn_if_colours_changed(meta, target, folder)
    vr = ViewRenderer(target.render_mesh, geometry, renderer=renderer)
    try:
        quats, codes = encode_grid_views(vr, encoder, spacing_deg, progress)
    finally:
        vr.close()
    nb, _ = nearest_neighbours(quats, k_neighbours)
    cb = RotationCodebook(
        object_name=target.name,
        quaternions=quats,
        codes=codes.astype(np.float16),
        neighbours=nb,
        d_render_m=geometry.d_render_m,
        f_ref_px=geometry.f_ref_px,
        crop_side_px=geometry.crop_side_px,
        input_size=geometry.input_size,
        diameter_m=float(meta["object"]["diameter_m"]),
        symmetry=meta["object"].get("symmetry", {"type": "none"}),
        spacing_deg=float(spacing_deg),
        encoder_sha256=encoder.sha256,
        training=dict(meta.get("training", {})),
        git_revision=git_revision(),
        center_m=tuple(geometry.center_m),
    )
    dest = folder if out is None else Path(out)
    dest.mkdir(parents=True, exist_ok=True)
    cb.save(dest)
    return cb


def ensure_codebook(folder: str | os.PathLike, device: str | torch.device | None = None,
                    progress: bool = True) -> RotationCodebook:
    """The codebook of a model folder, built from its encoder and mesh into the codebook cache when the folder
    does not ship one and the cache has none yet (:func:`rbpose.aae.codebook.codebook_location`; a minute or
    two on a CPU, once). Processes building the same codebook at once wait for each other (a file lock)."""
    import fcntl
    import logging
    import shutil

    folder = Path(folder)
    where = codebook_location(folder)
    if where == folder:
        return RotationCodebook.load(folder)
    if (where / CODEBOOK_JSON).is_file():
        try:
            return RotationCodebook.load(folder)
        except ModelFolderError as exc:  # a damaged cache entry is rebuilt, not an error
            logging.getLogger("rbpose.codebook").warning("rebuilding the cached codebook of %s: %s", folder, exc)
            shutil.rmtree(where, ignore_errors=True)
    where.parent.mkdir(parents=True, exist_ok=True)
    with open(where.parent / f".{where.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (where / CODEBOOK_JSON).is_file():
            logging.getLogger("rbpose.codebook").warning(
                "%s ships no codebook: building it from its encoder into %s (once)", folder, where)
            tmp = where.with_name(where.name + ".part")
            build_codebook(folder, device=device, progress=progress, out=tmp)
            os.replace(tmp, where)
    return RotationCodebook.load(folder)
