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


@pytest.mark.parametrize("reflect", [False, True])
def test_robust_alignment_gives_a_misplaced_view_its_own_error(reflect: bool) -> None:
    """Ten views exact up to a global rotation, one turned 92 deg more: least squares spreads that view over
    the others; the robust alignment leaves them exact and gives it its 92 deg."""
    R = gt_rotations(11)
    A = Rotation.random(random_state=4).as_matrix()
    est = R @ A
    est[7] = Rotation.from_rotvec([np.radians(92), 0, 0]).as_matrix() @ est[7]
    if reflect:
        est = F @ est @ F
    ls = rotation_errors(est, R, allow_reflection=reflect)
    assert np.median(np.delete(ls.errors_deg, 7)) > 3.0  # every well placed view turned by the one misplaced
    res = rotation_errors(est, R, allow_reflection=reflect, robust=True)
    assert res.reflected == reflect
    np.testing.assert_allclose(np.delete(res.errors_deg, 7), 0.0, atol=1e-5)
    assert res.errors_deg[7] == pytest.approx(92.0, abs=1e-5) and res.median_deg < 1e-5
    np.testing.assert_allclose(res.A, A, atol=1e-7)


def test_robust_alignment_of_noisy_views_is_no_worse_than_least_squares() -> None:
    R = gt_rotations(12)
    noise = Rotation.from_rotvec(np.random.default_rng(5).normal(0, np.radians(3), (12, 3))).as_matrix()
    ls = rotation_errors(noise @ R, R, allow_reflection=False)
    res = rotation_errors(noise @ R, R, allow_reflection=False, robust=True)
    assert res.median_deg <= ls.median_deg + 1e-9 and res.median_deg < 6.0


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
