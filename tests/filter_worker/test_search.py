"""The global search's candidates and the cells a find is refined around (search.py), alone."""

from __future__ import annotations

import numpy as np

from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.search import candidates_around, find_cells


def side(z):
    return 100.0 / np.asarray(z)  # px: 100 px at 1 m


def test_a_find_is_refined_alone_by_default_and_with_the_best_distinct_cells_that_would_be_finds():
    find = np.array([100.0, 100.0, 1.0])
    uvz = np.array([[100, 100, 1.0], [150, 100, 1.0], [400, 300, 1.0], [200, 400, 0.5], [600, 50, 1.0],
                    [420, 310, 1.0]])
    best = np.array([0.90, 0.89, 0.86, 0.80, 0.70, 0.88])
    assert np.array_equal(find_cells(find, uvz, best, side, 1, 0.75), find[None])
    cells = find_cells(find, uvz, best, side, 3, 0.75)
    # cell 1 is within a crop side (100 px) of the find; cell 5 (0.88) beats cell 2 (0.86), 21 px from it
    assert np.array_equal(cells, np.array([find, uvz[5], uvz[3]]))
    cells = find_cells(find, uvz, best, side, 5, 0.75)
    assert len(cells) == 3  # cell 4 is below the floor
    assert len(find_cells(find, uvz, best, side, 5, 0.95)) == 1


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
