"""The depth measurement (docs/algorithm.md §18) on real renders of a real model's codebook views."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.aae.codebook import RotationCodebook
from rbpose.aae.depth_views import DepthViews, ensure_depth_views, render_depth_views
from rbpose.common.geometry import pose_matrix, quaternion_to_matrix, ray_rotation
from rbpose.gpu_worker.depth import NO_DEPTH, DepthParams, DepthScoring, depth_agreement, depth_scores, on_surface

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def model(mustard_model):
    """(codebook, depth views, renderer mesh) of the mustard model (the views from the cache, built if missing)."""
    from rbpose.aae.model import read_model_json
    from rbpose.aae.target_object import object_from_meta

    cb = RotationCodebook.load(mustard_model)
    views = ensure_depth_views(mustard_model, cb.spacing_deg)
    target = object_from_meta(read_model_json(mustard_model)["object"])
    return cb, views, target.render_mesh


@pytest.fixture(scope="module")
def renderer():
    from rbpose.scene.renderer import Renderer

    r = Renderer(640, 480)
    yield r
    r.close()


def _scene(model, renderer, j: int, t_center: np.ndarray) -> np.ndarray:
    """The depth image (480, 640) m of codebook rotation ``j`` seen from a particle at ``t_center``."""
    cb, _, mesh = model
    R = ray_rotation(t_center) @ quaternion_to_matrix(cb.quaternions[j].astype(np.float64))
    T = pose_matrix(R, t_center - R @ np.asarray(cb.center_m))
    return renderer.render([(mesh, T)], K, depth_only=True).depth


@pytest.mark.parametrize("t", [(0.0, 0.0, 0.8), (0.12, -0.08, 0.7)])
def test_the_true_pose_agrees_best(model, renderer, t):
    """On the optical axis and off it (the ray correction): the particle at the true translation and rotation
    scores well; 1 cm deeper scores lower, 3 cm deeper or nearer, 2 cm sideways and another rotation much lower."""
    cb, views, _ = model
    t = np.array(t)
    j = 1234
    depth = _scene(model, renderer, j, t)
    cands = np.array([t, t + [0, 0, 0.01], t + [0, 0, 0.03], t - [0, 0, 0.03], t + [0.02, 0, 0]])
    s = depth_scores(views, depth, K, cands, np.full(len(cands), j), cb)
    assert s[0] > 0.75, s
    assert s[1] < s[0] - 0.15 and (s[2:] < s[0] - 0.25).all(), s
    other = depth_scores(views, depth, K, t[None], np.array([(j + 7 * 36 + 11) % cb.size]), cb)
    assert other[0] < s[0] - 0.2, (other, s)


def test_an_occluder_costs_less_than_a_miss(model, renderer):
    """Pixels with something in front neither confirm nor refute (occluded_error); where the object should be
    and the sensor sees past it, or sees nothing, is a miss."""
    cb, views, _ = model
    t = np.array([0.0, 0.0, 0.8])
    j = 4321
    depth = _scene(model, renderer, j, t)
    left = np.zeros_like(depth, bool)
    left[:, :320] = True
    occluded = np.where(left & (depth > 0), depth - 0.2, depth)
    holes = np.where(left, 0.0, depth)
    base, occ, hole = (depth_scores(views, d, K, t[None], np.array([j]), cb)[0] for d in (depth, occluded, holes))
    assert hole < occ < base, (hole, occ, base)


def test_no_reading_is_no_information():
    expected = np.full((2, 4, 4), 0.8, np.float32)
    observed = np.zeros((2, 4, 4), np.float32)
    observed[1] = 0.8
    s = depth_agreement(observed, expected)
    assert s[0] == NO_DEPTH and s[1] == pytest.approx(1.0)
    expected[1, :2] = np.nan  # off the object: not counted
    observed[1, 2:] = 0.9  # farther than tau: a miss
    assert depth_agreement(observed, expected, DepthParams())[1] == pytest.approx(0.0)


def test_on_surface_moves_candidates_along_their_rays_onto_the_readings(model):
    """A wall at 1.5 m with a box face at 0.8 m: a candidate in front of the box (projected onto it) goes to
    0.8 m + the reference point's depth behind the surface, one beside it to the wall; one over a hole in the
    readings stays where it was (docs/algorithm.md §18.5)."""
    depth = np.full((480, 640), 1.5, np.float32)
    depth[200:280, 280:360] = 0.8  # the box face, around the principal point
    depth[:120, :120] = 0.0  # no readings in the top-left corner
    cb, views, _ = model
    t = np.array([[0.0, 0.0, 1.2], [0.5, 0.0, 1.0], [-0.9, -0.7, 1.0]], np.float32)
    behind = 0.04
    out = on_surface(depth, K, t, cb, behind)
    assert out[0, 2] == pytest.approx(0.84, abs=1e-6) and out[1, 2] == pytest.approx(1.54, abs=1e-6)
    assert np.array_equal(out[2], t[2])
    assert np.allclose(out[:2] / out[:2, 2:], t[:2] / t[:2, 2:], atol=1e-6)  # the same pixel: along the ray
    # the mustard bottle's reference point lies 2-6 cm behind what the camera sees of it (its half-depth)
    assert 0.02 < views.surface_depth_m < 0.06


def test_in_plane_templates_match_direct_renders(model, renderer):
    """Rotation j's template (its view warped in the image plane, like its code) is the depth of a direct render
    of rotation j in the codebook geometry, within a few millimetres where both have the object."""
    from rbpose.aae.views import ViewGeometry, ViewRenderer

    cb, views, mesh = model
    g = ViewGeometry(cb.d_render_m, cb.f_ref_px, cb.crop_side_px, cb.input_size, 2, tuple(cb.center_m))
    vr = ViewRenderer(mesh, g, renderer=renderer)
    from rbpose.aae.depth_views import _depth_offsets

    n_ip = views.inplane_deg.shape[0]
    for j in (5 * n_ip + 3, 200 * n_ip + n_ip // 2, 17 * n_ip + n_ip - 1):
        R = quaternion_to_matrix(cb.quaternions[j].astype(np.float64))
        direct = _depth_offsets(vr, R, views.side).astype(np.float32)
        warped = views.templates(np.array([j]))[0]
        both = np.isfinite(direct) & np.isfinite(warped)
        union = np.isfinite(direct) | np.isfinite(warped)
        assert both.sum() / union.sum() > 0.85
        assert np.median(np.abs(direct[both] - warped[both])) < 0.004


def test_views_cache_and_refusals(model, tmp_path):
    cb, views, _ = model
    assert views.size == cb.size and views.offsets.dtype == np.float16
    views.save(tmp_path / "v.npz")
    again = DepthViews.load(tmp_path / "v.npz")
    assert np.array_equal(again.offsets, views.offsets, equal_nan=True)
    with pytest.raises(FileNotFoundError):
        DepthViews.load(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="damaged"):
        DepthViews.load(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="codebook rotation indices"):
        views.templates(np.array([cb.size]))


def test_scoring_service_without_views_says_so(mustard_model, model):
    """An object without a model folder gets no depth scores; a codebook of another size refuses the views."""
    cb, _, _ = model
    svc = DepthScoring({cb.object_name: (mustard_model, cb.spacing_deg)}, build=False)
    assert svc.load_cached() == [cb.object_name]
    depth = np.full((480, 640), 0.8, np.float32)
    t = np.array([[0.0, 0.0, 0.8]])
    assert svc.score("nothing", depth, K, t, np.array([0]), cb, cb.size) is None
    assert svc.score(cb.object_name, depth, K, t, np.array([0]), cb, cb.size + 1) is None
    assert svc.counters["unavailable"] == 2


def test_render_depth_views_grid(model, renderer):
    """A coarse grid renders view by view, view-major like the codebook."""
    from rbpose.aae.views import ViewGeometry, ViewRenderer

    cb, _, mesh = model
    g = ViewGeometry(cb.d_render_m, cb.f_ref_px, cb.crop_side_px, cb.input_size, 2, tuple(cb.center_m))
    v = render_depth_views(ViewRenderer(mesh, g, renderer=renderer), 45.0, size=16)
    assert v.offsets.shape[1:] == (16, 16) and v.size == v.offsets.shape[0] * v.inplane_deg.shape[0]
    assert np.isfinite(v.offsets.astype(np.float32)).any(axis=(1, 2)).all()


def test_the_template_cache_gives_what_a_fresh_warp_gives(model, renderer):
    """Templates warped once and kept (the worker's cache) score exactly as templates warped afresh, on the first
    (filling) call and on later ones."""
    from rbpose.gpu_worker.depth import TemplateCache

    cb, views, _ = model
    t = np.array([0.03, -0.02, 0.85])
    depth = _scene(model, renderer, 777, t)
    rng = np.random.default_rng(2)
    cands = t + rng.normal(0, 0.01, (20, 3))
    rot = rng.integers(0, cb.size, 20)
    rot[:5] = 777
    cache = TemplateCache(views, DepthParams().ring_px)
    fresh = depth_scores(views, depth, K, cands, rot, cb)
    assert np.array_equal(depth_scores(cache, depth, K, cands, rot, cb), fresh)
    assert np.array_equal(depth_scores(cache, depth, K, cands, rot, cb), fresh)
