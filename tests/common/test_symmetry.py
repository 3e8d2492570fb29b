"""Object symmetries: validation, the group, angles modulo it, BOP models_info."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.common.geometry import axis_angle_to_matrix
from rbpose.common.symmetry import (
    SymmetryError,
    check_symmetry,
    from_models_info,
    symmetric_angle_deg,
    symmetry_rotations,
)

HALF_TURN_Z = axis_angle_to_matrix(np.radians([0, 0, 180]))
EGGBOX = {"type": "discrete", "rotations": [HALF_TURN_Z.reshape(-1).tolist()]}


def test_continuous_symmetry_ignores_turns_about_the_axis():
    Ra, Rb = np.eye(3), axis_angle_to_matrix(np.radians([0, 0, 90]))
    can = {"type": "continuous", "axis": [0, 0, 1]}
    assert symmetric_angle_deg(Ra, Rb, None) == pytest.approx(90.0)
    assert symmetric_angle_deg(Ra, Rb, can) == pytest.approx(0.0, abs=1e-6)
    assert symmetric_angle_deg(Ra, axis_angle_to_matrix(np.radians([30, 0, 0])), can) == pytest.approx(30.0)


def test_discrete_symmetry_angle_is_the_smallest_over_the_group():
    R = axis_angle_to_matrix(np.array([0.3, -0.2, 0.9]))
    assert symmetric_angle_deg(R, R @ HALF_TURN_Z, {"type": "none"}) == pytest.approx(180.0)
    assert symmetric_angle_deg(R, R @ HALF_TURN_Z, EGGBOX) == pytest.approx(0.0, abs=1e-5)
    # 170° about z from R is 10° from its symmetric twin; a turn about x is not helped by the symmetry
    assert symmetric_angle_deg(R, R @ axis_angle_to_matrix(np.radians([0, 0, 170])), EGGBOX) == pytest.approx(10.0)
    assert symmetric_angle_deg(R, R @ axis_angle_to_matrix(np.radians([40, 0, 0])), EGGBOX) == pytest.approx(40.0)


def test_angles_broadcast_over_batches():
    Rs = np.stack([axis_angle_to_matrix(np.radians([0, 0, a])) for a in (0, 90, 180)])
    np.testing.assert_allclose(symmetric_angle_deg(Rs, np.eye(3), EGGBOX), [0.0, 90.0, 0.0], atol=1e-5)
    assert symmetric_angle_deg(Rs, np.eye(3), None).shape == (3,)


def test_group_and_validation():
    assert symmetry_rotations(EGGBOX).shape == (2, 3, 3)
    assert symmetry_rotations({"type": "none"}).shape == (1, 3, 3)
    assert check_symmetry("none") == {"type": "none"}
    assert check_symmetry({"type": "continuous", "axis": [0, 0, 2]})["axis"] == [0.0, 0.0, 1.0]
    with pytest.raises(SymmetryError, match="rotations"):
        check_symmetry({"type": "discrete", "rotations": [[1, 0, 0, 0, 1, 0, 0, 0, 2]]}, "model.json")
    with pytest.raises(SymmetryError, match="1 to 64"):
        check_symmetry({"type": "discrete", "rotations": []})
    with pytest.raises(SymmetryError, match="9 numbers"):
        check_symmetry({"type": "discrete", "rotations": [[1, 0, 0]]})
    with pytest.raises(SymmetryError, match="mirror|type"):
        check_symmetry({"type": "mirror"})
    flip = np.diag([1.0, 1.0, -1.0]).reshape(-1).tolist()  # a reflection is not a rotation
    with pytest.raises(SymmetryError, match="rotations"):
        check_symmetry({"type": "discrete", "rotations": [flip]})


def test_from_models_info_reads_bop_entries():
    T = np.eye(4)
    T[:3, :3] = HALF_TURN_Z
    T[:3, 3] = [0.0, 0.0, 12.5]  # mm: the translation part does not enter the rotation distance
    sym = from_models_info({"diameter": 100.0, "symmetries_discrete": [T.reshape(-1).tolist()]})
    assert sym["type"] == "discrete"
    np.testing.assert_allclose(symmetry_rotations(sym)[1], HALF_TURN_Z, atol=1e-9)
    cont = from_models_info({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    assert cont == {"type": "continuous", "axis": [0.0, 0.0, 1.0]}
    assert from_models_info({"diameter": 1.0}) == {"type": "none"}
    with pytest.raises(SymmetryError, match="16 values"):
        from_models_info({"symmetries_discrete": [[1, 0, 0]]})
