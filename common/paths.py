"""Where rbpose finds its files: the repository, shipped models, assets and run outputs.

``RBPOSE_MODELS`` overrides the models folder, ``RBPOSE_ASSETS`` the assets folder (see ``rbpose.scene``).
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def models_dir() -> Path:
    """Folder holding the model folders (default ``<repo>/models``)."""
    return Path(os.environ.get("RBPOSE_MODELS", REPO / "models"))


def shipped_model_folders() -> dict[str, Path]:
    """``{object name: model folder}`` for every model folder with a codebook under :func:`models_dir`."""
    root = models_dir()
    if not root.is_dir():
        return {}
    return {
        p.name: p for p in sorted(root.iterdir()) if (p / "model.json").is_file() and (p / "codebook.npz").is_file()
    }


def model_folder(name_or_path: str) -> Path:
    """A model folder given an object name (looked up in :func:`models_dir`) or a path."""
    p = Path(name_or_path)
    if (p / "model.json").is_file():
        return p
    shipped = shipped_model_folders()
    if name_or_path in shipped:
        return shipped[name_or_path]
    raise FileNotFoundError(
        f"no model folder for {name_or_path!r}; shipped models: {', '.join(shipped) or 'none'} (in {models_dir()})"
    )
