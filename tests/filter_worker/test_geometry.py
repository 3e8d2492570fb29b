"""Geometry of the filter with the shipped models' real codebooks: the depth a detector box starts from, and
rotation diffusion per second whatever the frame rate. Only APIs older than rbpose.common.roi are used, so
both tests ran (and failed) against the code before these fixes."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from rbpose.aae.codebook import RotationCodebook
from rbpose.common.geometry import allocentric_to_egocentric, pose_matrix, random_rotations
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.rbpf import RBPFTracker
from rbpose.filter_worker.rotation import RotationGraph

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

MODELS = Path(__file__).resolve().parents[2] / "src" / "rbpose" / "models"
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


@lru_cache(maxsize=4)
def _codebook(name: str) -> RotationCodebook:
    if not (MODELS / name / "codebook.npz").is_file():
        pytest.skip(f"no shipped model {name}")
    return RotationCodebook.load(MODELS / name)


@lru_cache(maxsize=4)
def _graph(name: str) -> RotationGraph:
    return RotationGraph.from_codebook(_codebook(name))


def _tight_boxes(name: str, n: int, seed: int):
    """Random views of the object in a 640×480 camera at f = 600: (true depths (n,) of the codebook's reference
    point, tight boxes (n, 4) x, y, w, h px of its projected mesh vertices)."""
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import RenderMesh

    cb = _codebook(name)
    vertices = RenderMesh.from_object(get_object(name), max_texture_px=64).vertices - np.asarray(cb.center_m)
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.5, 1.3, n)
    u, v = rng.uniform(150.0, 490.0, n), rng.uniform(120.0, 360.0, n)
    t = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    R = allocentric_to_egocentric(random_rotations(n, rng), t)
    p = np.einsum("nij,vj->nvi", R, vertices) + t[:, None, :]
    uv = p[..., :2] / p[..., 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    return z, np.concatenate([lo, hi - lo], axis=1)


@pytest.mark.parametrize(("name", "min_fraction"), [("003_cracker_box", 0.95), ("006_mustard_bottle", 0.88)])
def test_box_initialisation_candidates_hold_the_true_depth(name, min_fraction):
    """A tight box of a random view of a shipped model: the true depth lies within the candidates' depth spread.

    Before, the crop was taken for the box (box_to_crop_ratio 1.0) while the codebook crop is 1.1-1.2× the
    object's projected size: the candidates sat a median 1.2× (cracker box) / 1.3× (mustard bottle) too deep and
    held the true depth in 87 % / 60 % of these views. The mustard bottle cannot reach 95 % with a ±25 %
    spread: seen end-on its box is half its diameter, and no placement of the spread holds more than ~91 %."""
    cb = _codebook(name)
    z, boxes = _tight_boxes(name, 300, seed=5)
    inside = []
    for i, box in enumerate(boxes):
        tracker = RBPFTracker(cb, K, FilterParams(), np.random.default_rng(i), _graph(name))
        tracker.init_from_box(*box)
        cand = tracker.particles.uvz[:, 2]
        inside.append(cand.min() <= z[i] <= cand.max())
    assert np.mean(inside) >= min_fraction, np.mean(inside)


def test_rotation_diffusion_per_second_does_not_depend_on_the_frame_rate():
    """One second of prediction-only frames at 15, 30, 60 and 120 fps spreads the rotation posterior (a point mass
    on the shipped 10° codebook) by the same mean squared angle within 15 %. Before, a fraction of the reference
    interval narrowed the kernel, which on the 10° grid is not linear: 60 fps got 73 % and 120 fps 29 %."""
    name = "006_mustard_bottle"
    cb, graph = _codebook(name), _graph(name)
    q = graph.quaternions
    T = pose_matrix(random_rotations(1, np.random.default_rng(3))[0], np.array([0.02, -0.01, 0.8]))
    spread = {}
    for fps in (15, 30, 60, 120):
        params = FilterParams(n_particles=1, support_max_size=cb.size, sigma_uv_px=0.0, sigma_z_m=0.0)
        tracker = RBPFTracker(cb, K, params, np.random.default_rng(0), graph)
        tracker.init_from_pose(T)
        start = q[tracker.rotations.support[0]]
        for k in range(fps):
            assert tracker.predict_only(1.0 / fps, k)
        post = tracker.rotations
        theta = 2.0 * np.arccos(np.clip(np.abs(q[post.support] @ start), 0.0, 1.0))
        spread[fps] = float(post.prob[:, 0] @ theta**2)
    ref = spread[30]
    assert all(abs(s / ref - 1.0) < 0.15 for s in spread.values()), {f: round(s / ref, 3) for f, s in spread.items()}
