"""Shared fixtures for the scene tests."""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import pytest
import trimesh

from tests.scene.scene_fixtures import make_textured_box


@pytest.fixture(scope="session")
def textured_box() -> trimesh.Trimesh:
    return make_textured_box(origin=(0.01, -0.02, 0.03))


@pytest.fixture(scope="session")
def renderer():
    from rbpose.scene.renderer import Renderer

    r = Renderer(320, 240, msaa=False)
    yield r
    r.close()


@pytest.fixture()
def K_320() -> np.ndarray:
    return np.array([[300.0, 0.0, 161.3], [0.0, 310.0, 118.7], [0.0, 0.0, 1.0]])
