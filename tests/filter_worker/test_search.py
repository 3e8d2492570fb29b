"""The global search's candidates and the cells a find is refined around (search.py), alone."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.search import candidates_around, pattern_around, refine_cells


def side(z):
    return 100.0 / np.asarray(z)  # px: 100 px at 1 m


def test_refined_cells_are_the_best_distinct_in_the_image_or_in_depth_and_never_hidden_ones():
    uvz = np.array([[100, 100, 1.0], [130, 100, 1.0], [100, 100, 0.5], [400, 300, 1.0], [420, 310, 1.0],
                    [600, 50, 1.0], [300, 300, 1.0]])
    best = np.array([0.90, 0.89, 0.88, 0.86, 0.87, 0.70, -1.0])
    # cell 1 is 30 px from cell 0 at its depth (half a crop side is 50 px): the same place; cell 2 is that place
    # at half the depth, another hypothesis (a zoomed-in view); cell 3 is 22 px from cell 4, which beats it
    assert list(refine_cells(uvz, best, side, 8, 0.2)) == [0, 2, 4, 5]
    assert list(refine_cells(uvz, best, side, 2, 0.2)) == [0, 2]
    assert list(refine_cells(uvz, best, side, 8, 1.0)) == [0, 4, 5]  # depth ignored: the zoomed view suppressed
    assert -1.0 not in best[refine_cells(uvz, best, side, 8, 0.2)]  # a hidden cell (similarity -1) never refined


def test_the_pattern_is_three_by_three_points_a_step_of_the_crop_side_apart_at_three_depths():
    cells = np.array([[100.0, 200.0, 1.0], [300.0, 50.0, 2.0]])
    pts = pattern_around(cells, np.array([100.0, 50.0]), np.array([0.3, 0.15]), 0.1, 3)
    assert pts.shape == (54, 3)
    a, b = pts[:27], pts[27:]
    assert np.allclose(sorted(set(a[:, 0])), [90, 100, 110]) and np.allclose(sorted(set(a[:, 1])), [190, 200, 210])
    assert np.allclose(sorted(set(np.round(a[:, 2], 9))), [0.8, 1.0, 1.2])
    assert np.allclose(sorted(set(b[:, 0])), [295, 300, 305])
    assert np.allclose(sorted(set(np.round(b[:, 2], 9))), [1.8, 2, 2.2])
    flat = pattern_around(cells[:1], np.array([100.0]), np.array([0.3]), 0.1, 1)
    assert flat.shape == (9, 3) and np.all(flat[:, 2] == 1.0)  # with depth: one layer, the scorer moves it
    with pytest.raises(ValueError, match="n_depths"):
        pattern_around(cells, np.array([100.0, 50.0]), np.array([0.3, 0.15]), 0.1, 2)


def test_candidates_are_shared_out_over_the_cells_and_one_cell_draws_as_a_box_does():
    p = FilterParams()
    one = candidates_around(np.array([[320.0, 240.0, 1.0]]), np.array([20.0]), 0.25, 300, p, np.random.default_rng(0))
    rng = np.random.default_rng(0)
    u, v = 320.0 + rng.uniform(-20, 20, 300), 240.0 + rng.uniform(-20, 20, 300)
    z = np.clip(1.0 * rng.uniform(0.75, 1.25, 300), p.min_depth_m, p.max_depth_m)
    assert np.array_equal(one, np.stack([u, v, z], axis=1))  # the draw of a box start, bit for bit
    centres = np.array([[100.0, 100.0, 1.0], [500.0, 400.0, 2.0], [300.0, 50.0, 0.5]])
    many = candidates_around(centres, np.array([10.0, 5.0, 20.0]), 0.1, 301, p, np.random.default_rng(1))
    assert many.shape == (301, 3)
    parts = [many[:101], many[101:201], many[201:]]
    for part, c, s in zip(parts, centres, (10.0, 5.0, 20.0), strict=True):
        assert np.all(np.abs(part[:, :2] - c[:2]) <= s) and np.all(np.abs(part[:, 2] / c[2] - 1) <= 0.1 + 1e-12)
