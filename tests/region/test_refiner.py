"""The region-based refiner on a real rendered frame: it converges from perturbed poses, stays at the truth, and
refuses bad input."""

from __future__ import annotations

import numpy as np
import pytest
from region_fixtures import K

from rbpose.common.geometry import axis_angle_to_matrix
from rbpose.region.refiner import RefinerParams, RegionRefiner


def _add_mm(T, G, points):
    a = points @ T[:3, :3].T + T[:3, 3]
    b = points @ G[:3, :3].T + G[:3, 3]
    return 1000.0 * float(np.linalg.norm(a - b, axis=1).mean())


@pytest.fixture(scope="module")
def points(mustard_frame):
    _, _, info = mustard_frame
    from rbpose.scene.objects import load_mesh

    v = np.asarray(load_mesh(info).vertices)
    return v[np.random.default_rng(0).choice(len(v), 1000, replace=False)]


@pytest.mark.parametrize("rot_deg, shift_mm", [((0, 0, 0), (10, 0, 0)), ((0, 0, 0), (0, -8, 25)),
                                                ((4, 0, 0), (0, 0, 0)), ((0, 4, 2), (5, 5, 0))])
def test_converges_from_a_perturbed_pose(mustard_frame, mustard_viewpoints, points, rot_deg, shift_mm):
    rgb, G, _ = mustard_frame
    T0 = G.copy()
    T0[:3, :3] = axis_angle_to_matrix(np.radians(rot_deg)) @ G[:3, :3]
    T0[:3, 3] += np.asarray(shift_mm) / 1000.0
    refiner = RegionRefiner(mustard_viewpoints)
    hist = refiner.histograms(rgb, K, G)  # colour statistics learned on an earlier, right frame
    res = refiner.refine(rgb, K, T0, hist)
    before, after = _add_mm(T0, G, points), _add_mm(res.pose, G, points)
    assert res.converged and res.lines >= 100
    assert after < 0.35 * before and after < 5.0, (before, after)
    assert res.contour_fraction > 0.8


def test_from_the_truth_it_stays(mustard_frame, mustard_viewpoints, points):
    rgb, G, _ = mustard_frame
    res = RegionRefiner(mustard_viewpoints).refine(rgb, K, G)
    assert _add_mm(res.pose, G, points) < 4.0 and res.contour_fraction > 0.9


def test_a_pose_off_the_image_returns_the_start_unconverged(mustard_frame, mustard_viewpoints):
    rgb, G, _ = mustard_frame
    T0 = G.copy()
    T0[:3, 3] = [5.0, 0.0, 0.7]  # far to the side: no contour point in the image
    res = RegionRefiner(mustard_viewpoints).refine(rgb, K, T0)
    assert not res.converged and np.array_equal(res.pose, T0)


def test_bad_input_is_refused(mustard_frame, mustard_viewpoints):
    rgb, G, _ = mustard_frame
    refiner = RegionRefiner(mustard_viewpoints)
    with pytest.raises(ValueError, match="uint8"):
        refiner.refine(rgb.astype(np.float32), K, G)
    with pytest.raises(ValueError, match="uint8"):
        refiner.refine(rgb[..., 0], K, G)
    bad = G.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        refiner.refine(rgb, K, bad)
    with pytest.raises(ValueError, match="positions"):
        RefinerParams(positions=8)
