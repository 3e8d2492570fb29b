"""Where rbpose finds its files: shipped models, fetched assets and run outputs.

Every path is resolved from the installed package or from configuration, never from the current folder's
layout, so an installed (non-editable) rbpose works from any folder:

- models: ``$RBPOSE_MODELS``, else the model folders shipped inside the package (``rbpose/models/``);
- assets (meshes, textures, backgrounds, datasets; fetched by ``rbpose assets fetch``): ``$RBPOSE_ASSETS``, else
  ``<checkout>/assets`` when this package runs from a source checkout (``<checkout>/src/rbpose``), else
  ``$XDG_CACHE_HOME/rbpose/assets`` (``~/.cache/rbpose/assets``);
- run outputs (demo, eval): ``./runs`` under the current folder unless a command is given ``--out``.
"""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1]
"""The installed ``rbpose`` package folder (``src/rbpose`` in a checkout)."""


def checkout_root() -> Path | None:
    """The source checkout this package runs from (``<root>/src/rbpose`` with ``<root>/pyproject.toml``), or None
    when rbpose is installed into site-packages."""
    root = PACKAGE.parents[1]
    if PACKAGE.parent.name == "src" and (root / "pyproject.toml").is_file():
        return root
    return None


def assets_dir() -> Path:
    """The assets folder (see the module docstring for the order); not created by this call."""
    env = os.environ.get("RBPOSE_ASSETS")
    if env:
        return Path(env)
    root = checkout_root()
    if root is not None:
        return root / "assets"
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "rbpose" / "assets"


def runs_dir() -> Path:
    """Default parent of a run's output folder: ``./runs`` under the current folder."""
    return Path.cwd() / "runs"


def models_dir() -> Path:
    """Folder holding the model folders (default: the package's shipped ``rbpose/models``)."""
    return Path(os.environ.get("RBPOSE_MODELS", PACKAGE / "models"))


def codebook_cache_dir() -> Path:
    """Where codebooks that a model folder does not ship are built on first use and kept:
    ``<assets>/codebooks/<model folder name>-<encoder sha256[:16]>/`` (see ``rbpose.aae.codebook``)."""
    return assets_dir() / "codebooks"


def viewpoint_cache_dir() -> Path:
    """Where the region-based viewpoint models (``rbpose.region.viewpoints``) are built on first use and kept:
    ``<assets>/viewpoints/<model folder name>-<object sha256[:16]>/``."""
    return assets_dir() / "viewpoints"


def depth_view_cache_dir() -> Path:
    """Where the codebook's depth views (``rbpose.aae.depth_views``) are built on first use and kept:
    ``<assets>/depth_views/<model folder name>-<sha256[:16]>.npz``."""
    return assets_dir() / "depth_views"


def precision_cache_dir() -> Path:
    """Where the encoder's measured CPU precision is kept per machine and model (``rbpose.aae.precision``):
    ``<assets>/precision/<key>.json``."""
    return assets_dir() / "precision"


def shipped_model_folders() -> dict[str, Path]:
    """``{object name: model folder}`` for every model folder (``model.json`` + ``encoder.pt``) under
    :func:`models_dir`; its codebook is in the folder or built on first use (:func:`codebook_cache_dir`)."""
    root = models_dir()
    if not root.is_dir():
        return {}
    return {
        p.name: p for p in sorted(root.iterdir()) if (p / "model.json").is_file() and (p / "encoder.pt").is_file()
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
