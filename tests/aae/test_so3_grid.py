"""The near-uniform SO(3) grid: spacing claims, neighbour lists, view rotations."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.aae.so3_grid import grid_statistics, make_rotation_grid, nearest_neighbours, view_rotation
from rbpose.common.geometry import quaternion_angle_deg, quaternion_to_matrix


@pytest.mark.parametrize("spacing", [10.0, 15.0, 25.0])
def test_grid_spacing_matches_its_claim(spacing):
    g = make_rotation_grid(spacing)
    st = grid_statistics(g.quaternions, n_probe=4000)
    print(f"spacing {spacing}: {st}")  # mean NN angle reported with -s
    assert 0.85 * spacing <= st["nn_max_deg"] <= 1.15 * spacing
    assert 0.8 * spacing <= st["nn_mean_deg"] <= st["nn_max_deg"]
    # a random rotation is never far from the grid: covering radius below the spacing
    assert st["cover_max_deg"] < spacing
    assert st["cover_median_deg"] < 0.6 * spacing


def test_grid_is_near_uniform_not_an_euler_grid():
    g = make_rotation_grid(10.0)
    assert 10000 < g.size < 20000  # an Euler grid at 10° has 19 x 36 x 36 = 24,624 entries
    q = g.quaternions
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    # uniform on SO(3): the rotated z axis is uniform on the sphere (mean ~ 0, each octant ~ 1/8)
    z = quaternion_to_matrix(q)[:, :, 2]
    assert np.abs(z.mean(0)).max() < 0.02
    octant = (z > 0) @ np.array([1, 2, 4])
    assert np.bincount(octant, minlength=8).min() > 0.11 * len(z)


def test_view_rotation_looks_from_the_direction():
    d = np.random.default_rng(0).normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[0] = [0, 0, 1]
    R = view_rotation(d)
    assert np.allclose(np.einsum("nij,nj->ni", R, d), [0, 0, -1], atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_neighbours_are_the_nearest_other_rotations():
    g = make_rotation_grid(20.0)
    nb, ang = nearest_neighbours(g.quaternions, 8)
    assert nb.shape == (g.size, 8) and nb.dtype == np.int32
    assert not np.any(nb == np.arange(g.size)[:, None])
    assert np.all(np.diff(ang, axis=1) >= -1e-4)
    # brute force for a few rows, with q == -q
    for i in (0, 17, g.size - 1):
        a = quaternion_angle_deg(g.quaternions[i][None], g.quaternions)
        a[i] = np.inf
        assert np.allclose(np.sort(a)[:8], ang[i], atol=1e-3)
