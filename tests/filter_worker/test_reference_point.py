"""Poses are reported in the mesh's own frame although particles track the codebook's reference point."""

from __future__ import annotations

import numpy as np

from rbpose.aae.codebook import RotationCodebook
from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix, rotation_angle_deg
from rbpose.filter_worker.rbpf import RBPFTracker

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def test_init_from_pose_round_trips_through_the_reference_point(mustard_model):
    cb = RotationCodebook.load(mustard_model)
    assert np.linalg.norm(cb.center_m) > 0.05  # the mustard mesh origin is far from its centre
    T = pose_matrix(axis_angle_to_matrix(np.array([0.4, 1.0, -0.3])), np.array([0.08, -0.05, 0.8]))
    tr = RBPFTracker(cb, K, rng=np.random.default_rng(0))
    tr.init_from_pose(T)
    est = tr.estimate()
    # Particles sit on the projected centre, not on the projected origin.
    centre = T[:3, :3] @ np.asarray(cb.center_m) + T[:3, 3]
    uv = K @ centre / centre[2]
    assert np.allclose(tr.particles.uvz[0, :2], uv[:2], atol=1e-6)
    # The estimate is T again, up to the codebook's rotation grid.
    assert rotation_angle_deg(est.T_cam_obj[:3, :3], T[:3, :3]) < 1.5 * cb.spacing_deg
    err_origin = np.linalg.norm(est.translation - T[:3, 3])
    assert err_origin < np.radians(1.5 * cb.spacing_deg) * np.linalg.norm(cb.center_m) + 1e-6, err_origin
