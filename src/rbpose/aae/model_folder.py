"""Model folders: writing the trained auto-encoder, loading encoder + codebook together.

Layout (docs/CONTRACTS.md), e.g. ``models/006_mustard_bottle/``::

    model.json      profile, input_size, code_dim, filters, encoder_sha256, decoder_sha256, object, geometry,
                    training config + stats, git revision
    encoder.pt      encoder state dict (fp16 tensors: a ~1 MB file for the fast profile)
    decoder.pt      decoder state dict (fp16, optional; used for previews / reports)
    codebook.npz    + codebook.json (rbpose.aae.codebook.RotationCodebook)
    preview.png     reconstruction preview (input / target / output rows)
    checkpoint.pt   training state (not shipped), cache/views.npz training views and cache/relit.npz their
                    relit renders (not shipped)

:func:`load_model` loads the encoder and the codebook with one call and refuses a codebook that was built by
another encoder (``encoder_sha256`` mismatch).
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

import torch

from rbpose.aae.codebook import ModelFolderError, RotationCodebook
from rbpose.aae.model import (
    DECODER_FILE,
    ENCODER_FILE,
    MODEL_FORMAT,
    MODEL_JSON,
    AutoEncoder,
    Encoder,
    load_encoder,
    load_state_dict_file,
    profile_from_meta,
    read_model_json,
    sha256_file,
)
from rbpose.aae.views import ViewGeometry

__all__ = ["LoadedModel", "load_model", "save_model_folder", "load_autoencoder", "git_revision",
           "geometry_from_meta"]

_PACKAGE = Path(__file__).resolve().parents[1]


def git_revision() -> str:
    """``git rev-parse HEAD`` of the rbpose checkout, or "unknown" (no git, no commits yet)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=_PACKAGE, capture_output=True, text=True,
                             timeout=5)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and len(rev) == 40 else "unknown"


def _atomic_torch_save(obj: object, path: Path) -> None:
    tmp = path.with_name(path.name + ".part")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def save_model_folder(folder: str | os.PathLike, model: AutoEncoder, meta: dict, save_decoder: bool = True,
                      ) -> dict:
    """Write ``encoder.pt`` (+ ``decoder.pt``) as fp16 state dicts and ``model.json``; return the metadata.

    ``meta`` holds at least ``object`` and ``geometry``; architecture fields, checksums and the git revision
    are filled in here.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    enc = {k: v.detach().to("cpu", torch.float16).contiguous() for k, v in model.encoder.state_dict().items()}
    _atomic_torch_save(enc, folder / ENCODER_FILE)
    out = dict(meta)
    out.update({"format": MODEL_FORMAT, **model.profile.to_json()})
    out["profile"] = model.profile.name
    out["encoder_sha256"] = sha256_file(folder / ENCODER_FILE)
    if save_decoder:
        dec = {k: v.detach().to("cpu", torch.float16).contiguous() for k, v in model.decoder.state_dict().items()}
        _atomic_torch_save(dec, folder / DECODER_FILE)
        out["decoder_sha256"] = sha256_file(folder / DECODER_FILE)
    out.setdefault("git_revision", git_revision())
    tmp = folder / (MODEL_JSON + ".part")
    tmp.write_text(json.dumps(out, indent=1, sort_keys=True))
    os.replace(tmp, folder / MODEL_JSON)
    return out


def geometry_from_meta(meta: dict) -> ViewGeometry:
    """The :class:`ViewGeometry` recorded in ``model.json``."""
    try:
        return ViewGeometry.from_json(meta["geometry"])
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFolderError(f"model.json has no valid 'geometry' entry: {e}") from e


def load_autoencoder(folder: str | os.PathLike) -> AutoEncoder:
    """The full fp32 auto-encoder (needs ``decoder.pt``), on CPU, in eval mode."""
    folder = Path(folder)
    meta = read_model_json(folder)
    model = AutoEncoder(profile_from_meta(meta))
    enc = load_state_dict_file(folder / ENCODER_FILE)
    dec = load_state_dict_file(folder / DECODER_FILE)
    try:
        model.encoder.load_state_dict({k: v.float() for k, v in enc.items()})
        model.decoder.load_state_dict({k: v.float() for k, v in dec.items()})
    except RuntimeError as e:
        raise ModelFolderError(f"weights in {folder} do not match the architecture in model.json: {e}") from e
    return model.eval()


@dataclass
class LoadedModel:
    """Encoder + codebook of one model folder, checked to belong together."""

    encoder: Encoder
    codebook: RotationCodebook
    meta: dict
    folder: Path


def load_model(folder: str | os.PathLike, device: str | torch.device | None = None) -> LoadedModel:
    """Encoder and codebook of a model folder, with every consistency check.

    Raises :class:`ModelFolderError` naming the problem: missing / corrupt files, weights not matching
    ``model.json``, a codebook built by another encoder (``encoder_sha256``), or an input-size mismatch.
    """
    from rbpose.aae.codebook_build import ensure_codebook

    folder = Path(folder)
    encoder = load_encoder(folder, device=device)
    codebook = ensure_codebook(folder, device=device)
    if codebook.encoder_sha256 != encoder.sha256:
        raise ModelFolderError(
            f"{folder}: the codebook was built by encoder {codebook.encoder_sha256[:16]}… but encoder.pt is "
            f"{encoder.sha256[:16]}…; rebuild it with `rbpose codebook --model {folder}`")
    if codebook.input_size != encoder.input_size:
        raise ModelFolderError(f"{folder}: codebook input_size {codebook.input_size} != encoder "
                               f"{encoder.input_size}")
    if codebook.code_dim != encoder.code_dim:
        raise ModelFolderError(f"{folder}: codebook code_dim {codebook.code_dim} != encoder {encoder.code_dim}")
    return LoadedModel(encoder, codebook, read_model_json(folder), folder)
