"""Rotation errors after global alignment (with the depth-reversal ambiguity) and silhouette IoU."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from miner_core.metrics.cameras import project_to_so3, rotation_errors, silhouette_iou

F = np.diag([1.0, 1.0, -1.0])


def gt_rotations(n: int = 10) -> np.ndarray:
    return Rotation.random(n, random_state=3).as_matrix()


def test_global_rotation_is_removed() -> None:
    R = gt_rotations()
    A = Rotation.random(random_state=9).as_matrix()
    res = rotation_errors(R @ A, R)  # estimated world = rotated truth world
    assert res.median_deg < 1e-6 and not res.reflected


def test_reflection_ambiguity() -> None:
    R = gt_rotations()
    A = Rotation.random(random_state=2).as_matrix()
    est = F @ (R @ A) @ F  # the depth-reversed solution of orthographic factorization
    assert rotation_errors(est, R, allow_reflection=False).median_deg > 5
    res = rotation_errors(est, R)
    assert res.reflected and res.median_deg < 1e-6


def test_known_per_image_error() -> None:
    R = gt_rotations(6)
    noise = Rotation.from_rotvec([[0, 0, np.radians(10)]] * 3 + [[0, 0, -np.radians(10)]] * 3).as_matrix()
    res = rotation_errors(noise @ R, R, allow_reflection=False)
    # the alignment may spread the error, but the mean cannot exceed the unaligned one
    assert res.mean_deg <= 10 + 1e-6


def test_bad_shapes() -> None:
    with pytest.raises(ValueError):
        rotation_errors(np.zeros((2, 3, 3)), np.zeros((3, 3, 3)))


def test_project_to_so3() -> None:
    R = Rotation.random(random_state=0).as_matrix()
    np.testing.assert_allclose(project_to_so3(R * 3.0 + 1e-9), R, atol=1e-7)
    assert np.linalg.det(project_to_so3(-np.eye(3))) == pytest.approx(1.0)


def test_silhouette_iou() -> None:
    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    a[:5], b[2:7] = True, True
    assert silhouette_iou(a, b) == pytest.approx(30 / 70)
    assert silhouette_iou(np.zeros((3, 3), bool), np.zeros((3, 3), bool)) == 1.0
    with pytest.raises(ValueError):
        silhouette_iou(a, np.zeros((5, 5), bool))
