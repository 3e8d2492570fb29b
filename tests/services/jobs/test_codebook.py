"""``rbpose codebook --shipped``: every shipped model's codebook available, or a clear error naming the model."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

from rbpose.aae.codebook import codebook_location
from rbpose.common.paths import shipped_model_folders


def _codebook(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rbpose.services.cli", "codebook", *args, "--no-progress"],
                          capture_output=True, text=True, timeout=900, env=env)


def test_every_shipped_model_has_its_codebook_after_install():
    """install.sh ran it; here every model is listed with a full codebook (built now if the cache lacked one)."""
    r = _codebook("--shipped")
    assert r.returncode == 0, r.stderr[-2000:]
    listed = {json.loads(line)["model"]: json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")}
    assert set(listed) == set(shipped_model_folders())
    assert all(m["size"] > 1000 for m in listed.values())
    # and each one's encoder precision measured (and cached) at the thread count a GPU worker uses
    assert all(m["precision"] in ("float32", "bfloat16", "int8") for m in listed.values()), listed
    for folder in shipped_model_folders().values():
        assert (codebook_location(folder) / "codebook.json").is_file() or (folder / "codebook.json").is_file()


def test_a_model_whose_mesh_is_missing_is_named(tmp_path):
    """A model folder that ships no codebook, in an empty assets folder (no mesh, no cache): the command fails
    naming the model. Only that model is served (``RBPOSE_MODELS``), so nothing else is fetched or built."""
    shipping_none = sorted(n for n, f in shipped_model_folders().items() if codebook_location(f) != f)
    models = tmp_path / "models"
    models.mkdir()
    for name in shipping_none[:1]:
        shutil.copytree(shipped_model_folders()[name], models / name)
    env = {**os.environ, "RBPOSE_ASSETS": str(tmp_path / "assets"), "RBPOSE_MODELS": str(models)}
    r = _codebook("--shipped", env=env)
    if not shipping_none:
        assert r.returncode == 0
        return
    assert r.returncode != 0
    assert f"rbpose codebook --shipped: {shipping_none[0]}:" in r.stderr and "not found" in r.stderr, r.stderr[-2000:]
