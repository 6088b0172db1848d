"""Upright camera initialisation: level rotations against look_at, the up direction, resection and the
whole initialisation on noiseless perspective tracks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera, intrinsics, look_at
from miner_core.geometry.factorization import measurement_matrix, rigid_factorization
from miner_core.geometry.start import initialise_cameras
from miner_core.geometry.upright import (
    estimate_up,
    resect_upright,
    sphere_directions,
    upright_rotation,
    upright_twins,
)
from miner_core.metrics.cameras import rotation_errors


def level_cameras(up: np.ndarray, F: int, seed: int, size: int = 128, dist: float = 5.0) -> list[Camera]:
    """Level cameras (no roll) around the origin at elevations 5-50 degrees above the plane normal to ``up``."""
    rng = np.random.default_rng(seed)
    A = Rotation.align_vectors([up], [[0.0, 1.0, 0.0]])[0].as_matrix()  # maps world +y to ``up``
    cams = []
    for _ in range(F):
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(5, 50))
        eye = A @ (dist * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)]))
        R, t = look_at(eye, np.zeros(3), up=up)
        cams.append(Camera(R=R, t=t, K=intrinsics(float(size), size, size), width=size, height=size))
    return cams


class TestUprightRotation:
    def test_matches_look_at_with_the_same_up(self) -> None:
        rng = np.random.default_rng(0)
        for _ in range(20):
            up = rng.normal(size=3)
            up /= np.linalg.norm(up)
            eye = rng.normal(size=3) * 4
            R_ref, _ = look_at(eye, np.zeros(3), up=up)
            R = upright_rotation(-eye, up)
            np.testing.assert_allclose(R, R_ref, atol=1e-12)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
            assert abs(R[0] @ up) < 1e-12  # no roll
            assert R[1] @ up < 0  # image y points down

    def test_parallel_direction_raises(self) -> None:
        with pytest.raises(InputError, match="parallel"):
            upright_rotation(np.array([0.0, 2.0, 0.0]), np.array([0.0, 1.0, 0.0]))


class TestEstimateUp:
    def test_recovers_up_and_its_sign_from_level_cameras(self) -> None:
        up = np.array([0.3, -0.8, 0.5])
        up /= np.linalg.norm(up)
        R = np.stack([c.R for c in level_cameras(up, 8, seed=1)])
        np.testing.assert_allclose(estimate_up(R), up, atol=1e-9)
        # any common rotation of the world moves the estimate with it
        Q = Rotation.random(random_state=3).as_matrix()
        np.testing.assert_allclose(estimate_up(R @ Q.T), Q @ up, atol=1e-9)


class TestResect:
    def test_noiseless_points_give_the_camera_back(self) -> None:
        up = np.array([0.0, 1.0, 0.0])
        cam = level_cameras(up, 1, seed=4)[0]
        X = np.random.default_rng(5).uniform(-1, 1, (6, 3))
        obs = cam.project(X).uv
        dirs = np.concatenate([sphere_directions(200), cam.R[2][None]])  # the true direction is a candidate
        R, t, cost = resect_upright(X, obs, up, cam.K, dirs)
        np.testing.assert_allclose(R, cam.R, atol=1e-9)
        np.testing.assert_allclose(t, cam.t, atol=1e-9)
        assert cost < 1e-12


class TestUprightInit:
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_noiseless_perspective_tracks(self, seed: int) -> None:
        """Level cameras seeing 8 points from 2.5-5 units with 30 % missing: the upright initialisation
        recovers every rotation to well under a degree; the paper's Eq. 4 (orthographic) cannot, because
        the images are perspective."""
        rng = np.random.default_rng(seed)
        up = Rotation.random(random_state=seed).as_matrix() @ np.array([0.0, 1.0, 0.0])
        cams = level_cameras(up, 10, seed=seed + 10, dist=float(rng.uniform(2.5, 5.0)))
        X = rng.uniform(-0.8, 0.8, (8, 3))
        pts = np.stack([c.project(X).uv for c in cams])
        vis = rng.random(pts.shape[:2]) >= 0.3
        vis[:, :4] = True  # every image sees at least 4 points, every point 2 images
        pts[~vis] = np.nan
        W, visible = measurement_matrix(pts)
        fact = rigid_factorization(W, visible)
        R_gt = np.stack([c.R for c in cams])
        up_init = initialise_cameras(fact, W, 128, 128, prior="upright")
        err = rotation_errors(np.stack([c.R for c in up_init.cameras]), R_gt)
        assert err.errors_deg.max() < 0.5
        assert np.median(up_init.residuals) < 0.05  # pixels
        paper = initialise_cameras(fact, W, 128, 128)
        assert rotation_errors(np.stack([c.R for c in paper.cameras]), R_gt).median_deg > 1.0
        # both depth-reversal twins: the true cameras (compared as they are, no reflection) look down at
        # the points; the other twin's level cameras look up at them, from the other side
        twins = upright_twins(fact, W, 128, 128)
        assert [tw.reflected for _, tw in twins] == [False, True]
        direct = [
            rotation_errors(np.stack([c.R for c in tw.cameras]), R_gt, allow_reflection=False).median_deg
            for _, tw in twins
        ]
        right = int(np.argmin(direct))
        assert direct[right] < 0.5 and direct[1 - right] > 10.0
        for k, (_, tw) in enumerate(twins):
            Rs = np.stack([c.R for c in tw.cameras])
            looking_down = float(np.mean(Rs[:, 2] @ estimate_up(Rs))) < 0  # viewing direction . up
            assert looking_down == (k == right)
        assert twins[right][0] < twins[1 - right][0]  # noiseless: the keypoints tell the twins apart too
        assert up_init is not None and up_init.reflected == twins[right][1].reflected

    def test_unknown_prior_names_the_valid_ones(self) -> None:
        W = np.zeros((6, 4))
        with pytest.raises(InputError, match="none, upright"):
            initialise_cameras(None, W, 128, 128, prior="tilted")  # type: ignore[arg-type]
