"""Camera conventions (OpenCV, world-to-camera, pixel centres at integers)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera, intrinsics, look_at, rotation_angle_deg


class TestLookAt:
    def test_target_projects_to_principal_point(self) -> None:
        R, t = look_at(np.array([1.0, 2.0, 3.0]), np.array([0.1, -0.2, 0.3]))
        cam = Camera(R, t, intrinsics(100.0, 64, 48), 64, 48)
        p = cam.project(np.array([[0.1, -0.2, 0.3]]))
        np.testing.assert_allclose(p.uv[0], [31.5, 23.5], atol=1e-12)
        assert p.depth[0] == pytest.approx(np.linalg.norm([0.9, 2.2, 2.7]))

    def test_rotation_is_proper_and_up_is_image_up(self) -> None:
        R, t = look_at(np.array([0.0, 0.0, -5.0]), np.zeros(3))
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        cam = Camera(R, t, intrinsics(50.0, 64, 64), 64, 64)
        # a point above the target (world +y) appears above the centre (smaller v)
        assert cam.project(np.array([[0.0, 1.0, 0.0]])).uv[0, 1] < 31.5
        np.testing.assert_allclose(cam.center, [0, 0, -5], atol=1e-12)

    def test_degenerate(self) -> None:
        with pytest.raises(InputError):
            look_at(np.zeros(3), np.zeros(3))
        with pytest.raises(InputError):
            look_at(np.array([0.0, 5.0, 0.0]), np.zeros(3))


class TestCamera:
    def test_projection_matches_formula(self) -> None:
        rng = np.random.default_rng(0)
        R = Rotation.random(random_state=1).as_matrix()
        t = np.array([0.1, -0.3, 4.0])
        K = np.array([[120.0, 0, 40.2], [0, 118.0, 30.7], [0, 0, 1]])
        cam = Camera(R, t, K, 80, 60)
        X = rng.normal(size=(20, 3))
        xc = (R @ X.T).T + t
        uv = (K @ xc.T).T
        np.testing.assert_allclose(cam.project(X).uv, uv[:, :2] / uv[:, 2:], rtol=1e-12)

    def test_bad_shapes_name_the_field(self) -> None:
        with pytest.raises(InputError, match=r"camera\.K"):
            Camera(np.eye(3), np.zeros(3), np.eye(2), 10, 10)
        with pytest.raises(InputError, match=r"camera\.t"):
            Camera(np.eye(3), np.array([0, np.nan, 0]), np.eye(3), 10, 10)


def test_rotation_angle() -> None:
    R = Rotation.from_rotvec([0, 0, np.radians(30)]).as_matrix()
    assert rotation_angle_deg(np.eye(3), R) == pytest.approx(30.0)
    assert rotation_angle_deg(R, R) == pytest.approx(0.0, abs=1e-6)
