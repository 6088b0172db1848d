"""Rigid factorization with missing data: exact recovery, outliers, degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from miner_core.errors import InputError
from miner_core.geometry.factorization import measurement_matrix, rigid_factorization, rotation_from_motion
from miner_core.geometry.init import ortho_to_perspective
from miner_core.geometry.start import initialise_cameras
from miner_core.metrics.cameras import rotation_errors


def synthetic_tracks(F: int = 12, P: int = 12, missing: float = 0.4, seed: int = 0, scale: float = 60.0):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    S = rng.normal(size=(P, 3))
    R = Rotation.random(F, random_state=seed + 1).as_matrix()
    M = np.stack([rng.uniform(0.8, 1.2) * scale * r[:2] for r in R])
    t = rng.uniform(40, 80, (F, 2))
    pts = np.einsum("fij,pj->fpi", M, S) + t[:, None]
    vis = rng.random((F, P)) >= missing
    vis[:, :3] = vis[:, :3] | (vis.sum(1, keepdims=True) < 3)
    vis[:2] |= vis.sum(0) < 2
    return pts, vis, M, R


def motion_error(M_est: np.ndarray, M_gt: np.ndarray) -> float:
    """Max entry error after the best global orthogonal transform and scale (reflection allowed)."""
    A, B = np.concatenate(list(M_gt)), np.concatenate(list(M_est))
    U, _, Vt = np.linalg.svd(A.T @ B)
    Q = U @ Vt
    s = np.trace(B.T @ A @ Q) / np.trace((A @ Q).T @ (A @ Q))
    return float(np.abs(B - s * A @ Q).max())


class TestExactRecovery:
    def test_noiseless_with_40_percent_missing(self) -> None:
        pts, vis, M, R = synthetic_tracks()
        assert 0.3 < 1 - vis.mean() < 0.5
        W, v = measurement_matrix(np.where(vis[..., None], pts, np.nan))
        res = rigid_factorization(W, v)
        assert motion_error(res.motion, M) < 1e-6
        assert res.residuals.max() < 1e-6 and not res.rejected.any()
        # missing entries refilled exactly from the model
        full = pts.transpose(0, 2, 1).reshape(W.shape)
        np.testing.assert_allclose(res.filled, full, atol=1e-6)
        assert rotation_errors(res.rotations(), R).median_deg < 1e-5

    def test_mirrored_twin_explains_the_data_equally(self) -> None:
        pts, vis, _, _ = synthetic_tracks(seed=3)
        W, v = measurement_matrix(np.where(vis[..., None], pts, np.nan))
        res = rigid_factorization(W, v)
        np.testing.assert_allclose(res.mirrored().project(), res.project(), atol=1e-9)
        r1, r2 = res.rotations(), res.mirrored().rotations()
        assert not np.allclose(r1, r2)  # a genuinely different set of cameras


class TestOutliers:
    def test_gross_outliers_are_flagged(self) -> None:
        pts, vis, M, _ = synthetic_tracks(F=14, P=14, missing=0.3, seed=5)
        rng = np.random.default_rng(1)
        noisy = pts + rng.normal(0, 0.5, pts.shape)
        cand = np.argwhere(vis)
        bad = cand[rng.choice(len(cand), 6, replace=False)]
        for f, p in bad:
            noisy[f, p] += rng.choice([-1, 1], 2) * rng.uniform(25, 40, 2)
        W, v = measurement_matrix(np.where(vis[..., None], noisy, np.nan))
        res = rigid_factorization(W, v)
        flagged = {(int(f), int(p)) for f, p in np.argwhere(res.rejected)}
        assert {(int(f), int(p)) for f, p in bad} <= flagged
        assert len(flagged) <= 9  # few inliers rejected
        assert motion_error(res.motion, M) < 2.0  # pixels per unit: close to the truth


class TestDegenerate:
    def test_too_few_images_or_points(self) -> None:
        with pytest.raises(InputError, match="at least 3 images"):
            rigid_factorization(np.zeros((4, 6)), np.ones((2, 6), bool))
        with pytest.raises(InputError, match="at least 4 points"):
            rigid_factorization(np.zeros((8, 3)), np.ones((4, 3), bool))

    def test_empty_row_names_the_image(self) -> None:
        pts, vis, _, _ = synthetic_tracks()
        vis[4] = False
        W, v = measurement_matrix(np.where(vis[..., None], pts, np.nan))
        with pytest.raises(InputError, match=r"img_4\.jpg: only 0 visible"):
            rigid_factorization(W, v, names=[f"img_{i}.jpg" for i in range(12)])

    def test_nan_visible_and_rank_deficient(self) -> None:
        pts, vis, _, _ = synthetic_tracks()
        W, v = measurement_matrix(np.where(vis[..., None], pts, np.nan))
        W2 = W.copy()
        f, p = np.argwhere(v)[0]
        W2[2 * f, p] = np.nan
        with pytest.raises(InputError, match="NaN"):
            rigid_factorization(W2, v)
        rng = np.random.default_rng(0)
        S = np.c_[rng.normal(size=(10, 2)), np.zeros(10)]  # coplanar points: rank 2
        R = Rotation.random(6, random_state=0).as_matrix()
        planar = np.einsum("fij,pj->fpi", 60 * R[:, :2], S) + 64
        W3, v3 = measurement_matrix(planar)
        with pytest.raises(InputError, match="rank-deficient"):
            rigid_factorization(W3, v3)


class TestPerspectiveInit:
    def test_paper_equation_4(self) -> None:
        pts, _vis, _, _R = synthetic_tracks(missing=0.0)
        W, v = measurement_matrix(pts)
        res = rigid_factorization(W, v)
        init = ortho_to_perspective(res, W, 128, 128, z=5.0, center_from_translation=False)
        for c, m in zip(init.cameras, res.motion, strict=True):
            np.testing.assert_allclose(c.t, [0, 0, 5.0])
            assert c.K[0, 0] == 128 and c.K[0, 2] == 63.5
            np.testing.assert_allclose(c.R[0], m[0] / np.linalg.norm(m[0]), atol=1e-12)
            np.testing.assert_allclose(c.R @ c.R.T, np.eye(3), atol=1e-12)
            np.testing.assert_allclose(c.R, rotation_from_motion(m))

    def test_scaled_init_reprojects_keypoints(self) -> None:
        # an object small in the image (weak perspective): the perspective init re-projects it closely
        pts, vis, _, _R = synthetic_tracks(missing=0.2, seed=2, scale=4.0)
        W, v = measurement_matrix(np.where(vis[..., None], pts, np.nan))
        res = rigid_factorization(W, v)
        init = initialise_cameras(res, W, 128, 128, z=5.0)
        assert np.median(init.residuals) < 0.5
        # the cameras are Eq. 4 of the factorization's motion (or of its mirrored twin)
        twin = res.mirrored() if init.reflected else res
        for c, m in zip(init.cameras, twin.motion, strict=True):
            np.testing.assert_allclose(c.R, rotation_from_motion(m), atol=1e-12)
