"""Codebook format and model-folder validation: round trip, numpy-only import, clear errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from rbpose.aae.codebook import ModelFolderError, RotationCodebook
from rbpose.aae.model import load_encoder
from rbpose.aae.model_folder import load_model


@pytest.fixture
def folder(tmp_path, tiny_run):
    """A private copy of the tiny model folder that a test may damage."""
    _, result = tiny_run
    dst = tmp_path / "model"
    shutil.copytree(result.out_dir, dst, ignore=shutil.ignore_patterns("cache", "checkpoint.pt"))
    return dst


def test_codebook_module_does_not_import_torch():
    code = "import sys, rbpose.aae.codebook as c; c.RotationCodebook; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_round_trip(folder, tmp_path):
    cb = RotationCodebook.load(folder)
    cb.save(tmp_path / "copy")
    cb2 = RotationCodebook.load(tmp_path / "copy")
    assert np.array_equal(cb.quaternions, cb2.quaternions) and np.array_equal(cb.codes, cb2.codes)
    assert np.array_equal(cb.neighbours, cb2.neighbours)
    assert cb2.center_m == cb.center_m and cb2.symmetry == cb.symmetry and cb2.training == cb.training
    # the tracked reference point and the mesh origin convert into each other
    R = np.eye(3)[None].repeat(2, 0)
    t = np.array([[0.1, 0.0, 1.0], [0.0, 0.2, 0.7]])
    assert np.allclose(cb.origin_translation(R, cb.center_translation(R, t)), t)


def test_a_discrete_symmetry_survives_the_round_trip_and_a_broken_one_is_refused(folder, tmp_path):
    """docs/algorithm.md §10.3: the rotations of a discrete symmetry are stored with the codebook; a matrix that
    is no rotation is a clear error naming the file."""
    cb = RotationCodebook.load(folder)
    cb.symmetry = {"type": "discrete", "rotations": [np.diag([-1.0, -1.0, 1.0]).reshape(-1).tolist()]}
    cb.save(tmp_path / "sym")
    assert RotationCodebook.load(tmp_path / "sym").symmetry == cb.symmetry
    meta = json.loads((tmp_path / "sym" / "codebook.json").read_text())
    meta["symmetry"]["rotations"] = [[2.0, 0, 0, 0, 1, 0, 0, 0, 1]]
    (tmp_path / "sym" / "codebook.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFolderError, match="sym: discrete symmetry rotations must be rotations"):
        RotationCodebook.load(tmp_path / "sym")


def test_load_model_loads_both(folder):
    lm = load_model(folder)
    assert lm.codebook.encoder_sha256 == lm.encoder.sha256
    assert lm.codebook.input_size == lm.encoder.input_size == 64


def test_truncated_npz_is_a_clear_error(folder):
    p = folder / "codebook.npz"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ModelFolderError, match="truncated or not an npz"):
        RotationCodebook.load(folder)


@pytest.mark.parametrize("name", ["codebook.npz", "codebook.json", "encoder.pt", "model.json"])
def test_missing_file_is_named(folder, name):
    (folder / name).unlink()
    with pytest.raises(ModelFolderError, match=name.replace(".", r"\.")):
        load_model(folder)


def test_codebook_of_another_encoder_is_refused(folder):
    # Retrain-like change: new encoder weights, model.json updated consistently, codebook left stale.
    sd = torch.load(folder / "encoder.pt", weights_only=True)
    sd = {k: (v.float() * 1.01).half() for k, v in sd.items()}
    torch.save(sd, folder / "encoder.pt")
    from rbpose.aae.model import sha256_file

    meta = json.loads((folder / "model.json").read_text())
    meta["encoder_sha256"] = sha256_file(folder / "encoder.pt")
    (folder / "model.json").write_text(json.dumps(meta))
    load_encoder(folder)  # the encoder alone is fine
    with pytest.raises(ModelFolderError, match="codebook was built by encoder"):
        load_model(folder)


def test_replaced_weights_fail_their_checksum(folder):
    p = folder / "encoder.pt"
    data = bytearray(p.read_bytes())
    data[-100] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(ModelFolderError, match="sha256"):
        load_encoder(folder)


def test_truncated_weights_are_a_clear_error(folder):
    import hashlib

    p = folder / "encoder.pt"
    p.write_bytes(p.read_bytes()[:1000])
    meta = json.loads((folder / "model.json").read_text())
    meta["encoder_sha256"] = hashlib.sha256(p.read_bytes()).hexdigest()
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFolderError, match="could not be read"):
        load_encoder(folder)


@pytest.mark.parametrize("damage, message", [
    ("quaternions", "not unit"),
    ("codes", "NaN"),
    ("neighbours", "outside"),
    ("shape", "codes must be"),
])
def test_inconsistent_arrays_are_refused(folder, damage, message):
    cb = RotationCodebook.load(folder)
    arrays = {"quaternions": cb.quaternions.copy(), "codes": cb.codes.copy(), "neighbours": cb.neighbours.copy()}
    if damage == "quaternions":
        arrays["quaternions"][3] *= 2
    elif damage == "codes":
        arrays["codes"][5, 0] = np.nan
    elif damage == "neighbours":
        arrays["neighbours"][0, 0] = cb.size + 5
    else:
        arrays["codes"] = arrays["codes"][:-1]
    np.savez(folder / "codebook.npz", **arrays)
    with pytest.raises(ModelFolderError, match=message):
        RotationCodebook.load(folder)


def test_missing_checksum_field_is_refused(folder):
    meta = json.loads((folder / "codebook.json").read_text())
    del meta["encoder_sha256"]
    (folder / "codebook.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFolderError, match="encoder_sha256"):
        RotationCodebook.load(folder)
