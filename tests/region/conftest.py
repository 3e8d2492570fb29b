"""Region-based refinement fixtures: a real rendered frame of the mustard bottle and its viewpoint model."""

from __future__ import annotations

import numpy as np
import pytest
from region_fixtures import K

from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix


@pytest.fixture(scope="session")
def mustard_frame():
    """(rgb (480, 640, 3) uint8, T_cam_obj (4, 4), object info): the bottle over a blocky random background."""
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh

    info = get_object("006_mustard_bottle")
    T = pose_matrix(axis_angle_to_matrix(np.array([0.3, -0.5, 0.2])), np.array([0.05, -0.03, 0.7]))
    T[:3, 3] -= T[:3, :3] @ info.center_m
    r = Renderer(640, 480)
    out = r.render([(RenderMesh.from_object(info, max_texture_px=1024), T)], K)
    r.close()
    rng = np.random.default_rng(0)
    bg = rng.uniform(40, 200, (480 // 16, 640 // 16, 3)).astype(np.uint8).repeat(16, 0).repeat(16, 1)
    return np.where(out.depth[..., None] > 0, out.rgb, bg), T, info


@pytest.fixture(scope="session")
def mustard_viewpoints(mustard_model):
    """The mustard model's viewpoint model (cached by ``rbpose codebook --shipped``; built here otherwise)."""
    from rbpose.region.viewpoints import ensure_viewpoint_model

    return ensure_viewpoint_model(mustard_model, progress=False)
