"""Upright camera initialisation: the factorization's cameras constrained to a common up direction.

Beyond the paper. Photographs of objects are taken with the camera held level: every camera's x axis
(image right) is nearly perpendicular to one world direction ``u`` (up), and its y axis (image down)
points against it. With that prior each camera keeps only its viewing direction ``d`` (2 degrees of
freedom) and translation; its rotation is

    r3 = d,   r1 = normalise(d x u),   r2 = d x r1        (rows of the world-to-camera R, OpenCV)

so that ``r2 . u < 0`` (image y points down). A cluster's 5-8 co-part keypoints do not fix a
perspective camera with free roll (the keypoint cost has minima far from the truth); with the prior
they mostly do. The up direction is estimated from the orthographic factorization as the direction most
perpendicular to every camera's x axis (smallest eigenvector of ``sum_f r1_f r1_f^T``), then refined.

:func:`upright_cameras` converts each depth-reversal twin of a factorization with Eq. 4, then for each
image searches the viewing direction over a sphere grid (translation by linear least squares for each
direction, robust reprojection cost), and refines up direction, viewing directions, translations and
3D points jointly by a robust (soft-L1) perspective bundle adjustment with the focal length fixed. The
twin with the lower robust cost wins (:func:`upright_cameras`; :func:`upright_twins` returns both).
Frames: OpenCV camera, world-to-camera, pixel centres at integers.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera
from miner_core.geometry.factorization import F64, FactorizationResult
from miner_core.geometry.init import PerspectiveInit, ortho_to_perspective, perspective_residuals


def upright_rotation(d: F64, u: F64) -> F64:
    """World-to-camera rotation(s) of level cameras viewing along ``d`` (3,) or (N, 3) with world up
    ``u`` (3,): (3, 3) or (N, 3, 3)."""
    d = np.asarray(d, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    r1 = np.cross(d, u)
    n = np.linalg.norm(r1, axis=-1, keepdims=True)
    if np.any(n < 1e-9):
        raise InputError("camera", "viewing direction parallel to the up direction: roll is undefined")
    r1 = r1 / n
    return np.stack([r1, np.cross(d, r1), d], axis=-2)


def estimate_up(R: F64) -> F64:
    """(3,) unit up direction of cameras (F, 3, 3): the direction most perpendicular to every camera's
    x axis, signed so that the cameras' y axes (image down) point against it on average."""
    R = np.asarray(R, dtype=np.float64)
    _, V = np.linalg.eigh(R[:, 0, :].T @ R[:, 0, :])
    u = V[:, 0]
    return -u if float(np.mean(R[:, 1, :] @ u)) > 0 else u


def sphere_directions(n: int) -> F64:
    """(n, 3) near-uniform unit vectors (Fibonacci sphere)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)


def _soft_l1(r: F64, scale: float) -> F64:
    return np.asarray(2 * scale**2 * (np.sqrt(1 + (r / scale) ** 2) - 1))


def resection_costs(
    X: F64, obs: F64, u: F64, K: F64, directions: F64, loss_scale_px: float = 2.0
) -> tuple[F64, F64, F64, F64]:
    """Level cameras viewing along each of ``directions`` (D, 3) and their robust cost on world points
    ``X`` (N, 3) observed at pixels ``obs`` (N, 2), N >= 3.

    For each viewing direction the translation solves the projection equations ``(u - cx)(z_c) = f x_c``
    (linear in t) by least squares; the cost is the soft-L1 reprojection cost (pixels^2), infinite when a
    point falls behind the camera. Directions within 2.6 degrees of the up direction are skipped (roll is
    undefined there).

    Returns:
        R (D', 3, 3), t (D', 3), cost (D',) and the (D', 3) directions kept.
    """
    dirs = directions[np.abs(directions @ u) < 0.999]
    Rs = upright_rotation(dirs, u)  # (D, 3, 3)
    Y = np.einsum("rij,nj->rni", Rs, X)  # (D, N, 3) rotated points
    f, c = np.array([K[0, 0], K[1, 1]]), K[:2, 2]
    a = (obs - c) / f  # normalised image coordinates (N, 2)
    N = len(X)
    A = np.zeros((2 * N, 3))
    A[0::2, 0] = -1.0
    A[1::2, 1] = -1.0
    A[0::2, 2] = a[:, 0]
    A[1::2, 2] = a[:, 1]
    b = (Y[..., :2] - a[None] * Y[..., 2:3]).reshape(len(Rs), 2 * N)
    T = b @ np.linalg.pinv(A).T  # (D, 3)
    xc = Y + T[:, None, :]
    front = (xc[..., 2] > 1e-9).all(axis=1)
    uv = xc[..., :2] / np.maximum(xc[..., 2:3], 1e-9) * f + c
    cost = _soft_l1(np.linalg.norm(uv - obs[None], axis=2), loss_scale_px).sum(axis=1)
    cost[~front] = np.inf
    return Rs, T, cost, dirs


def resect_upright(
    X: F64, obs: F64, u: F64, K: F64, directions: F64, loss_scale_px: float = 2.0
) -> tuple[F64, F64, float]:
    """Best level camera for world points ``X`` (N, 3) observed at pixels ``obs`` (N, 2), N >= 3: the
    lowest-cost viewing direction of :func:`resection_costs`.

    Returns:
        R (3, 3), t (3,) and the robust cost (pixels^2).
    """
    Rs, T, cost, _ = resection_costs(X, obs, u, K, directions, loss_scale_px)
    k = int(np.argmin(cost))
    return Rs[k], T[k], float(cost[k])


def refine_upright(
    cameras: list[Camera], X: F64, W: F64, inliers: NDArray[np.bool_], u: F64, loss_scale_px: float = 2.0
) -> tuple[list[Camera], F64, F64, float]:
    """Robust (soft-L1) perspective bundle adjustment of level cameras: the up direction, each camera's
    viewing direction and translation, and the points; focal fixed (a cluster's keypoints do not
    determine it: a shared focal drifted to 0.5-5.7x the truth on the geometry world). Returns cameras,
    points, up direction and the robust cost (pixels^2)."""
    F, P = len(cameras), len(X)
    fi, pi = np.nonzero(inliers)
    obs = np.stack([W[2 * fi, pi], W[2 * fi + 1, pi]], axis=1)
    focal = np.array([[c.K[0, 0], c.K[1, 1]] for c in cameras])[fi]  # (n_obs, 2) each observation's camera
    centre = np.array([c.K[:2, 2] for c in cameras])[fi]
    x0 = np.concatenate(
        [u, np.stack([c.R[2] for c in cameras]).ravel(), np.stack([c.t for c in cameras]).ravel(), X.ravel()]
    )

    def unpack(x: F64) -> tuple[F64, F64, F64, F64]:
        d = x[3 : 3 + 3 * F].reshape(F, 3)
        return x[:3] / np.linalg.norm(x[:3]), d, x[3 + 3 * F : 3 + 6 * F].reshape(F, 3), x[3 + 6 * F :].reshape(P, 3)

    def fun(x: F64) -> F64:
        uu, d, t, Xp = unpack(x)
        R = upright_rotation(d, uu)
        xc = np.einsum("nij,nj->ni", R[fi], Xp[pi]) + t[fi]
        uv = xc[:, :2] / xc[:, 2:3] * focal + centre
        gauge = 100.0 * np.concatenate([[np.linalg.norm(x[:3]) - 1.0], np.linalg.norm(d, axis=1) - 1.0])
        return np.concatenate([(uv - obs).ravel(), gauge])

    # Jacobian sparsity: an observation depends on the up direction, its camera and its point; a gauge
    # row on its own vector (finite differences are then grouped, a few dozen evaluations per Jacobian)
    n_obs = len(fi)
    sparsity = lil_matrix((2 * n_obs + 1 + F, len(x0)), dtype=np.int8)
    rows = np.arange(2 * n_obs)
    obs_of = rows // 2
    sparsity[rows[:, None], np.arange(3)[None]] = 1
    sparsity[rows[:, None], (3 + 3 * fi[obs_of])[:, None] + np.arange(3)[None]] = 1
    sparsity[rows[:, None], (3 + 3 * F + 3 * fi[obs_of])[:, None] + np.arange(3)[None]] = 1
    sparsity[rows[:, None], (3 + 6 * F + 3 * pi[obs_of])[:, None] + np.arange(3)[None]] = 1
    sparsity[2 * n_obs, :3] = 1
    for k in range(F):
        sparsity[2 * n_obs + 1 + k, 3 + 3 * k : 6 + 3 * k] = 1
    sol = least_squares(
        fun, x0, loss="soft_l1", f_scale=loss_scale_px, max_nfev=400, jac_sparsity=sparsity, x_scale="jac"
    )
    uu, d, t, Xp = unpack(sol.x)
    cams = [
        Camera(R=upright_rotation(d[k], uu), t=t[k], K=cameras[k].K, width=cameras[k].width, height=cameras[k].height)
        for k in range(F)
    ]
    return cams, Xp, uu, float(sol.cost)


def upright_twins(
    fact: FactorizationResult,
    W: F64,
    width: int,
    height: int,
    z: float = 5.0,
    directions: int = 1500,
    loss_scale_px: float = 2.0,
) -> list[tuple[float, PerspectiveInit]]:
    """Level perspective cameras from each depth-reversal twin of a factorization (see the module
    docstring): ``[(robust cost, init)]`` for the factorization as it is, then for its mirrored twin.

    The twins' level cameras look at the object from opposite sides of the plane normal to the up
    direction (one set from above, the other from below), so their keypoint costs often differ by little;
    :func:`upright_cameras` keeps the cheaper, and the silhouettes can settle it better
    (:func:`miner_core.recon.pose_search.search_poses`).

    Args:
        fact: the factorization of ``W``.
        W: (2F, P) keypoints in pixels (u in row 2f, v in row 2f + 1).
        width, height: image size in pixels.
        z: the camera distance of Eq. 4 (sets the world's scale).
        directions: viewing directions tried per image.
        loss_scale_px: soft-L1 scale of the reprojection cost.
    """
    dirs = sphere_directions(directions)
    obs_all = W.reshape(-1, 2, W.shape[1]).transpose(0, 2, 1)  # (F, P, 2)
    out: list[tuple[float, PerspectiveInit]] = []
    for reflected, fx in ((False, fact), (True, fact.mirrored())):
        init = ortho_to_perspective(fx, W, width, height, z=z)
        u = estimate_up(np.stack([c.R for c in init.cameras]))
        X = init.points
        cams = []
        for k, c in enumerate(init.cameras):
            sel = fact.inliers[k]
            R, t, _ = resect_upright(X[sel], obs_all[k][sel], u, c.K, dirs, loss_scale_px)
            cams.append(Camera(R=R, t=t, K=c.K, width=width, height=height))
        cams, X, u, cost = refine_upright(cams, X, W, fact.inliers, u, loss_scale_px)
        out.append((cost, PerspectiveInit(cams, X, perspective_residuals(cams, X, W, fact.inliers), reflected, True)))
    return out


def upright_cameras(
    fact: FactorizationResult,
    W: F64,
    width: int,
    height: int,
    z: float = 5.0,
    directions: int = 1500,
    loss_scale_px: float = 2.0,
) -> PerspectiveInit:
    """Level perspective cameras from a factorization: of :func:`upright_twins`, the cheapest
    (:func:`cheapest_twin`)."""
    return cheapest_twin(upright_twins(fact, W, width, height, z=z, directions=directions, loss_scale_px=loss_scale_px))


def cheapest_twin(twins: list[tuple[float, PerspectiveInit]]) -> PerspectiveInit:
    """Of :func:`upright_twins`' ``[(robust cost, init)]``, the init with the lower keypoint cost (the first
    of equal costs)."""
    return min(twins, key=lambda ct: ct[0])[1]
