"""choose_focal against exact perspective tracks of a known focal, and the sparse keypoint adjustment against
a dense reference (pytorch3d-style naive reference)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from miner_core.geometry.cameras import Camera, look_at
from miner_core.geometry.factorization import measurement_matrix
from miner_core.geometry.focal import FOCAL_FACTORS, FocalChoice, choose_focal
from miner_core.geometry.incremental import IncrementalResult, incremental_factorization
from miner_core.geometry.init import ortho_to_perspective, perspective_residuals, refine_keypoints
from miner_core.metrics.cameras import rotation_errors

WIDTH, HEIGHT = 160, 120


def _object(seed: int = 0, n: int = 200) -> np.ndarray:
    """(n, 3) points in a flattened ball of radius 1."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3))
    X *= rng.uniform(0.6, 1.0, (n, 1)) / np.linalg.norm(X, axis=1, keepdims=True)
    X[:, 1] *= 0.6
    return X


def _ring(factor: float, views: int = 12) -> list[Camera]:
    """Cameras on a ring (elevations 5 and 25 deg) with focal ``factor`` x the image size, each at the
    distance where the object's radius spans 45 px."""
    f = factor * max(WIDTH, HEIGHT)
    dist = f / 45.0
    K = np.array([[f, 0, (WIDTH - 1) / 2], [0, f, (HEIGHT - 1) / 2], [0, 0, 1.0]])
    cams = []
    for k in range(views):
        a, el = 2 * np.pi * k / views, np.radians(25 if k % 2 else 5)
        eye = dist * np.array([np.cos(a) * np.cos(el), np.sin(el), np.sin(a) * np.cos(el)])
        R, t = look_at(eye, np.zeros(3), np.array([0, -1.0, 0]))
        cams.append(Camera(R=R, t=t, K=K, width=WIDTH, height=HEIGHT))
    return cams


def _tracks(X: np.ndarray, cams: list[Camera], noise_px: float, seed: int = 1) -> np.ndarray:
    """(F, P, 2) projections with Gaussian noise, NaN for points on the far side of the object."""
    rng = np.random.default_rng(seed)
    out = np.full((len(cams), len(X), 2), np.nan)
    for k, c in enumerate(cams):
        centre = c.center
        facing = X @ centre > 0.3 * np.linalg.norm(X, axis=1) * np.linalg.norm(centre)
        out[k, facing] = c.project(X[facing]).uv + rng.normal(0, noise_px, (int(facing.sum()), 2))
    return out


def _registered(
    cams: list[Camera], noise_px: float, n: int = 200, min_support: int = 16
) -> tuple[IncrementalResult, np.ndarray]:
    """The object's tracks under ``cams`` registered by incremental structure from motion, and the (2F, P)
    measurements of the views and points it kept."""
    pts = _tracks(_object(n=n), cams, noise_px=noise_px)
    inc = incremental_factorization(pts, min_support=min_support)
    W, _ = measurement_matrix(pts[inc.views][:, inc.points])
    return inc, W


@functools.cache
def _fit(true_factor: float) -> tuple[list[Camera], IncrementalResult, np.ndarray, FocalChoice]:
    """The ring of focal ``true_factor``, its noisy tracks registered, and :func:`choose_focal`'s choice."""
    cams = _ring(true_factor)
    inc, W = _registered(cams, noise_px=0.3)
    return cams, inc, W, choose_focal(inc.factorization, W, WIDTH, HEIGHT)


@pytest.mark.parametrize("true_factor", [1.0, 2.0, 16.0])
def test_choose_focal_finds_the_true_focal_and_twin(true_factor: float) -> None:
    cams, inc, _, choice = _fit(true_factor)
    assert choice.factor in FOCAL_FACTORS
    assert true_factor / 2 <= choice.factor <= true_factor * 2
    assert choice.focal_px == choice.factor * max(WIDTH, HEIGHT)
    assert all(c.K[0, 0] == choice.focal_px for c in choice.init.cameras)
    err = rotation_errors(np.stack([c.R for c in choice.init.cameras]), np.stack([cams[i].R for i in inc.views]),
                          allow_reflection=False)  # fmt: skip
    assert err.median_deg < 1.5
    kept = choice.median_residual_px[choice.factor]["reflected" if choice.init.reflected else "direct"]
    assert kept == min(min(v.values()) for v in choice.median_residual_px.values())
    assert kept < 0.6  # the 0.3 px noise, not the model


def test_paper_focal_is_worse_for_a_long_lens() -> None:
    """At the image size's focal the adjusted cameras of a long-lens set fit worse and turn further than at
    the chosen focal: the reason the choice exists."""
    cams, inc, W, chosen = _fit(16.0)
    paper = choose_focal(inc.factorization, W, WIDTH, HEIGHT, factors=(1.0,))
    truth = np.stack([cams[i].R for i in inc.views])

    def err(c: FocalChoice) -> float:
        return rotation_errors(np.stack([k.R for k in c.init.cameras]), truth, allow_reflection=False).median_deg

    assert np.median(chosen.init.residuals) < 0.5 * np.median(paper.init.residuals)
    assert err(chosen) < err(paper)


def test_choose_focal_needs_a_factor() -> None:
    inc, W = _registered(_ring(1.0), noise_px=0.0)
    with pytest.raises(ValueError, match="focal factor"):
        choose_focal(inc.factorization, W, WIDTH, HEIGHT, factors=())


def test_ortho_to_perspective_focal() -> None:
    """The given focal goes into K, and the converted cameras still show each image's scale: the world
    origin projects where the orthographic translation says."""
    inc, W = _registered(_ring(4.0), noise_px=0.0)
    fact = inc.factorization
    init = ortho_to_perspective(fact, W, WIDTH, HEIGHT, focal=640.0)
    for k, c in enumerate(init.cameras):
        assert c.K[0, 0] == c.K[1, 1] == 640.0
        np.testing.assert_allclose(c.project(np.zeros((1, 3))).uv[0], fact.translation[k], atol=1e-9)


def _dense_refine(init, W, inliers, loss_scale_px=2.0, prior=0.1):  # type: ignore[no-untyped-def]
    """The keypoint adjustment with a dense finite-difference Jacobian (the reference for the sparse one)."""
    cams = init.cameras
    F, P = len(cams), len(init.points)
    r0 = np.stack([Rotation.from_matrix(c.R).as_rotvec() for c in cams])
    t0 = np.stack([c.t for c in cams])
    fi, pi = np.nonzero(inliers)
    obs = np.stack([W[2 * fi, pi], W[2 * fi + 1, pi]], axis=1)
    K = cams[0].K
    zscale = float(np.mean(np.abs(t0[:, 2])))

    def fun(x: np.ndarray) -> np.ndarray:
        rv, tt, X = x[: 3 * F].reshape(F, 3), x[3 * F : 6 * F].reshape(F, 3), x[6 * F :].reshape(P, 3)
        R = Rotation.from_rotvec(rv).as_matrix()
        xc = np.einsum("nij,nj->ni", R[fi], X[pi]) + tt[fi]
        uv = xc[:, :2] / xc[:, 2:3] * K[0, 0] + K[:2, 2]
        reg = np.concatenate([prior * (rv - r0).ravel() * 100, prior * (tt - t0).ravel() / zscale * 100])
        return np.concatenate([(uv - obs).ravel(), reg])

    x0 = np.concatenate([r0.ravel(), t0.ravel(), init.points.ravel()])
    return least_squares(fun, x0, loss="soft_l1", f_scale=loss_scale_px, max_nfev=200)


def test_sparse_refine_matches_dense_reference() -> None:
    cams = _ring(2.0, views=8)
    inc, W = _registered(cams, noise_px=0.3, n=120, min_support=8)
    init = ortho_to_perspective(inc.factorization, W, WIDTH, HEIGHT, focal=320.0)
    sparse = refine_keypoints(init, W, inc.factorization.inliers)
    dense = _dense_refine(init, W, inc.factorization.inliers)
    F = len(init.cameras)
    R_dense = Rotation.from_rotvec(dense.x[: 3 * F].reshape(F, 3)).as_matrix()
    for c, R in zip(sparse.cameras, R_dense, strict=True):
        assert np.degrees(np.arccos(np.clip((np.trace(c.R.T @ R) - 1) / 2, -1, 1))) < 0.05
    # the same fit: the points may slide a little along the prior's weak gauge, the projections do not
    X_dense = dense.x[6 * F :].reshape(-1, 3)
    t_dense = dense.x[3 * F : 6 * F].reshape(F, 3)
    cams_dense = [
        Camera(R=R, t=t, K=c.K, width=WIDTH, height=HEIGHT)
        for R, t, c in zip(R_dense, t_dense, init.cameras, strict=True)
    ]
    res_dense = perspective_residuals(cams_dense, X_dense, W, inc.factorization.inliers)
    np.testing.assert_allclose(sparse.residuals, res_dense, atol=0.02)
    assert np.median(sparse.residuals) < 0.5 * np.median(init.residuals)
